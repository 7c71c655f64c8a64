"""What per-category pose networks cost at ObjectNet3D's 100 classes against Pascal3D+'s 12:
parameters, training-state memory, peak memory and the time of a training step.

    .venv/bin/python bench/category_heads.py                  # about 30 min on 2 busy cores
    .venv/bin/python bench/category_heads.py --steps 3 --threads 1 --no-resnet50 --budget-min 20

The network is the paper's mg+ (K = 16, a Delta network per bin, per-category pose networks;
``posepipe.models.network.PoseNetwork`` built from the train stage's defaults) trained by bare
steps: forward, the mg+ loss, backward and an AdamW step (foreach) on random images and targets
already in memory, each configuration in a fresh process (its peak resident memory is its own).

- The demo's CPU recipe: ``small_flat`` at 48 px, ``threads`` torch threads, the balanced
  batches of r = 5 rendered + 5 real images a category (12 classes: 120 images a step; 100
  classes: 1,000), and 100 classes with the 12 classes' 120 images a step (12 of the 100
  categories present), each with BatchNorm over the whole batch (``batch_statistics = "batch"``,
  the default: every category's network runs on every sample) and per category (``"category"``).
- ResNet-50 at 224 px, a few steps at r = 1 (24 images, 12 categories present): 12 classes
  trained; 100 classes counted on PyTorch's meta device (parameters and training state exactly,
  nothing allocated): its training state alone is larger than this machine's free memory.

Training state: parameters + gradients + AdamW's two moments, 16 bytes a parameter in fp32.
A step's cost is the CPU seconds of the process (``time.process_time``, ``--threads`` threads):
what the work is, whatever else the machine runs; the wall seconds are printed beside it. The
rows run cheapest first; once ``--budget-min`` minutes have passed the rest are listed as not run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import record

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

R = 5
CLASSES_100 = tuple(f"class{i:03d}" for i in range(100))


def network_config(backbone: str, size: int, classes: int, statistics_: str) -> dict:
    """The train stage's mg+ network config for ``classes`` categories (defaults otherwise)."""
    from posepipe.core.registry import load
    from posepipe.training.config import TrainConfig
    from posepipe.training.run import network_config as config_of

    manifest = load("train").defaults({"model": "mg+"})
    manifest["network"].update({"backbone": backbone, "image_size": size, "pretrained": "none",
                                "batch_statistics": statistics_})
    manifest["loss"].update({"k": 16, "warmup_epochs": 0})
    config = TrainConfig.from_manifest(manifest)
    return config_of(config, list(CLASSES_100[:classes]), 16)


def counts(model) -> dict:
    head = sum(p.numel() for p in model.head.parameters())
    total = sum(p.numel() for p in model.parameters())
    return {"params": total, "head_params": head, "backbone_params": total - head,
            "state_mib": 16 * total / 2**20}


