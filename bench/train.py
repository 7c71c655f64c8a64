"""Training speed on this machine's CPU: samples per second of one training step, and the
jitter data loader's rate against what the step consumes.

    .venv/bin/python bench/train.py [--quick]

Step: model mg+ (K = 16, one Delta network per bin), 12 categories, a balanced batch of
12 x (3 + 3) = 72 images (ResNet-50: 12 x (1 + 1) = 24, it is slow on CPU), Adam step included.
Loader: ``posepipe.training.data.TrainDataset`` over a fixture ``jitter.h5`` through
``posepipe.jitter.dataset.JitterSource`` (stored patches; warping from source photos is measured
by the jitter stage's own bench) plus resizing to the network size, with 0 and 2 DataLoader
workers. The ratio loader / step must stay above 1 (the loader is not the bottleneck).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from posepipe.models.losses import per_sample_loss
from posepipe.models.network import PoseNetwork
from posepipe.training.data import RENDERED, REAL, TrainDataset, load_training_data
from posepipe.testing.train_fixtures import write_fixture
from posepipe.pascal3d.layout import CLASSES


def step_rate(backbone: str, size: int, per_category: int, steps: int) -> float:
    config = {"model": "mg+", "repr": "axis-angle", "convention": "camera", "family": "bin-delta", "per_bin": True,
              "classes": list(CLASSES), "k": 16, "backbone": backbone, "image_size": size, "head_widths": [],
              "bin_delta_width": 0}
    torch.manual_seed(0)
    net = PoseNetwork(config).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    n = len(CLASSES) * 2 * per_category
    images = torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8)
    category = torch.arange(len(CLASSES)).repeat_interleave(2 * per_category)
    target = torch.randn(n, 3) * 0.5
    label = torch.randint(0, 16, (n,))
    centers = torch.randn(len(CLASSES), 16, 3)
    net.centers.copy_(centers)

    def one():
        out = net(net.normalise(images), category)
        loss = per_sample_loss("mg+", "axis-angle", out, target, label, None, net.centers[category], 10.0).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    one()  # warm-up (allocations)
    tic = time.perf_counter()
    for _ in range(steps):
        one()
    return steps * n / (time.perf_counter() - tic)


def loader_rate(size: int, workers: int, batches: int, folder: Path) -> float:
    write_fixture(folder, classes=("car",), rendered_per_class=8, real_per_class=400, size=224, k=4)
    manifest = {"repr": "axis-angle", "convention": "camera", "data": {"sources": "real", "classes": []},
                "loss": {"gamma": 10.0}}
    data = load_training_data(manifest, {"jitter": folder / "jitter.h5"}, 0, False, False, size)
    dataset = TrainDataset(data)
    rng = np.random.default_rng(0)
    batch = 72
    sampler = [[(REAL, int(r)) for r in rng.integers(0, 400, batch)] for _ in range(batches)]
    from posepipe.training.loop import _collate

    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=workers, collate_fn=_collate)
    tic = time.perf_counter()
    count = 0
    for b in loader:
        count += len(b["image"])
    return count / (time.perf_counter() - tic)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer steps")
    args = parser.parse_args(argv)
    steps = 2 if args.quick else 5
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CUDA available: {torch.cuda.is_available()}")
    rows = []
    for backbone, size, r, s in (("small", 64, 3, steps), ("small", 112, 3, steps), ("resnet50", 224, 1, 1)):
        rate = step_rate(backbone, size, r, s)
        rows.append((backbone, size, rate))
        print(f"train step  {backbone:>8} {size:>3} px: {rate:8.1f} samples/s", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (0, 2):
            for backbone, size, step in rows:
                rate = loader_rate(size, workers, 4 if args.quick else 10, Path(tmp) / f"w{workers}-{size}")
                print(f"loader {workers} workers {size:>3} px: {rate:8.1f} samples/s = {rate / step:6.1f} x the "
                      f"{backbone} step", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
