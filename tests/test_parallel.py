"""The parallel runner's process workers (posepipe.core.parallel)."""

import os
import subprocess
import sys
import textwrap

# A task that keeps 350 MB alive in its worker: loky restarts a worker whose memory grew by
# more than 300 MB since its first task (its leak check, psutil installed), as a training does
# that preloads its images; the work goes on in a fresh worker.
GROWING_TASK = """
import numpy as np

KEPT = []


def grow(i):
    KEPT.append(np.ones(350 << 20, dtype=np.uint8))
    return i * i
"""

SCRIPT = """
import time
from posepipe.core.parallel import Runner

results = list(Runner(jobs=2, show_progress=False).map(__import__("growing").grow, range(6)))
time.sleep(2)  # the executor's manager thread reports the restarts after the results
print(results)
"""


def test_a_worker_restarted_for_its_memory_gives_every_result_in_order_and_no_warning(tmp_path):
    (tmp_path / "growing.py").write_text(textwrap.dedent(GROWING_TASK))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str([i * i for i in range(6)])
    assert "A worker stopped" not in done.stderr, done.stderr
