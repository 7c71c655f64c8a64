"""Speed of the posepipe.datasets items against the train stage's samples of the same datasets, same run.

    .venv/bin/python bench/datasets.py [--quick] [--workers 0,2]

Data: a fixture work directory (``posepipe.testing.train_fixtures``: rendered.h5 and a
materialised jitter.h5 with gzip-1 images, and dictionary.h5) of 3 classes at 64 px. Both
loaders draw the same balanced batches (r = 8: 48 images a batch) of one epoch:

- ``stage``: ``posepipe.training.data.TrainDataset`` (the datasets' ``sample(row)``, numpy) +
  ``epoch_batches`` + the loop's collate (what ``posepipe train`` runs when not preloading);
- ``datasets``: ``open_workdir(...).balanced_sampler`` through a plain ``DataLoader`` with
  torch's default collate (what the README example runs), with dictionary labels.

Prints samples/s of each and the ratio datasets / stage per worker count (wall-clock on a
shared machine: only the ratio within one run means something).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import record
import torch

from posepipe.datasets import open_workdir
from posepipe.datasets.sampler import epoch_batches
from posepipe.testing.train_fixtures import write_fixture
from posepipe.training import data as training_data
from posepipe.training.loop import _collate

CLASSES = ("aeroplane", "car", "chair")


def _rate(loader, repeat: int) -> float:
    best = 0.0
    for _ in range(repeat):
        start, n = time.perf_counter(), 0
        for batch in loader:
            n += len(batch["image"])
        best = max(best, n / (time.perf_counter() - start))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--workers", default="0,2")
    args = parser.parse_args()
    record.variant("quick" if args.quick else "")
    per_class = 60 if args.quick else 300
    steps, r, size, repeat = (4, 8, 64, 2) if args.quick else (12, 8, 64, 3)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        write_fixture(work, classes=CLASSES, rendered_per_class=per_class, real_per_class=per_class, size=size, k=8)
        paths = {"rendered": work / "rendered.h5", "jitter": work / "jitter.h5", "dictionary": work / "dictionary.h5"}
        data = training_data.load_training_data(paths, repr="axis-angle", convention="camera", sources="both", k=8,
                                                needs_dictionary=True, soft_labels=True, gamma=10.0, image_size=size)
        stage_set = training_data.TrainDataset(data)
        batches = epoch_batches(data, r, steps, 0, 0, 0, list(range(len(CLASSES))))
        wd = open_workdir(work, dictionary="dictionary.h5")
        sampler = wd.balanced_sampler(r=r, steps=steps)
        torch.set_num_threads(1)
        print(f"{len(CLASSES)} classes, {per_class} rendered + {per_class} real each, {size} px, "
              f"{steps} batches of {sampler.batch_size}")
        print("| workers | stage (samples/s) | datasets (samples/s) | datasets / stage |")
        print("|---:|---:|---:|---:|")
        for workers in (int(w) for w in args.workers.split(",")):
            stage = torch.utils.data.DataLoader(stage_set, batch_sampler=batches, num_workers=workers,
                                                collate_fn=_collate)
            ours = torch.utils.data.DataLoader(sampler.dataset, batch_sampler=sampler, num_workers=workers)
            a, b = _rate(stage, repeat), _rate(ours, repeat)
            print(f"| {workers} | {a:.0f} | {b:.0f} | {b / a:.2f} |")


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(record.run("datasets", main, markdown=True))
