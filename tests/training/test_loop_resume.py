"""Resume: a run killed with SIGKILL, rerun, ends with the bytes of an uninterrupted run."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.testing.train_fixtures import write_fixture

from helpers.processes import wait_for

VALUES = {"model": "mg", "network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16],
          "epochs": 5, "data.steps_per_epoch": 6, "data.workers": 0, "device": "cpu", "loss.k": 4,
          "data.dictionary": "dictionary.h5", "seed": 11,
          "trials": 1}
FILES = ("run.json", "trial-0/model.pt", "trial-0/history.json", "trial-0/checkpoint-epoch6.pt",
         "trial-0/checkpoint-epoch1.pt")

# The child trains; after its second checkpoint it writes the marker file sys.argv[3] and waits
# (to be killed), so the kill lands part-way however slow the machine is.
CHILD = """
import json, sys, time, torch
torch.set_num_threads(1)
from posepipe.training import loop as train_loop
from posepipe.core.executor import execute_stage
write, written = train_loop.atomic_write_bytes, []
def write_then_stop(path, data):
    write(path, data)
    if path.name.startswith("checkpoint-epoch"):
        written.append(path)
        if len(written) == 2:
            open(sys.argv[3], "w").close()
            while True:
                time.sleep(1)
train_loop.atomic_write_bytes = write_then_stop
execute_stage("train", sys.argv[1], values=json.loads(sys.argv[2]))
"""


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def scratch_checkpoints(workdir: Path) -> list[Path]:
    return sorted((workdir / ".posepipe" / "scratch").glob("train-*/trial-0/checkpoint-epoch*.pt"))


def test_sigkill_then_rerun_equals_uninterrupted_run(tmp_path):
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    write_fixture(reference)
    write_fixture(killed)
    expected = Path(execute_stage("train", reference, values=VALUES).output)

    env = {**os.environ, "POSEPIPE_PROGRESS": "0"}
    stopped = tmp_path / "stopped"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(killed), json.dumps(VALUES), str(stopped)], env=env)
    wait_for(stopped.exists, child)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL, "the training finished before it could be killed"
    left = scratch_checkpoints(killed)
    assert len(left) == 2  # killed part-way: whole checkpoints only, not all epochs
    assert not (killed / "runs" / "mg-axis-angle").exists()

    lines = []
    got = Path(execute_stage("train", killed, values=VALUES, log=lines.append).output)
    assert any("resuming after epoch" in line for line in lines), lines
    for rel in FILES:
        assert (got / rel).read_bytes() == (expected / rel).read_bytes(), rel
    assert not scratch_checkpoints(killed)  # the executor removed the scratch folder after success


def test_interrupted_in_process_resumes_through_resume_action(tmp_path):
    """An interruption (KeyboardInterrupt mid-epoch) and `--resume` (the CLI action)."""
    from posepipe.core.manifest import effective_manifest
    from posepipe.core.registry import load
    from posepipe.stages.train import resume_action

    write_fixture(tmp_path / "a")
    write_fixture(tmp_path / "b")
    values = {**VALUES, "epochs": 2, "model": "rg"}
    expected = Path(execute_stage("train", tmp_path / "a", values=values).output)
    stage = load("train")
    manifest = effective_manifest(stage, values)
    with pytest.raises(InputError, match="no checkpoint"):
        resume_action(True, manifest, tmp_path / "b", print)

    # interrupt the stage's run after 8 of its 12 steps (epoch 1 checkpointed); the stage's run
    # looks train_all up at call time, so patching the module attribute reaches it
    import posepipe.training.run as train_run

    real = train_run.train_all
    train_run.train_all = lambda m, inputs: real(m, inputs, stop_after_steps=8)
    try:
        with pytest.raises(KeyboardInterrupt):
            execute_stage(stage, tmp_path / "b", values=values)
    finally:
        train_run.train_all = real
    assert scratch_checkpoints(tmp_path / "b")
    lines = []
    got = Path(resume_action(True, manifest, tmp_path / "b", lines.append))
    assert any("resuming after epoch 1" in line for line in lines), lines
    for rel in ("trial-0/model.pt", "trial-0/history.json", "trial-0/checkpoint-epoch2.pt"):
        assert (got / rel).read_bytes() == (expected / rel).read_bytes(), rel
