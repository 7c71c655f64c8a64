"""Ctrl-C in a terminal (SIGINT to the process group) while the loky workers start or work: one
line, exit status 130, no worker left, and the rerun writes the bytes of an uninterrupted run
(the toy stages of helpers.toy_stages in a subprocess)."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import pytest

from posepipe.core.executor import plan_stage

from helpers.digests import file_digest
from helpers.processes import wait_for
from helpers.toy_stages import clean_run_squares, toy_cli

INTERRUPTED = "posepipe: interrupted; the running stage wrote nothing, finished stages are kept (rerun to go on)"


# a sitecustomize that holds every loky worker in its start-up (before it has imported joblib)
# holds each loky worker in its start-up: one started afresh as it starts, one forked from the fork
# server (posepipe.core.parallel.start_fork_server) as it is forked
WORKER_START_HOOK = """
import os, sys, time
mark = os.environ.get("TOY_WORKER_START_MARK")

def hold():
    with open(mark, "a") as fh:
        fh.write(f"{os.getpid()}\\n")
    while True:
        time.sleep(1)

argv = " ".join(sys.orig_argv)
if mark and "popen_loky_posix" in argv:
    hold()
elif mark and "multiprocessing.forkserver" in argv:
    os.register_at_fork(after_in_child=hold)
"""


def ctrl_c_with_workers(proc: subprocess.Popen, ready) -> str:
    """Once ``ready()``, a terminal's Ctrl-C (SIGINT to the process group); the command's output,
    after it and every process it had started have ended."""
    from helpers.processes import alive, descendant_pids

    workers = []
    try:
        wait_for(ready, proc)
        workers = descendant_pids(proc.pid)
        assert workers and all(alive(pid) for pid in workers)
        os.killpg(proc.pid, signal.SIGINT)
        output = proc.communicate(timeout=60)[0].decode()
        wait_for(lambda: not any(alive(pid) for pid in workers), what="the workers to exit after Ctrl-C")
    finally:
        for pid in workers:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
    return output


def assert_interrupted_then_rerun_equals_clean_run(proc, output, workdir, tmp_path):
    assert proc.returncode == 130, output
    assert output.strip().splitlines() == [INTERRUPTED], output  # one line: no traceback, no warning
    assert not [p for p in workdir.iterdir() if p.name.startswith(".posepipe-tmp")]
    assert not plan_stage("toy-square", workdir).up_to_date
    assert toy_cli(workdir, "toy-square").wait(60) == 0
    assert file_digest(clean_run_squares(tmp_path)) == file_digest(workdir / "squares.h5")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_ctrl_c_while_the_workers_start_is_one_line_exit_130_no_worker_left_and_rerun_equals_clean_run(
        toy, workdir, tmp_path):
    """Ctrl-C in a terminal (SIGINT to the whole process group) while both loky workers are in
    their start-up: one ``interrupted`` line and nothing else (a worker interrupted there prints
    a traceback of its own), exit status 130, no temporary output, every process gone, and the
    rerun writes the bytes of an uninterrupted run."""
    assert toy_cli(workdir, "toy", "source", "--count", "20").wait(60) == 0
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(WORKER_START_HOOK)
    started = tmp_path / "started"
    path = os.pathsep.join([str(hook)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    proc = toy_cli(workdir, "toy-square", "--jobs", "2",
                   env_extra={"TOY_WORKER_START_MARK": str(started), "PYTHONPATH": path}, new_session=True)
    output = ctrl_c_with_workers(proc, lambda: started.exists() and len(started.read_text().split()) >= 2)
    assert_interrupted_then_rerun_equals_clean_run(proc, output, workdir, tmp_path)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_ctrl_c_mid_items_is_one_line_exit_130_no_worker_left_and_rerun_equals_clean_run(toy, workdir, tmp_path):
    """The same, with both workers in the middle of an item."""
    assert toy_cli(workdir, "toy", "source", "--count", "20").wait(60) == 0
    mark = tmp_path / "mark"
    # every item waits forever (to be interrupted): once two are marked, both workers are in one
    proc = toy_cli(workdir, "toy-square", "--jobs", "2", env_extra={"TOY_MARK": str(mark), "TOY_STOP_AFTER": "1"},
                   new_session=True)
    output = ctrl_c_with_workers(proc, lambda: mark.exists() and len(mark.read_text().split()) >= 2)
    assert_interrupted_then_rerun_equals_clean_run(proc, output, workdir, tmp_path)
