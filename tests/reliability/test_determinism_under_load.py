"""Determinism under CPU load: the same command in fresh ``posepipe`` processes writes the same bytes.

For every stage of the small synthetic chain (``helpers.small_chain.CHAIN``; train with 2
epochs of 1 step, so two checkpoints), the stage is run twice as a fresh ``posepipe ...
--force`` process: once on an idle machine, once while busy processes spin on every core
(started before and stopped in a ``finally``). Every output file (``model.pt``, every
``checkpoint-epoch<j>.pt``, ``history.json``, ``manifest.json``, ``run.json``, the h5 files,
the report) must have the same SHA-256 both times.
"""

from __future__ import annotations

import os
import subprocess
import sys
from contextlib import contextmanager
from types import SimpleNamespace

import pytest

from posepipe.core.executor import execute_stage

from helpers.digests import output_digests
from helpers.processes import run_posepipe
from helpers.small_chain import CHAIN as SMALL_CHAIN
from helpers.small_chain import VALUES, cli_args, quiet_runner, remove, stage_output

TRAIN = {**VALUES["train"], "epochs": 2, "data.steps_per_epoch": 1}
CHAIN = [(name, TRAIN if name == "train" else values) for name, values in SMALL_CHAIN]
NAMES = [name for name, _ in CHAIN]


@contextmanager
def cpu_load():
    """One busy-looping process per core while the block runs."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)]
    try:
        yield
    finally:
        for proc in procs:
            proc.kill()
        for proc in procs:
            proc.wait()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("determinism") / "work"


@pytest.mark.parametrize("name", NAMES)
def test_fresh_processes_write_the_same_bytes_with_and_without_cpu_load(name, workdir, tmp_path):
    for upstream, values in CHAIN[: NAMES.index(name)]:  # a no-op when the previous tests built them
        execute_stage(upstream, workdir, values=values, runner=quiet_runner())
    values = dict(CHAIN)[name]
    output = stage_output(name, workdir, values)
    args = cli_args(name, values) + ["--jobs", "1", "--force"]

    idle = run_posepipe(args, workdir, tmp_path)
    assert idle.returncode == 0, idle.output
    expected = output_digests(output)
    assert expected
    if name == "train":
        files = set(expected)
        assert {"trial-0/model.pt", "trial-0/history.json", "trial-0/checkpoint-epoch1.pt",
                "trial-0/checkpoint-epoch2.pt"} <= files, files
    assert_same_bytes_under_load(args, output, expected, workdir, tmp_path)


def assert_same_bytes_under_load(args, output, expected, workdir, tmp_path):
    """Remove ``output``, rerun ``args`` in a fresh process with every core loaded, and compare
    the SHA-256 of every output file with ``expected`` (the idle run's)."""
    remove(output)
    with cpu_load():
        loaded = run_posepipe(args, workdir, tmp_path)
    assert loaded.returncode == 0, loaded.output
    got = output_digests(output)
    assert got == expected, sorted(k for k in expected if got.get(k) != expected[k])


@pytest.mark.parametrize("threads", [1, 3])
def test_train_uses_the_manifests_thread_count_and_restores_the_callers(threads, monkeypatch):
    """The thread count changes the bytes, so it is the manifest's, never the machine's or the caller's."""
    import torch

    from posepipe.training import run as train_run

    seen = []
    monkeypatch.setattr(train_run, "_train_all", lambda *args: seen.append(torch.get_num_threads()) or {})
    before = torch.get_num_threads()
    train_run.train_all(SimpleNamespace(threads=threads), inputs=None)
    assert seen == [threads]
    assert torch.get_num_threads() == before


def test_train_in_bf16_writes_the_same_bytes_in_fresh_processes_with_and_without_cpu_load(workdir, tmp_path):
    """The bf16 guarantee: with the same threads, bf16 autocast training is as repeatable as fp32
    (same bytes in fresh processes, idle or loaded); it differs from the fp32 model."""
    import json

    import torch

    from posepipe.training.loop import bf16_native

    if not bf16_native(torch.device("cpu")):
        pytest.skip("this CPU has no native bfloat16 (AMX / AVX512-BF16)")
    for upstream, values in CHAIN[: NAMES.index("train")]:
        execute_stage(upstream, workdir, values=values, runner=quiet_runner())
    values = {**TRAIN, "precision": "bf16", "name": "bf16"}
    output = stage_output("train", workdir, values)
    args = cli_args("train", values) + ["--jobs", "1", "--force"]
    idle = run_posepipe(args, workdir, tmp_path)
    assert idle.returncode == 0, idle.output
    expected = output_digests(output)
    history = json.loads((output / "trial-0" / "history.json").read_text())["epochs"]
    assert [e["precision"] for e in history] == ["bf16", "bf16"] and history[0]["channels_last"]
    assert_same_bytes_under_load(args, output, expected, workdir, tmp_path)
    fp32 = execute_stage("train", workdir, values={**TRAIN, "precision": "fp32", "name": "fp32"},
                         runner=quiet_runner()).output
    assert (fp32 / "trial-0" / "model.pt").read_bytes() != (output / "trial-0" / "model.pt").read_bytes()


def test_augmented_training_writes_the_same_bytes_in_fresh_processes_with_and_without_cpu_load(workdir, tmp_path):
    """Shifts and colour jitter are drawn from the run's seeds: the same bytes in fresh processes,
    idle or loaded, and another model than the plain run's."""
    for upstream, values in CHAIN[: NAMES.index("train")]:
        execute_stage(upstream, workdir, values=values, runner=quiet_runner())
    values = {**TRAIN, "augment.shift": 2, "augment.brightness": 0.3, "augment.contrast": 0.3,
              "augment.saturation": 0.3, "name": "augmented"}
    output = stage_output("train", workdir, values)
    args = cli_args("train", values) + ["--jobs", "1", "--force"]
    idle = run_posepipe(args, workdir, tmp_path)
    assert idle.returncode == 0, idle.output
    expected = output_digests(output)
    assert_same_bytes_under_load(args, output, expected, workdir, tmp_path)
    plain = execute_stage("train", workdir, values={**TRAIN, "name": "plain"}, runner=quiet_runner()).output
    assert (plain / "trial-0" / "model.pt").read_bytes() != (output / "trial-0" / "model.pt").read_bytes()
