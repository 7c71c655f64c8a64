"""The one registry of stages, used by the CLI, ``posepipe run``/``status`` and the tests.

Stage modules are imported lazily (importing torch for ``posepipe --help`` would be slow),
so the table below carries the command path and a one-line summary of each stage.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from posepipe.core.stage import Stage


@dataclass(frozen=True)
class Entry:
    name: str  # registry name, e.g. "prepare-pascal3d"
    module: str  # module in posepipe.stages
    command: tuple[str, ...]  # CLI path, e.g. ("prepare", "pascal3d")
    summary: str


# Chain order: `posepipe run` runs these in this order.
ENTRIES: tuple[Entry, ...] = (
    Entry("synth-pascal3d", "synth_pascal3d", ("synth", "pascal3d"),
          "Write a synthetic dataset in the PASCAL3D+ release 1.1 on-disk format."),
    Entry("synth-renderforcnn", "synth_renderforcnn", ("synth", "renderforcnn"),
          "Write synthetic rendered images in the Render-for-CNN layout and naming."),
    Entry("prepare-pascal3d", "prepare_pascal3d", ("prepare", "pascal3d"),
          "Read a PASCAL3D+ release (annotations, CAD models, splits) into annotations.h5."),
    Entry("prepare-renderforcnn", "prepare_renderforcnn", ("prepare", "renderforcnn"),
          "Index and resize Render-for-CNN images into rendered.h5."),
    Entry("crop", "crop", ("crop",), "Cut the ground-truth boxes of the selected objects into crops.h5."),
    Entry("jitter", "jitter", ("jitter",), "3D pose jittering through CAD-point homographies into jitter.h5."),
    Entry("dictionary", "dictionary", ("dictionary",), "K-Means pose dictionaries, labels and soft labels."),
    Entry("train", "train", ("train",), "Train one of the paper's models (re, rg, c, mg+, ...)."),
    Entry("evaluate", "evaluate", ("evaluate",), "Predict and score a run: MedErr, Acc_pi/6, detection AP/AVP."),
    Entry("report", "report", ("report",), "Tables and figures of every run, beside the paper's numbers."),
)

BY_NAME = {e.name: e for e in ENTRIES}


def entry(name: str) -> Entry:
    from posepipe.core.errors import InputError

    try:
        return BY_NAME[name]
    except KeyError:
        import difflib

        close = difflib.get_close_matches(name, BY_NAME, n=1)
        hint = f"did you mean {close[0]!r}?" if close else "see `posepipe --help`"
        raise InputError(f"unknown stage {name!r}", hint=hint) from None


def load(name: str) -> Stage:
    """Import the stage module and return its ``STAGE``."""
    e = entry(name)
    module = importlib.import_module(f"posepipe.stages.{e.module}")
    stage = module.STAGE
    if stage.name != e.name:
        raise RuntimeError(f"posepipe.stages.{e.module} defines stage {stage.name!r}, registry says {e.name!r}")
    return stage


def chain(until: str | None = None) -> list[str]:
    names = [e.name for e in ENTRIES]
    if until is None:
        return names
    entry(until)
    return names[: names.index(until) + 1]
