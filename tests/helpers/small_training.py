"""A small mg+ training on a write_fixture work directory (16 px, K = 4), for the loop's tests."""

from __future__ import annotations

from pathlib import Path

from posepipe.core.executor import execute_stage

SMALL = {"model": "mg+", "network.backbone": "small", "network.image_size": 16, "network.head_widths": [16, 8],
         "network.bin_delta_width": 4, "epochs": 2, "data.steps_per_epoch": 3, "data.workers": 0,
         "device": "cpu", "loss.k": 4, "data.dictionary": "dictionary.h5", "loss.warmup_epochs": 0, "seed": 3}


def train(workdir: Path, **values) -> Path:
    """The run folder of a train stage on ``workdir`` with :data:`SMALL` and ``values`` (dotted keys)."""
    return Path(execute_stage("train", workdir, values={**SMALL, **values}).output)
