"""bench/record.py's measured(): the one subprocess measurement of bench/objectnet3d_scale.py and
bench/renderforcnn_scale.py (wall and CPU seconds, peak memory of the tree and the main process,
a failure in one line)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("bench_record_measured", ROOT / "bench" / "record.py")
record = importlib.util.module_from_spec(spec)
spec.loader.exec_module(record)

# a child that holds about 200 MiB for a while and burns some CPU, then prints
HOLD = ("import time, os; b = bytearray(200 * 2**20); b[::4096] = b'x' * len(b[::4096]); "
        "t = time.process_time(); [0 for _ in iter(lambda: time.process_time() - t > 0.3, True)]; "
        "time.sleep(0.3); print('done', os.environ.get('MARK'))")


def test_memory_cpu_and_output_of_a_command():
    got = record.measured([sys.executable, "-c", HOLD], env={"MARK": "seen"})
    assert got["output"].strip() == "done seen"
    assert got["main_mib"] > 190 and got["tree_mib"] >= got["main_mib"]
    assert got["cpu"] >= 0.3 and got["wall"] >= got["cpu"] * 0.5


def test_the_children_count_in_the_tree():
    parent = f"import subprocess, sys; subprocess.run([sys.executable, '-c', {HOLD!r}])"
    got = record.measured([sys.executable, "-c", parent])
    assert got["tree_mib"] > 190 > got["main_mib"]  # the child's memory is in the tree only
    assert got["cpu"] >= 0.3  # and its CPU time


def test_a_failure_is_one_line():
    with pytest.raises(RuntimeError) as info:
        record.measured([sys.executable, "-c", "print('working'); raise SystemExit('posepipe: error: bad root')"],
                        label="posepipe prepare objectnet3d")
    text = str(info.value)
    assert "\n" not in text
    assert text == "posepipe prepare objectnet3d failed (exit status 1): posepipe: error: bad root"


def test_children_cpu_counts_what_each_child_spent():
    import subprocess

    # a child that burns 0.3 s of CPU, then waits on its input (alive when it is measured)
    burn = ("import sys, time; t = time.process_time(); "
            "[0 for _ in iter(lambda: time.process_time() - t > 0.3, True)]; print('ok', flush=True); "
            "sys.stdin.read()")
    before = record.children_cpu()
    child = subprocess.Popen([sys.executable, "-c", burn], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ok"
        after = record.children_cpu()
    finally:
        child.communicate("")
    assert child.pid not in before and after[child.pid] >= 0.3
