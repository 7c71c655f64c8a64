"""Side-by-side groups of a chain: independent steps (the demo's trainings) run in the runner's
worker processes and give the bytes of one after another; a rerun does nothing."""

from pathlib import Path

import pytest

from posepipe.core import registry
from posepipe.core.executor import Step, run_chain, side_by_side
from posepipe.core.parallel import Runner
from posepipe.testing.train_fixtures import write_fixture

from helpers.digests import file_digest

SMALL = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16],
         "network.bin_delta_width": 8, "epochs": 1, "data.steps_per_epoch": 2, "data.workers": 0,
         "device": "cpu", "loss.k": 4, "data.dictionary": "dictionary.h5", "threads": 1}
MODELS = ("rg", "c", "mg")

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): file_digest(p)
            for p in sorted(folder.rglob("*")) if p.is_file() and "posepipe-stage" not in p.name}


def chain(jobs: int, workdir: Path, lines: list[str], group_jobs: int = 0):
    steps = [Step("train", {"model": m, **SMALL}, label=f"train {m}", group="train", group_jobs=group_jobs)
             for m in MODELS]
    return run_chain(steps, workdir, runner=Runner(jobs=jobs, show_progress=False), log=lines.append, announce=True)


def test_a_group_runs_side_by_side_with_the_bytes_of_one_after_another(tmp_path):
    """Also with more steps at once than workers (``group_jobs``): the cores shared by the
    operating system, the bytes unchanged."""
    outputs = {}
    for jobs, group_jobs, at_once in ((1, 0, 1), (2, 0, 2), (2, 3, 3)):
        folder = tmp_path / f"{jobs}-{group_jobs}"
        write_fixture(folder)
        lines: list[str] = []
        results = chain(jobs, folder, lines, group_jobs)
        assert [r.output.name for r in results] == [f"{m}-axis-angle" for m in MODELS]  # in step order
        assert not any(r.skipped for r in results)
        side = [line for line in lines if "side by side" in line]
        assert bool(side) == (jobs == 2), lines  # jobs 1: one after another, no group line
        assert not side or f"{at_once} at a time" in side[0], side
        outputs[at_once] = {m: digests(folder / "runs" / f"{m}-axis-angle") for m in MODELS}
        assert all(any(k.endswith("model.pt") for k in outputs[at_once][m]) for m in MODELS)
    assert outputs[1] == outputs[2] == outputs[3]
    lines = []
    again = chain(2, tmp_path / "2-0", lines)
    assert all(r.skipped for r in again)
    assert not any("side by side" in line for line in lines)  # checked in the parent: no worker started
    assert sum("up to date" in line for line in lines) == len(MODELS)


def test_side_by_side_only_with_process_workers_and_the_default_registry():
    assert side_by_side(Runner(jobs=2), 2)
    assert not side_by_side(Runner(jobs=1), 5)
    assert not side_by_side(Runner(jobs=2), 1)
    assert not side_by_side(Runner(jobs=2, backend="threading"), 3)  # threads share torch's seed
    with registry.use_registry(registry.default().with_entries()):
        assert not side_by_side(Runner(jobs=2), 3)  # workers import the default registry by name
