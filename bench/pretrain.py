"""Does a category-classification pretraining of the feature network buy mg+ accuracy per step?

    .venv/bin/python bench/pretrain.py --workdir bench-accuracy-work [--pretrain-steps 300] [--steps 300,150]

The CPU analogue of the paper's ImageNet initialisation, measured before building it into the
product: ``small_flat`` (48 px) plus a linear classifier is trained on the category of the
rendered images of a ``bench/accuracy.py`` work directory (its data stages must have run; no
pose labels are used), AdamW with the CPU recipe's lr, weight decay and warm-up + cosine
(``posepipe.training.loop.learning_rate``), batches of 72 drawn with replacement, 1 thread. Its
feature network's state_dict is then the ``--weights`` of ``posepipe train mg+`` (the whole
network trained from it, one phase), against the same training from scratch, for each step
budget. Both are selected on nothing: the script prints the held-out monitor's val MedErr
(every val crop) every 50 steps and the wall time of each part; the test split is not looked at.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import record

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy

from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner
from posepipe.datasets import open_workdir
from posepipe.models.backbones import IMAGENET_MEAN, IMAGENET_STD, build_backbone
from posepipe.training.config import OptimConfig
from posepipe.training.loop import Phase, learning_rate

BATCH = 72


def pretrain(workdir: Path, steps: int, size: int, out: Path, seed: int = 0) -> float:
    """Train small_flat + a linear classifier on the rendered images' categories; save the
    feature network's state_dict to ``out``. Returns the wall time in seconds."""
    torch.manual_seed(seed)
    rendered = open_workdir(workdir, image_size=size).rendered
    net, spec = build_backbone("small_flat", image_size=size)
    head = torch.nn.Linear(spec.feature_dim, len(rendered.classes))
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    recipe = accuracy.RECIPE
    optim = OptimConfig(name="adamw", lr=recipe["lr"], schedule="cosine", lr_decay=1.0,
                        warmup_steps=recipe["warmup_steps"], restart_per_phase=False, beta1=0.9, beta2=0.999,
                        eps=1e-8, weight_decay=recipe["weight_decay"])
    opt = torch.optim.AdamW(list(net.parameters()) + list(head.parameters()), lr=recipe["lr"],
                            weight_decay=recipe["weight_decay"], foreach=True)
    sampler = torch.utils.data.RandomSampler(rendered, replacement=True, num_samples=BATCH * steps,
                                             generator=torch.Generator().manual_seed(seed))
    loader = torch.utils.data.DataLoader(rendered, batch_size=BATCH, sampler=sampler, num_workers=0)
    start, hits = time.monotonic(), []
    for step, batch in enumerate(loader):
        for group in opt.param_groups:
            group["lr"] = learning_rate(optim, Phase("", 0, 1), 0, step, steps)
        logits = head(net((batch["image"].float() / 255 - mean) / std))
        loss = torch.nn.functional.cross_entropy(logits, batch["category"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        hits.append((logits.argmax(1) == batch["category"]).float().mean().item())
        if step % 50 == 0 or step == steps - 1:
            print(f"  pretrain step {step}: loss {loss.item():.3f}, batch accuracy (last 50 steps) "
                  f"{np.mean(hits[-50:]):.3f}", flush=True)
    torch.save(net.state_dict(), out)
    return time.monotonic() - start


def train_mg_plus(workdir: Path, name: str, steps: int, weights: Path | None) -> tuple[float, list[dict]]:
    """``train mg+`` with the benchmark's recipe for ``steps`` steps; (wall s, monitor points)."""
    values = {**accuracy.train_values("mg+", "axis-angle", name, "both", accuracy.CONFIG, trials=1),
              "data.steps_per_epoch": steps, "monitor.every": 50, "monitor.splits": ["val"]}
    if weights is not None:
        values["network.weights"] = str(weights)
    start = time.monotonic()
    execute_stage("train", workdir, values=values, runner=Runner(jobs=1, show_progress=False), log=lambda line: None)
    history = json.loads((workdir / "runs" / f"mg+-axis-angle-{name}" / "trial-0" / "history.json").read_text())
    return time.monotonic() - start, [p for e in history["epochs"] for p in e.get("monitor", [])]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=Path("bench-accuracy-work"))
    parser.add_argument("--pretrain-steps", type=int, default=300)
    parser.add_argument("--steps", default="300,150", help="mg+ step budgets, comma-separated")
    args = parser.parse_args()
    workdir = args.workdir.absolute()
    torch.set_num_threads(1)
    size = accuracy.CONFIG["data"]["size"]
    weights = workdir / f"pretrained-small_flat-{args.pretrain_steps}.pt"
    seconds = pretrain(workdir, args.pretrain_steps, size, weights)
    print(f"pretraining: {args.pretrain_steps} steps of {BATCH} rendered images in {seconds:.0f} s -> {weights}")
    print("| mg+ | steps | wall (s) | val MedErr (deg) by step |")
    print("| --- | ---: | ---: | --- |")
    for steps in (int(s) for s in args.steps.split(",")):
        for label, w in (("from the pretrained features", weights), ("from scratch", None)):
            name = f"pre{args.pretrain_steps}-s{steps}" if w is not None else f"scratch-s{steps}"
            wall, points = train_mg_plus(workdir, name, steps, w)
            curve = ", ".join(f"{p['step']}: {p['val']:.1f}" for p in points)
            print(f"| {label} | {steps} | {wall:.0f} | {curve} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(record.run("pretrain", main))