def child(spec: dict) -> dict:
    """One configuration in this process: counts, and (unless ``meta``) timed steps."""
    import torch

    from posepipe.models.heads import GroupLayout
    from posepipe.models.losses import per_sample_loss
    from posepipe.models.network import PoseNetwork

    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    config = network_config(spec["backbone"], spec["size"], spec["classes"], spec["statistics"])
    if spec.get("meta"):
        with torch.device("meta"):
            model = PoseNetwork(config)
        return counts(model)
    model = PoseNetwork(config).train()
    out = counts(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.05, foreach=True)
    present, per = spec["present"], 2 * spec["r"]
    n = present * per
    category = torch.arange(present).repeat_interleave(per) * (spec["classes"] // present)
    layout = GroupLayout(category, spec["classes"])
    gen = torch.Generator().manual_seed(1)
    images = model.normalise(torch.randint(0, 256, (n, spec["size"], spec["size"], 3), dtype=torch.uint8,
                                           generator=gen))
    target = (torch.rand(n, 3, generator=gen) - 0.5) * 2.0
    label = torch.randint(0, 16, (n,), generator=gen)
    times, cpu = [], []
    for step in range(spec["steps"] + 1):  # the first step (allocations) is not timed
        tic, cpu_tic = time.perf_counter(), time.process_time()
        outputs = model(images, category, layout)
        loss = per_sample_loss("mg+", "axis-angle", outputs, target, label, None, model.centers[category],
                               alpha=10.0).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step:
            times.append(time.perf_counter() - tic)
            cpu.append(time.process_time() - cpu_tic)
    out.update({"images": n, "step_s": statistics.median(times), "step_cpu_s": statistics.median(cpu),
                "steps": len(times),
                "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})
    return out


def run_child(spec: dict) -> dict:
    done = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True,
                          env={**os.environ, "POSEPIPE_BENCH_RECORD": "0"})
    if done.returncode != 0:
        raise RuntimeError(f"{spec} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3, help="timed steps a configuration (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the demo trains with 1)")
    parser.add_argument("--no-resnet50", action="store_true")
    parser.add_argument("--budget-min", type=float, default=35.0, help="minutes after which no row starts")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return
    base = {"backbone": "small_flat", "size": 48, "threads": args.threads, "steps": args.steps, "r": R}
    rows = [("small_flat 48 px", 12, 12, "batch"), ("small_flat 48 px", 12, 12, "category"),
            ("small_flat 48 px", 100, 12, "category"), ("small_flat 48 px", 100, 12, "batch"),
            ("small_flat 48 px", 100, 100, "category"), ("resnet50 224 px", 12, 12, "category"),
            ("small_flat 48 px", 100, 100, "batch")]
    start = time.monotonic()

    def within_budget(what: str) -> bool:
        if time.monotonic() - start < 60 * args.budget_min:
            return True
        lines.append(f"| {what} | not run: past the {args.budget_min:g}-minute budget |")
        print(lines[-1], flush=True)
        return False

    lines = [f"mg+ (K = 16, per-bin Delta), AdamW, {args.threads} torch thread(s), median of {args.steps} steps "
             f"after one untimed; load average at the start {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", "",
             "| network | classes | categories a step | images a step | BatchNorm statistics | parameters | "
             "of them heads | training state MiB | peak RSS MiB | CPU s a step | CPU ms an image | wall s a step |",
             "| --- | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]

    def line(name, classes, present, stats, m):
        cells = [name, str(classes)]
        if "step_s" in m:
            cells += [str(present), str(m["images"]), stats]
        else:
            cells += ["-", "-", stats]
        cells += [f"{m['params']:,}", f"{m['head_params']:,}", f"{m['state_mib']:,.0f}"]
        if "step_s" in m:
            cells += [f"{m['peak_rss_mib']:,.0f}", f"{m['step_cpu_s']:.2f}",
                      f"{1000 * m['step_cpu_s'] / m['images']:.1f}", f"{m['step_s']:.1f}"]
        else:
            cells += ["not run", "-", "-", "-"]
        return "| " + " | ".join(cells) + " |"

    big = {**base, "backbone": "resnet50", "size": 224, "r": 1, "steps": min(args.steps, 2)}
    if not args.no_resnet50:  # counted first: no steps, nothing allocated
        m = run_child({**big, "classes": 100, "present": 12, "statistics": "category", "meta": True})
        lines.append(line("resnet50 224 px (meta device)", 100, 12, "any", m))
        print(lines[-1], flush=True)
    for name, classes, present, stats in rows:
        if name.startswith("resnet50") and args.no_resnet50:
            continue
        if not within_budget(f"{name}, {classes} classes, {present} a step, {stats}"):
            continue
        spec = big if name.startswith("resnet50") else base
        m = run_child({**spec, "classes": classes, "present": present, "statistics": stats})
        lines.append(line(name, classes, present, stats, m))
        print(lines[-1], flush=True)
    lines += ["", f"load average at the end {os.getloadavg()[0]:.1f}"]
    text = "\n".join(lines)
    record.results(text)


if __name__ == "__main__":
    if "--child" in sys.argv:
        main()
    else:
        sys.exit(record.run("category_heads", main, markdown=True))
