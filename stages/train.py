"""Stage ``train``: train one of the paper's models on the prepared data.

Reference (inputs, outputs and every stored field): ``docs/train.md``, section
"Reference: `posepipe train`".
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from posepipe.core.errors import InputError, did_you_mean
from posepipe.core.executor import produced_output
from posepipe.core.manifest import manifest_dir, merge, read_toml
from posepipe.core.stage import Argument, Check, Option, Producer, Stage
from posepipe.io import contracts as C
from posepipe.names import BACKBONES, CONVENTIONS, DEVICES, DICTIONARY_FREE, MODELS, PRECISIONS, REPRS
from posepipe.training.config import TrainConfig

CHECKS = {
    "model": Check(choices=MODELS),
    "repr": Check(choices=REPRS),
    "convention": Check(choices=CONVENTIONS),
    "device": Check(choices=DEVICES),
    "trials": Check(min=1),
    "threads": Check(min=1),
    "precision": Check(choices=PRECISIONS),
    "compile": Check(types=(str, bool), choices=("auto", True, False)),
    "data.preload": Check(types=(str, bool), choices=("auto", True, False)),
    "data.preload_max_mb": Check(min=0),
    "optim.name": Check(choices=("adam", "adamw")),
    "optim.schedule": Check(choices=("epoch", "cosine")),
    "optim.warmup_steps": Check(min=0),
    "epochs": Check(min=1),
    "data.sources": Check(choices=("both", "rendered", "real")),
    "data.per_category": Check(min=1),
    "data.steps_per_epoch": Check(min=0),
    "data.workers": Check(types=(int, str), min=0),  # a count, or "auto" (TrainConfig.check)
    "data.prefetch": Check(min=1),
    "data.classes": Check(types=(list,)),
    "network.backbone": Check(choices=BACKBONES),
    "network.image_size": Check(min=0),
    "network.width": Check(min=0),
    "network.head_widths": Check(types=(list,)),
    "network.bin_delta_width": Check(min=0),
    "network.batch_statistics": Check(choices=("source", "batch", "category")),
    "loss.k": Check(min=0),
    "loss.alpha": Check(min=0),
    "loss.gamma": Check(types=(float, int, str), min=0),  # a number, or "dictionary" (the paper's rule)
    "loss.warmup_model": Check(choices=("",) + MODELS),
    "loss.warmup_epochs": Check(min=0),
    "loss.warmup_alpha": Check(min=0),
    "optim.lr": Check(min=0),
    "optim.lr_decay": Check(min=0),
    "augment.shift": Check(min=0),
    "augment.brightness": Check(min=0, max=1),
    "augment.contrast": Check(min=0, max=1),
    "augment.saturation": Check(min=0, max=1),
    "monitor.every": Check(min=0),
    "monitor.objects": Check(min=0),
    "monitor.splits": Check(types=(list,)),
}


def defaults(values: dict) -> dict:
    """``train.toml`` merged with ``models/<model>.toml`` of the model on the command line."""
    base = read_toml(manifest_dir() / "train.toml")
    model = values.get("model") or base["model"]
    if model not in MODELS:
        raise InputError(f"unknown model {model!r}", hint=did_you_mean(model, MODELS, f"one of {', '.join(MODELS)}"))
    path = manifest_dir() / "models" / f"{model}.toml"
    merged = merge(base, read_toml(path), CHECKS, path)
    merged["model"] = model
    return merged


def run_name(manifest: dict) -> str:
    name = f"{manifest['model']}-{manifest['repr']}"
    return f"{name}-{manifest['name']}" if manifest["name"] else name


def output(manifest: dict) -> str:
    return f"{C.RUNS}/{run_name(manifest)}"


def _path(workdir: Path, value: str) -> Path:
    p = Path(value)
    return p if p.is_absolute() else Path(workdir) / p


def inputs(manifest: dict, workdir: Path) -> dict[str, Path]:
    data = manifest["data"]
    paths = {}
    if data["sources"] in ("both", "rendered"):
        paths["rendered"] = _path(workdir, data["rendered"])
    if data["sources"] in ("both", "real"):
        paths["jitter"] = _path(workdir, data["jitter"])
        if _needs_annotations(paths["jitter"]):
            paths["annotations"] = _path(workdir, data["annotations"])
    if manifest["model"] not in DICTIONARY_FREE:
        made = producers(manifest)
        paths["dictionary"] = produced_output(made["dictionary"], workdir) if made else \
            _path(workdir, data["dictionary"])
    if manifest["network"]["weights"]:
        paths["weights"] = Path(manifest["network"]["weights"]).absolute()
    if manifest["monitor"]["every"] > 0:
        paths["crops"] = _path(workdir, manifest["monitor"]["crops"])
    return paths


def producers(manifest: dict) -> dict[str, Producer]:
    """The pose dictionary the run needs, made by the dictionary stage first when it is missing or
    stale (``data.dictionary = ""``; a file named there is read as it is): the values of
    :func:`posepipe.stages.dictionary.model_dictionary` for the run's
    :attr:`~posepipe.training.config.TrainConfig.dictionary_need`."""
    if manifest["data"]["dictionary"]:
        return {}
    need = TrainConfig.from_manifest(manifest).dictionary_need
    if need is None:
        return {}
    from posepipe.stages.dictionary import model_dictionary

    values = model_dictionary(need.k, need.repr, need.convention, need.gamma, need.per_class)
    what = f"the pose dictionary {values['output'] or C.DICTIONARY} ({need.describe()})"
    return {"dictionary": Producer("dictionary", values, what)}


def dictionary_line(manifest: dict, workdir: Path) -> str:
    """Which pose dictionary a run reads and whether it is made first (``--show-manifest``)."""
    if manifest["model"] in DICTIONARY_FREE:
        return "pose dictionary: none (a regression model)"
    made = producers(manifest)
    if not made:
        return f"pose dictionary: {manifest['data']['dictionary']} (data.dictionary, read as it is)"
    from posepipe.core.executor import plan_stage

    producer = made["dictionary"]
    plan = plan_stage(producer.stage, workdir, producer.values)
    state = "up to date" if plan.up_to_date else f"made first ({'; '.join(plan.reasons)})"
    rel = os.path.relpath(produced_output(producer, workdir), Path(workdir).absolute())
    return f"pose dictionary: {rel}, {producer.what.split(' (', 1)[1][:-1]}: {state}; `{command_of(producer)}` makes it"


def command_of(producer: Producer) -> str:
    """The ``posepipe`` command that sets ``producer``'s values that differ from its stage's defaults."""
    from posepipe.core.manifest import effective_manifest
    from posepipe.core.registry import entry, load

    stage = load(producer.stage)
    base = effective_manifest(stage)
    words = ["posepipe", *entry(stage.name).command]
    for option in stage.options:
        if not isinstance(option, Option) or option.key not in producer.values:
            continue
        value = producer.values[option.key]
        if value == base.get(option.key):
            continue
        if "/" in option.flags[0]:
            words.append(option.flags[0].split("/")[0 if value else 1])
        else:
            words += [option.flags[0], ",".join(map(str, value)) if isinstance(value, list) else f"{value:g}"
                      if isinstance(value, float) else str(value)]
    return " ".join(words)


def _needs_annotations(jitter: Path) -> bool:
    """jitter.h5 without materialised patches: they are warped from the source images."""
    if not jitter.is_file():
        return False
    try:
        with C.open_input(jitter, "jitter") as fh:
            return "patches" not in fh
    except InputError:
        return False  # reported as unreadable by run


def instances(workdir: Path) -> list[dict]:
    """The CLI values of every run in ``runs/`` (for ``posepipe status``)."""
    out = []
    for run_json in sorted(Path(workdir, C.RUNS).glob(f"*/{C.RUN_JSON}")):
        try:
            info = json.loads(run_json.read_text())
            m = info["manifest"]
            base = defaults({"model": m["model"]})
        except (OSError, ValueError, KeyError, InputError):
            continue
        values = {"model": m["model"]}
        values.update(_differences(base, m))
        out.append(values)
    return out


def _differences(base: dict, manifest: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in manifest.items():
        dotted = f"{prefix}{key}"
        if key not in base:
            continue
        if isinstance(value, dict):
            out.update(_differences(base[key], value, f"{dotted}."))
        elif value != base[key] and dotted != "model":
            out[dotted] = value
    return out


def run(manifest: dict, inputs) -> dict:
    config = TrainConfig.from_manifest(manifest)
    from posepipe.models.backbones import ensure_pretrained

    net = config.network
    ensure_pretrained(net.backbone, net.pretrained, net.weights)  # before any work
    from posepipe.training.run import train_all

    return train_all(config, inputs)


def resume_action(value, manifest: dict, workdir: Path, log) -> Path:
    """``--resume``: continue an interrupted run from its checkpoints (refuse if there are none)."""
    from posepipe.core.executor import execute_stage, plan_stage

    plan = plan_stage(STAGE, workdir, manifest=manifest)
    if plan.missing:
        raise InputError(f"input {plan.missing[0]!r} not found", path=plan.inputs[plan.missing[0]])
    if plan.up_to_date:
        log(f"train: {run_name(manifest)} is finished and up to date, nothing to resume")
        return plan.output
    scratch = Path(workdir).absolute() / ".posepipe" / "scratch" / f"{STAGE.name}-{plan.key[:16]}"
    if not any(scratch.glob("trial-*/checkpoint-epoch*.pt")):
        raise InputError("no checkpoint of an interrupted run with these settings", path=scratch,
                         hint="run without --resume to start it (same flags, same manifest)")
    result = execute_stage(STAGE, workdir, plan=plan, log=log)
    if result.summary:
        log(result.summary.rstrip())
    return result.output


def show_manifest_action(value, manifest: dict, workdir: Path, log) -> Path:
    """``--show-manifest``: print the effective manifest (train.toml, the model's file, --manifest,
    flags) as JSON, the weights ``pretrained = auto`` resolves to and the pose dictionary the run
    reads (:func:`dictionary_line`), without training; the last line is the run folder it would
    write."""
    from posepipe.models.backbones import resolve_pretrained

    net = TrainConfig.from_manifest(manifest).network
    log(json.dumps(manifest, indent=2, sort_keys=True))
    chosen = resolve_pretrained(net.backbone, net.pretrained, net.weights)
    log(f"feature network: {net.backbone}, "
        + (f"torchvision weights {chosen}" if chosen else
           f"weights from {net.weights}" if net.weights else "random initialisation"))
    log(dictionary_line(manifest, workdir))
    return Path(workdir) / output(manifest)


STAGE = Stage(
    name="train",
    version=2,  # 2: the released code's loss reductions and bins (posepipe.models.losses), BatchNorm per source
    run=run,
    output=output,
    output_kind="dir",
    inputs=inputs,
    upstream=("prepare-renderforcnn", "jitter", "dictionary"),
    defaults=defaults,
    checks=CHECKS,
    instances=instances,
    producers=producers,
    neutral={"augment.shift": 0, "augment.brightness": 0.0, "augment.contrast": 0.0, "augment.saturation": 0.0,
             "data.prefetch": 2, "data.persistent": True, "data.pin_memory": True},
    options=(
        Argument("model", "model", "One of " + ", ".join(MODELS) + "."),
        Option(("--repr",), "repr", "Pose representation.", choices=REPRS),
        Option(("--convention",), "convention", "Target convention (shared with dictionary and evaluate).",
               choices=CONVENTIONS),
        Option(("--name",), "name", "Suffix of the run folder runs/<model>-<repr>-<name>.", metavar="NAME"),
        Option(("--trials",), "trials", "Number of seeded runs (trial-0 ... trial-<N-1>).", metavar="N"),
        Option(("--epochs",), "epochs", "Epochs of the model's loss (after warm-up epochs).", metavar="N"),
        Option(("--device",), "device", "Where to train.", choices=DEVICES),
        Option(("--threads",), "threads", "torch CPU threads (part of the result: same threads, same bytes).",
               metavar="N"),
        Option(("--precision",), "precision", "fp32, bf16 (autocast, fp32 master weights) or auto "
               "(bf16 where native and useful).", choices=PRECISIONS),
        Option(("--compile/--no-compile",), "compile", "torch.compile the feature network's training step "
               "(the manifest's auto: off, docs/train.md)."),
        Option(("--seed",), "seed", "Base seed of the trials.", metavar="N"),
        Option(("--backbone",), "network.backbone", "Feature network.", choices=BACKBONES),
        Option(("--pretrained",), "network.pretrained", "torchvision weights: auto (ImageNet IMAGENET1K_V1 for "
               "the torchvision backbones), none (from scratch), IMAGENET1K_V2, DEFAULT, ...",
               metavar="NAME"),
        Option(("--weights",), "network.weights", "state_dict file of the feature network.", metavar="FILE"),
        Option(("--freeze/--no-freeze",), "network.freeze", "Keep the feature network fixed."),
        Option(("--image-size",), "network.image_size", "Input size (0: the backbone's).", metavar="PX"),
        Option(("--width",), "network.width", "Channels of the small and small_flat networks' first block "
               "(then 2x, 4x, 4x; a multiple of 8; 0: theirs, 32).", metavar="N"),
        Option(("--batch-statistics",), "network.batch_statistics", "What BatchNorm normalises over in training: "
               "the whole batch, every category's network over all of it (batch, the default), each image source's "
               "half, one pass each (source, the released scripts' passes) or each category's own samples (category).",
               choices=("source", "batch", "category")),
        Option(("--sources",), "data.sources", "Training images: both, rendered only or real only.",
               choices=("both", "rendered", "real")),
        Option(("--per-category",), "data.per_category", "r: images of each source per category and batch.",
               metavar="R"),
        Option(("--steps-per-epoch",), "data.steps_per_epoch", "Steps per epoch (0: one pass over real data).",
               metavar="N"),
        Option(("--workers",), "data.workers", "DataLoader worker processes (auto: by device and cores).",
               metavar="N"),
        Option(("--dictionary",), "data.dictionary", "Pose dictionary file to read as it is (default: the one "
               "the model needs, made first when missing or stale; --show-manifest names it).", metavar="FILE"),
        Option(("--k",), "loss.k", "Number of key poses (the model's by default; a --dictionary file must have "
               "it).", metavar="K"),
        Option(("--alpha",), "loss.alpha", "Weight of the regression term.", metavar="A"),
        Option(("--lr",), "optim.lr", "Learning rate (the cosine schedule's peak).", metavar="LR"),
        Option(("--show-manifest",), "show_manifest", "Print the effective manifest (and the weights it loads) "
               "without training.", is_flag=True, action=show_manifest_action),
        Option(("--schedule",), "optim.schedule", "epoch (x lr_decay every epoch) or cosine (per step, warm-up).",
               choices=("epoch", "cosine")),
        Option(("--optimizer",), "optim.name", "adam (the paper's) or adamw (decoupled weight decay).",
               choices=("adam", "adamw")),
        Option(("--weight-decay",), "optim.weight_decay", "Weight decay.", metavar="W"),
        Option(("--lr-decay",), "optim.lr_decay", "Learning-rate factor after every epoch (--schedule epoch).",
               metavar="F"),
        Option(("--warmup-steps",), "optim.warmup_steps", "Linear warm-up steps (--schedule cosine).", metavar="N"),
        Option(("--warmup-model",), "loss.warmup_model", "Model whose loss trains the first --warmup-epochs epochs "
               "(same network: ms+ before mg+, re before rg; --warmup-epochs 0: none).", choices=MODELS),
        Option(("--warmup-epochs",), "loss.warmup_epochs", "Epochs of the warm-up model's loss first (e.g. ms+ "
               "before mg+).", metavar="N"),
        Option(("--shift",), "augment.shift", "Largest 2D shift of the training images in pixels (0: none).",
               metavar="PX"),
        Option(("--brightness",), "augment.brightness", "Brightness jitter b: factors in [1 - b, 1 + b] (0: none).",
               metavar="B"),
        Option(("--contrast",), "augment.contrast", "Contrast jitter b (0: none).", metavar="B"),
        Option(("--saturation",), "augment.saturation", "Saturation jitter b (0: none).", metavar="B"),
        Option(("--resume",), "resume", "Continue an interrupted run from its checkpoints.", is_flag=True,
               action=resume_action),
    ),
    examples="""
posepipe train mg+                          # the paper's best model, ResNet-50; makes its K = 16 dictionary first
posepipe train rg --repr quaternion --trials 3
posepipe train mg --backbone small --image-size 64 --device cpu --epochs 1
posepipe train mg+ --dictionary my-dictionary.h5    # a dictionary file of your own (K = 16)
posepipe train mg+ --weights resnet50.pth   # feature network from a saved state_dict
posepipe train mxp --sources rendered       # data ablation: rendered images only
posepipe train mg+ --shift 4 --brightness 0.2   # 2D shifts and colour jitter on top of 3D jitter
posepipe train mg+ --resume                 # after an interruption (kill -9 included)
posepipe train mx --show-manifest           # the settings a run would use, without training
torchrun --nproc-per-node 2 -m posepipe.cli.train_distributed mg+ --workdir W   # several processes
""",
)
