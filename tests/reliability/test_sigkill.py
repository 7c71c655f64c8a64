"""Reliability: every stage killed with SIGKILL while it works, then rerun.

The module builds the small synthetic chain once, in-process (the uninterrupted reference).
Each test moves one stage's output aside, starts the same stage as a ``posepipe`` subprocess,
kills it (SIGKILL) a seeded random delay after its temporary output ``.posepipe-tmp-*``
appears, checks that nothing partial is taken as valid, reruns the command and compares
every output file with the reference. The last two tests kill a toy stage (helpers.toy_stages)
with its loky workers: the parent alone, or the whole command mid-stage.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from posepipe.cli.app import COMMON, make_stage_command, stage_values
from posepipe.core import registry
from posepipe.core.executor import plan_stage
from posepipe.core.manifest import effective_manifest

from helpers.digests import file_digest, output_digests
from helpers.processes import kill_mid_work, run_posepipe, temporaries, wait_for
from helpers.small_chain import CHAIN, VALUES, build_chain, cli_args, move_aside, remove, stage_output
from helpers.toy_stages import clean_run_squares, toy_cli

NAMES = [name for name, _ in CHAIN]


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The whole chain, uninterrupted: work directory, each output's digests, each stage's seconds."""
    workdir = tmp_path_factory.mktemp("kill") / "work"
    seconds = build_chain(workdir, NAMES[-1])
    digests = {name: output_digests(stage_output(name, workdir)) for name in NAMES}
    return workdir, digests, seconds


def seeded(name: str, salt: int = 0) -> np.random.Generator:
    return np.random.default_rng([9, NAMES.index(name), salt])


@pytest.mark.parametrize("name", NAMES)
def test_flags_set_the_values_of_the_in_process_chain(name):
    """The subprocess commands below have the reference's manifest (so the same cache key)."""
    entry = registry.entry(name)
    args = cli_args(name, VALUES[name])
    ctx = make_stage_command(entry).make_context(entry.command[-1], args[len(entry.command):])
    stage = registry.load(name)
    from_flags = stage_values(stage, {k: v for k, v in ctx.params.items() if k not in COMMON})
    assert effective_manifest(stage, from_flags) == effective_manifest(stage, VALUES[name])


@pytest.mark.parametrize("name", NAMES)
def test_sigkill_mid_stage_leaves_nothing_valid_and_rerun_equals_uninterrupted(name, chain, tmp_path):
    workdir, digests, seconds = chain
    values = VALUES[name]
    output = stage_output(name, workdir)
    args = cli_args(name, values) + ["--jobs", "1"]
    # The reference is an uninterrupted run of the same command: a fresh process, like the rerun
    # (torch's floats in a long-lived test process that has run other stages may differ in the
    # last bit; every subprocess run gives the same bytes).
    reference = run_posepipe(args + ["--force"], workdir, tmp_path)
    assert reference.returncode == 0, reference.output
    expected = output_digests(output)
    if name not in ("evaluate", "report"):  # the CPU-only stages also equal the in-process chain
        assert expected == digests[name]
    move_aside(output, tmp_path / "reference")

    kill = kill_mid_work(args, workdir, output, tmp_path, seeded(name), max_delay=max(0.5 * seconds[name], 0.02),
                            reset=lambda: remove(output))
    print(f"{name}: killed on attempt {kill.attempts}, {kill.delay:.3f} s after its temporary output appeared")
    assert kill.leftovers
    # nothing partial is taken as valid: no output, the plan says it must run
    assert not output.exists()
    plan = plan_stage(name, workdir, values)
    assert not plan.up_to_date and plan.reasons

    done = run_posepipe(args, workdir, tmp_path)
    assert done.returncode == 0, done.output
    assert done.output.strip().splitlines()[-1] == str(output)
    assert not temporaries(output)  # the killed run's leftovers are cleaned by the rerun
    assert output_digests(output) == expected
    assert plan_stage(name, workdir, values).up_to_date


