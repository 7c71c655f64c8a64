"""Training speed: posepipe's training loop against the bare step of the same network.

    .venv/bin/python bench/train.py [--quick] [--threads N]
    .venv/bin/python bench/train.py --device cuda --per-category 4 --config resnet50:224:bf16 --config resnet50:224:fp32
    .venv/bin/python bench/train.py --threads 1 --config small_flat:48:bf16 --augment
    .venv/bin/python bench/train.py --threads 1 --config small_flat:48:fp32 --config small_flat:48:fp32:16

For each configuration the same mg+ network (K = 16, one Delta network per bin, per-category
heads and GroupedBatchNorm), the same 12-category balanced batches (r = 3 by default: 72 images
a step; ``--per-category 4``: 96) and the same precision are trained twice, alternately, in this
process:

- ``loop``: posepipe's ``train_trial`` on a fixture work directory (rendered.h5, jitter.h5 with
  stored patches, dictionary.h5; ``data.preload`` on, so images are gathered from memory) -
  the rate it logs over its steps (data, normalisation, per-step learning rate, training
  error, progress bar and the optimiser step included; checkpoint writing excluded);
- ``bare``: forward + mg+ loss + backward + AdamW (foreach) step of the same network on the
  same batches already in memory (on the device) as normalised tensors, their per-category
  layouts made beforehand.

It prints samples/s of both and the ratio loop / bare (target: >= 0.8); a bf16 configuration
is skipped on a device without native bf16. ``--augment`` also
times the loop with the train stage's 2D augmentation on (``[augment]``: shifts of up to 4
pixels, brightness, contrast and saturation 0.4), alternately with the other two, and prints its
rate and ratio to bare as well. Run it on an
idle machine: the ratio is robust to steady load, not to load that changes between runs.
``--compile`` also times the bare step through ``torch.compile`` (the train stage's
``compile = true``: the feature network's forward and backward) against the eager bare step,
alternately, each after one untimed step (``eager*``, ``compiled*``, their ratio), and the first
compiled step (the compile, with torch's compile cache cold in the first run only).
``--paths`` also times the bare step in the other fp32 paths of the CPU, alternately with the
default (contiguous tensors through oneDNN): ``channels_last`` (oneDNN's blocked convolutions),
and oneDNN off (``torch.backends.mkldnn``: ATen's own convolutions), each as a ratio to the
default. ``--device cuda`` measures both on the GPU (the paper's ResNet-50 at 224 px in bf16 and fp32
with the ``--config`` lines above; a CUDA step is timed to its last kernel).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import record

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

import torch
from demo_levers import LEVERS

from posepipe.core.registry import load
from posepipe.datasets.sampler import epoch_batches
from posepipe.models.heads import GroupLayout
from posepipe.models.losses import per_sample_loss
from posepipe.pascal3d.layout import CLASSES
from posepipe.testing.train_fixtures import write_fixture
from posepipe.training.config import TrainConfig
from posepipe.training.data import MemoryData
from posepipe.training.devices import resolve_device
from posepipe.training.loop import (
    TrainSetup,
    bf16_native,
    build_network,
    make_optimizer,
    resolve_precision,
    train_trial,
)
from posepipe.training.run import prepare
from posepipe.training.seeds import derive_seed

# torch says so once on any CPU when oneDNN's flags are set (bench --paths); nothing to act on here
warnings.filterwarnings("ignore", message="TF32 acceleration on top of oneDNN")

# the [augment] table of bench/demo_levers.py's shift-colour lever
AUGMENTED = {key.split(".", 1)[1]: value for key, value in LEVERS["shift-colour"].items()}


def manifest_for(backbone: str, size: int, precision: str, steps: int, device: str = "cpu",
                 per_category: int = 3, width: int = 0) -> dict:
    stage = load("train")
    m = stage.defaults({"model": "mg+"})
    # random initialisation: speed does not depend on the weights, and no download is needed
    m["network"].update({"backbone": backbone, "image_size": size, "pretrained": "none", "width": width})
    m["data"].update({"steps_per_epoch": steps, "per_category": per_category, "workers": 0, "preload": True})
    m["loss"].update({"k": 16, "warmup_epochs": 0})
    m["optim"].update({"name": "adamw", "lr": 2e-3, "weight_decay": 0.05, "schedule": "cosine", "warmup_steps": 2})
    m.update({"epochs": 1, "device": device, "precision": precision})
    return m


def loop_rate(config: TrainConfig, workdir: Path, data, network: dict, run: int, device: torch.device) -> float:
    lines = []
    train_trial(TrainSetup(config, data, network, device, log=lines.append), run, workdir / f"loop-{run}")
    line = [x for x in lines if "samples/s" in x][-1]
    return float(line.rsplit(",", 1)[1].split()[0])


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bare_step_rate(config: TrainConfig, data, network: dict, memory: MemoryData, device: torch.device,
                   compiled: bool = False, skip_first: bool = False, memory_format=None,
                   onednn: bool = True) -> tuple[float, float]:
    """(samples/s of the bare step, seconds of its first step). ``compiled``: the feature network
    through ``torch.compile`` (:meth:`~posepipe.models.network.PoseNetwork.compile_features`);
    ``skip_first``: the rate leaves the first step out (where a compile happens);
    ``memory_format``: the images' and network's layout (default the loop's: channels_last in
    bf16, else contiguous); ``onednn`` False: oneDNN (mkldnn) off for the whole step."""
    with torch.backends.mkldnn.flags(enabled=onednn):
        return _bare_step_rate(config, data, network, memory, device, compiled, skip_first, memory_format)


def _bare_step_rate(config: TrainConfig, data, network: dict, memory: MemoryData, device: torch.device,
                    compiled: bool, skip_first: bool, memory_format) -> tuple[float, float]:
    precision = resolve_precision(config.precision, device, network["backbone"])
    model = build_network(config.network, network, data, derive_seed(0, 99))
    fmt = memory_format or (torch.channels_last if precision == "bf16" else torch.contiguous_format)
    model = model.to(device, memory_format=fmt).train()
    if compiled:
        model.compile_features()
    opt = make_optimizer(model, config.optim)
    steps, r = config.data.steps_per_epoch, config.data.per_category
    batches = [memory.batch(items) for items in epoch_batches(data, r, steps, 0, 0, 0, list(range(len(data.classes))))]
    layouts = [GroupLayout(b["category"], len(data.classes), device) for b in batches]
    batches = [{k: v.to(device) if torch.is_tensor(v) else v for k, v in b.items()} for b in batches]
    inputs = [(model.normalise(b["image"]).contiguous(memory_format=fmt), b, layout)
              for b, layout in zip(batches, layouts)]

    def step(x, b, layout):
        if precision == "bf16":
            with torch.autocast(device.type, dtype=torch.bfloat16):
                out = model(x, b["category"], layout)
        else:
            out = model(x, b["category"], layout)
        out = {k: v.float() for k, v in out.items()}
        loss = per_sample_loss("mg+", "axis-angle", out, b["target"], b["label"], None,
                               model.centers[b["category"]], alpha=10.0).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    _synchronize(device)
    tic = time.monotonic()  # the first step (allocations) counts, as in the loop's rate, unless skip_first
    step(*inputs[0])
    _synchronize(device)
    first = time.monotonic() - tic
    timed = inputs[1:] if skip_first else inputs
    if skip_first:
        tic = time.monotonic()
    for x, b, layout in inputs[1:]:
        step(x, b, layout)
    _synchronize(device)
    return len(timed) * len(inputs[0][0]) / (time.monotonic() - tic), first


def bare_rate(config: TrainConfig, data, network: dict, memory: MemoryData, device: torch.device) -> float:
    return bare_step_rate(config, data, network, memory, device)[0]


def parse_config(text: str) -> tuple[str, int, str, int]:
    """``BACKBONE:PX:PRECISION[:WIDTH]`` (``resnet50:224:bf16``, ``small_flat:48:fp32:16``) as a
    (backbone, size, precision, width) row; the width (``network.width``, small networks only)
    is 0, the network's own, unless given."""
    parts = text.split(":")
    if len(parts) not in (3, 4) or not all(p.isdigit() for p in parts[1:2] + parts[3:]):
        raise argparse.ArgumentTypeError(f"{text!r}: expected BACKBONE:PX:PRECISION[:WIDTH], e.g. resnet50:224:bf16 "
                                         "or small_flat:48:fp32:16")
    return parts[0], int(parts[1]), parts[2], int(parts[3]) if len(parts) == 4 else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and configurations")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the manifest's threads)")
    parser.add_argument("--repeats", type=int, default=2, help="alternating loop / bare measurements")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (the loop's --device)")
    parser.add_argument("--config", action="append", type=parse_config, metavar="BACKBONE:PX:PRECISION[:WIDTH]",
                        help="a configuration to measure instead of the default ones (repeatable), e.g. "
                             "resnet50:224:bf16, or small_flat:48:fp32:16 (16 channels wide)")
    parser.add_argument("--steps", type=int, default=0, help="steps a measurement (default 20, --quick 6)")
    parser.add_argument("--per-category", type=int, default=3,
                        help="r: images of each source per category and step (3: 72 a step; 4: 96)")
    parser.add_argument("--augment", action="store_true", help="also time the loop with [augment] on")
    parser.add_argument("--paths", action="store_true",
                        help="also time the bare step channels_last and with oneDNN off, as ratios to the default")
    parser.add_argument("--compile", action="store_true",
                        help="also time the bare step through torch.compile against the eager one, each after "
                             "one untimed step, and the first compiled step (the compile)")
    args = parser.parse_args(argv)
    record.variant("-".join(name for name, on in (("gpu", args.device != "cpu"), ("quick", args.quick)) if on))
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    steps = args.steps or (6 if args.quick else 20)
    configs = [("small_flat", 48, "fp32", 0), ("small_flat", 48, "bf16", 0), ("small", 48, "fp32", 0)]
    if not args.quick:
        configs += [("resnet18_s2", 64, "auto", 0), ("resnet18_s2", 64, "fp32", 0)]
    configs = args.config or configs
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu, {args.threads} threads"
    r = args.per_category
    print(f"torch {torch.__version__}, {where}, {steps} steps of 12 x ({r} + {r}) = {24 * r} images, "
          f"best of {args.repeats}")
    extra = f" {'augmented':>9} {'aug/bare':>9}" if args.augment else ""
    extra += f" {'eager*':>9} {'compiled*':>9} {'ratio':>6} {'compile s':>9}" if args.compile else ""
    extra += f" {'cl/bare':>8} {'noDNN/bare':>10}" if args.paths else ""
    print(f"{'backbone':>12} {'px':>3} {'width':>5} {'precision':>9} {'loop':>9} {'bare':>9} {'loop/bare':>9}" + extra)
    with tempfile.TemporaryDirectory() as tmp:
        for backbone, size, precision, width in configs:
            shown = width or "own"
            if precision == "bf16" and not bf16_native(device):
                print(f"{backbone:>12} {size:>3} {shown:>5} {precision:>9}   skipped: this {device.type} has no "
                      "native bf16")
                continue
            work = Path(tmp) / f"{backbone}-{size}-{precision}-{width}"
            write_fixture(work, classes=tuple(CLASSES), rendered_per_class=60, real_per_class=60, size=size, k=16)
            manifest = manifest_for(backbone, size, precision, steps, device.type, r, width)
            config = TrainConfig.from_manifest(manifest)
            paths = {name: work / f"{name}.h5" for name in ("rendered", "jitter", "dictionary")}
            data, network = prepare(config, paths, log=lambda line: None)
            memory = MemoryData(data, log=lambda line: None)
            picked = resolve_precision(precision, device, backbone)
            augmented_config = TrainConfig.from_manifest({**manifest, "augment": AUGMENTED})
            loops, bares, augmented, eager, compiled, compile_s = [], [], [], [], [], []
            channels_last, no_onednn = [], []
            for run in range(args.repeats):
                loops.append(loop_rate(config, work, data, network, run, device))
                bares.append(bare_rate(config, data, network, memory, device))
                if args.augment:
                    augmented.append(loop_rate(augmented_config, work, data, network, 100 + run, device))
                if args.compile:
                    eager.append(bare_step_rate(config, data, network, memory, device, skip_first=True)[0])
                    rate, first = bare_step_rate(config, data, network, memory, device, compiled=True,
                                                 skip_first=True)
                    compiled.append(rate)
                    compile_s.append(first)
                if args.paths:
                    channels_last.append(bare_step_rate(config, data, network, memory, device,
                                                        memory_format=torch.channels_last)[0])
                    no_onednn.append(bare_step_rate(config, data, network, memory, device, onednn=False)[0])
            loop, bare = max(loops), max(bares)
            label = precision if precision == picked else f"{precision}>{picked}"
            tail = f" {max(augmented):9.1f} {max(augmented) / bare:9.2f}" if augmented else ""
            if compiled:  # compile_s: the first run's (later ones find torch's compile cache)
                tail += (f" {max(eager):9.1f} {max(compiled):9.1f} {max(compiled) / max(eager):6.2f} "
                         f"{compile_s[0]:9.1f}")
            if channels_last:
                tail += f" {max(channels_last) / bare:8.2f} {max(no_onednn) / bare:10.2f}"
            print(f"{backbone:>12} {size:>3} {shown:>5} {label:>9} {loop:9.1f} {bare:9.1f} {loop / bare:9.2f}" + tail,
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(record.run("train", main))
