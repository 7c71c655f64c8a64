"""Reliability: two real ``posepipe`` commands in one work directory at once (issue 9).

The first command is a slow ``synth pascal3d --out data/slow`` (it holds the work-directory
lock while it renders); the second, started once the first is working, either refuses the
lock with one clear line (the default) or waits for it (``POSEPIPE_LOCK_TIMEOUT``). Neither
may corrupt the other: both outputs are valid and equal to uninterrupted runs.
"""

from __future__ import annotations

import time

import pytest

import reliability_helpers as rh
from posepipe.execute import plan_stage

SLOW = {"per_class": 24, "classes": rh.CLASSES, "seed": 1, "out": "data/slow"}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Synthetic data, annotations.h5 and crops.h5 built in-process; the slow command's output digests."""
    workdir = tmp_path_factory.mktemp("lock") / "work"
    rh.build_chain(workdir, "crop")
    digests = {name: rh.output_digests(rh.stage_output(name, workdir)) for name in ("prepare-pascal3d", "crop")}
    slow_output = rh.stage_output("synth-pascal3d", workdir, SLOW)
    rh.execute_stage("synth-pascal3d", workdir, values=SLOW, runner=rh.quiet_runner())
    digests["slow"] = rh.output_digests(slow_output)
    rh.remove(slow_output)
    return workdir, digests, slow_output


def start_slow(workdir, tmp_path):
    """Start the slow command and return once it is working (its temporary output exists)."""
    proc = rh.start(rh.cli_args("synth-pascal3d", SLOW) + ["--jobs", "1", "--force"], workdir,
                    tmp_path / "slow.log")
    output = rh.stage_output("synth-pascal3d", workdir, SLOW)
    deadline = time.monotonic() + 120
    while proc.poll() is None and not rh.temporaries(output) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, (tmp_path / "slow.log").read_text()
    return proc


def check_slow_output(workdir, digests, slow_output, proc, tmp_path):
    assert proc.wait(300) == 0, (tmp_path / "slow.log").read_text()
    assert rh.output_digests(slow_output) == digests["slow"]
    assert plan_stage("synth-pascal3d", workdir, SLOW).up_to_date
    assert not rh.temporaries(slow_output)


def test_second_command_refuses_the_lock_with_one_clear_line(reference, tmp_path):
    workdir, digests, slow_output = reference
    slow = start_slow(workdir, tmp_path)
    try:
        second = rh.posepipe(rh.cli_args("prepare-pascal3d", {}) + ["--force", "--jobs", "1"], workdir, tmp_path)
        still_working = slow.poll() is None
    finally:
        check_slow_output(workdir, digests, slow_output, slow, tmp_path)
    assert still_working  # the refusal happened while the first held the lock
    assert second.returncode == 2, second.output
    assert second.error_lines == [line for line in second.output.splitlines() if line.strip()], second.output
    (line,) = second.error_lines
    assert f"work directory is in use by pid {slow.pid} (posepipe synth pascal3d" in line
    assert str(workdir) in line and "POSEPIPE_LOCK_TIMEOUT" in line
    # the refused command changed nothing
    assert rh.output_digests(workdir / "annotations.h5") == digests["prepare-pascal3d"]
    assert not rh.temporaries(workdir / "annotations.h5")
    assert plan_stage("prepare-pascal3d", workdir).up_to_date


def test_second_command_waits_for_the_lock_then_runs(reference, tmp_path):
    workdir, digests, slow_output = reference
    slow = start_slow(workdir, tmp_path)
    try:
        second = rh.posepipe(rh.cli_args("crop", rh.VALUES["crop"]) + ["--force", "--jobs", "1"], workdir, tmp_path,
                             env={"POSEPIPE_LOCK_TIMEOUT": "300"})
        first_done = slow.poll() is not None
    finally:
        check_slow_output(workdir, digests, slow_output, slow, tmp_path)
    assert second.returncode == 0, second.output
    assert f"waiting for the lock on {workdir}, held by pid {slow.pid}" in second.output
    assert first_done  # it ran only after the first had finished
    assert rh.output_digests(workdir / "crops.h5") == digests["crop"]
    assert plan_stage("crop", workdir, rh.VALUES["crop"]).up_to_date


def test_lock_wait_that_times_out_is_refused(reference, tmp_path):
    workdir, digests, slow_output = reference
    slow = start_slow(workdir, tmp_path)
    try:
        second = rh.posepipe(["status"], workdir, tmp_path)  # status reads only: it takes no lock
        third = rh.posepipe(rh.cli_args("crop", rh.VALUES["crop"]) + ["--force"], workdir, tmp_path,
                            env={"POSEPIPE_LOCK_TIMEOUT": "0.5"})
        still_working = slow.poll() is None
    finally:
        check_slow_output(workdir, digests, slow_output, slow, tmp_path)
    assert still_working
    assert second.returncode == 0 and "synth pascal3d" in second.output, second.output
    assert third.returncode == 2 and "waiting for the lock" in third.output, third.output
    assert len(third.error_lines) == 1 and "work directory is in use" in third.error_lines[0]
    assert rh.output_digests(workdir / "crops.h5") == digests["crop"]