@pytest.mark.parametrize("name", ["synth-renderforcnn", "crop", "evaluate"])
def test_sigkill_of_a_forced_rerun_keeps_the_old_output(name, chain, tmp_path):
    """``--force`` over a valid output, killed: the old output is untouched and still valid."""
    workdir, digests, seconds = chain
    values = VALUES[name]
    output = stage_output(name, workdir)
    args = cli_args(name, values) + ["--jobs", "1", "--force"]
    before = output_digests(output)
    kill = kill_mid_work(args, workdir, output, tmp_path, seeded(name, 1), max_delay=max(0.5 * seconds[name], 0.02))
    assert kill.leftovers
    assert output_digests(output) == before
    assert plan_stage(name, workdir, values).up_to_date
    # a plain rerun trusts the old output, never the leftover
    done = run_posepipe(cli_args(name, values), workdir, tmp_path)
    assert done.returncode == 0 and "up to date" in done.output, done.output
    assert output_digests(output) == before


def test_sigkill_of_parallel_crop_with_its_workers(chain, tmp_path):
    """``--jobs 2``: the whole process group (main process and loky workers) is killed."""
    workdir, digests, seconds = chain
    output = stage_output("crop", workdir)
    args = cli_args("crop", VALUES["crop"]) + ["--jobs", "2"]
    move_aside(output, tmp_path / "reference")
    kill = kill_mid_work(args, workdir, output, tmp_path, seeded("crop", 2), max_delay=max(seconds["crop"], 0.05),
                            reset=lambda: remove(output))
    assert kill.leftovers and not output.exists()
    assert not plan_stage("crop", workdir, VALUES["crop"]).up_to_date
    done = run_posepipe(args, workdir, tmp_path)
    assert done.returncode == 0, done.output
    assert output_digests(output) == digests["crop"]


# --------------------------------------------------------------------------- the toy stages' loky workers

@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_sigkill_of_the_parent_alone_ends_its_loky_workers(toy, workdir, tmp_path):
    """``kill -9`` of posepipe only (not its process group): its workers, one of them stuck in an
    item that never ends, exit by themselves instead of computing for nobody."""
    from helpers.processes import alive, descendant_pids

    assert toy_cli(workdir, "toy", "source", "--count", "20").wait(60) == 0
    mark = tmp_path / "mark"
    proc = toy_cli(workdir, "toy-square", "--jobs", "2", env_extra={"TOY_MARK": str(mark), "TOY_STOP_AFTER": "2"})
    workers = []
    try:
        wait_for(lambda: mark.exists() and len(mark.read_text().split()) >= 2, proc)
        workers = descendant_pids(proc.pid)
        assert workers and all(alive(pid) for pid in workers)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        wait_for(lambda: not any(alive(pid) for pid in workers), what="the workers of the killed parent to exit")
    finally:
        for pid in workers:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert not plan_stage("toy-square", workdir).up_to_date


def test_sigkill_mid_stage_leaves_nothing_valid_then_rerun_equals_clean_run(toy, workdir, tmp_path):
    assert toy_cli(workdir, "toy", "source", "--count", "20").wait(60) == 0
    kill_after = int(np.random.default_rng(0).integers(1, 19))  # a random point, seeded
    mark = tmp_path / "mark"
    proc = toy_cli(workdir, "toy-square", "--jobs", "1",
                   env_extra={"TOY_MARK": str(mark), "TOY_STOP_AFTER": str(kill_after)})
    wait_for(lambda: mark.exists() and len(mark.read_text().split()) >= kill_after, proc)
    assert proc.poll() is None  # it stopped after item kill_after: the kill lands mid-stage
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    plan = plan_stage("toy-square", workdir)
    assert not plan.up_to_date  # no partial output is taken as valid
    assert toy_cli(workdir, "toy-square").wait(60) == 0
    assert not [p for p in workdir.iterdir() if p.name.startswith(".posepipe-tmp")]
    assert file_digest(clean_run_squares(tmp_path)) == file_digest(workdir / "squares.h5")
