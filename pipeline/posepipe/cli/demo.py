"""``posepipe demo``: every stage of the chain on the built-in synthetic data.

The demo is not a stage of its own: it runs the ordinary stages with the values of one table
of ``manifests/demo.toml`` (``full`` or ``quick``), so each output is cached as usual and a
second ``posepipe demo`` does nothing.
"""

from __future__ import annotations

import time
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.core.executor import Step, run_chain
from posepipe.core.manifest import manifest_dir, merge, read_toml
from posepipe.core.parallel import Runner
from posepipe.names import DICTIONARY_FREE, MODELS

# the demo's data sets and their settings files (manifests/)
DATASETS = {"pascal3d": "demo.toml", "objectnet3d": "demo_objectnet3d.toml"}


def demo_file(dataset: str = "pascal3d") -> Path:
    """The settings file of the demo on ``dataset`` (:data:`DATASETS`)."""
    if dataset not in DATASETS:
        raise InputError(f"unknown demo data set {dataset!r}", hint=f"one of {', '.join(DATASETS)}")
    return manifest_dir() / DATASETS[dataset]


def demo_settings(quick: bool, manifest_file: Path | None = None, dataset: str = "pascal3d") -> dict:
    path = demo_file(dataset)
    table = read_toml(path)
    mode = "quick" if quick else "full"
    settings = table[mode]
    if manifest_file is not None:
        override = dict(read_toml(manifest_file))
        override = dict(override.get(mode, override))
        # warmup_models is a whole table (model -> warm-up model): a file's replaces the default's,
        # so that it can name any model, or none ({})
        warmups = override.pop("warmup_models", None)
        settings = merge(settings, override, {}, Path(manifest_file))
        if warmups is not None:
            if not isinstance(warmups, dict):
                raise InputError(f"warmup_models must be a table (model = \"warm-up model\"), got {warmups!r}",
                                 path=manifest_file)
            settings["warmup_models"] = warmups
    if dataset != "pascal3d":
        settings["dataset"] = dataset
    return settings


def model_budget(model: str, s: dict) -> tuple[str, int, int]:
    """(warm-up model, warm-up epochs, steps an epoch) of ``model`` in the demo's budget of
    ``epochs x steps_per_epoch`` steps. With ``model_warmup`` a model starts from the warm-up of
    ``warmup_models`` (model -> warm-up model, one epoch: re before rg) or else of its model file
    (``manifests/models/<model>.toml``: one epoch of ms / ms+ for mg, mg+, mr, mr+, mx, mx+, as the paper, re for rg,
    as the released code), and the epochs are shortened to fit the warm-up in the same budget; else,
    or without either, no warm-up ("", 0, the whole budget)."""
    warm_model, warm = "", 0
    if s["model_warmup"]:
        warm_model = s.get("warmup_models", {}).get(model, "")
        if warm_model:
            warm = 1
        else:
            from posepipe.stages.train import defaults

            loss = defaults({"model": model})["loss"]
            if loss["warmup_model"] and loss["warmup_epochs"] > 0:
                warm_model, warm = loss["warmup_model"], int(loss["warmup_epochs"])
    return warm_model, warm, s["steps_per_epoch"] * s["epochs"] // (s["epochs"] + warm)


def budget_values(model: str, s: dict) -> dict:
    """:func:`model_budget` as train stage values: ``loss.warmup_epochs``, ``data.steps_per_epoch``
    and, with a warm-up, ``loss.warmup_model``."""
    warm_model, warm, steps = model_budget(model, s)
    return {"loss.warmup_epochs": warm, "data.steps_per_epoch": steps,
            **({"loss.warmup_model": warm_model} if warm_model else {})}


def demo_plan(s: dict, workdir: Path | None = None) -> list[tuple[str, dict]]:
    """The stages to run, in order, each with its manifest values (dotted keys); ``s["detections"]``
    (a folder relative to the work directory ``workdir``) is scored by every evaluation."""
    classes = list(s["classes"])
    if s.get("dataset") == "objectnet3d":
        plan: list[tuple[str, dict]] = [
            ("synth-objectnet3d", {"images": s["images"], "classes": classes, "seed": s["seed"]}),
            ("prepare-objectnet3d", {}),
        ]
    else:
        plan = [
            ("synth-pascal3d", {"per_class": s["pascal_per_class"], "classes": classes, "seed": s["seed"],
                                "pascal_fraction": s["pascal_fraction"],
                                "pascal_val_fraction": s["pascal_val_fraction"],
                                "pascal_heldout_only": s["heldout_only"]}),
            # after prepare pascal3d: synth renderforcnn draws its views from annotations.h5's training objects
            ("prepare-pascal3d", {}),
        ]
    plan += [
        ("synth-renderforcnn", {"per_class": s["rendered_per_class"], "classes": classes, "seed": s["seed"],
                                "resolution_percentage": s["rendered_resolution_percentage"],
                                "builtin": s["rendered_builtin"]}),
        ("prepare-renderforcnn", {"size": s["size"]}),
        ("crop", {"size": s["size"]}),
        ("jitter", {"size": s["size"], "materialize": True, "grid.theta": list(s["jitter_theta"])}),
        ("dictionary", {"k": s["k"], "reduce_k": True}),
    ]
    runs = []
    for model in s["models"]:
        # the CPU recipe (docs/train.md): AdamW, warm-up + cosine over a step budget, images preloaded
        # in memory (no DataLoader workers); with model_warmup the models whose model file starts from
        # ms / ms+ (mg, mg+, ...), and those of warmup_models (rg from re), spend the first half of
        # the budget on the warm-up loss (model_budget, budget_values)
        values = {"model": model, "network.backbone": s["backbone"], "network.width": s["width"],
                  "network.image_size": s["size"],
                  "epochs": s["epochs"], "trials": s["trials"], "seed": s["seed"],
                  "data.per_category": s["per_category"],
                  "data.workers": 0, "data.preload": True, "device": "cpu", "precision": s["precision"],
                  "threads": s["threads"], "optim.name": "adamw", "optim.lr": s["lr"],
                  "optim.schedule": "cosine", "optim.warmup_steps": s["warmup_steps"],
                  "optim.weight_decay": s["weight_decay"], **budget_values(model, s),
                  "monitor.every": s["monitor_every"], "monitor.splits": list(s["monitor_splits"])}
        if model not in DICTIONARY_FREE:  # every dictionary model reads the demo's one dictionary (K = k)
            values.update({"loss.k": s["k"], "data.dictionary": "dictionary.h5"})
        plan.append(("train", values))
        runs.append(model)
    # a data set of its own is scored on its own test set (s["test_set"]), and with the
    # detections synth wrote (s["detections"]) where it names them
    test_set = {"test_set": s["test_set"]} if "test_set" in s else {}
    detections = {}
    if s.get("detections"):
        detections = {"detections.path": str((Path(workdir or ".") / s["detections"]).absolute())}
    for name in runs:
        plan.append(("evaluate", {"run": f"{name}-axis-angle", **test_set, **detections}))
    plan.append(("report", {"runs": [f"{name}-axis-angle" for name in runs], **test_set}))
    return plan


def check_settings(s: dict, source: Path) -> None:
    """One error line naming ``source`` for demo settings no stage would check before training."""
    if int(s["trainings_at_once"]) < 0:
        raise InputError(f"trainings_at_once must be 0 (--jobs at a time) or more, got {s['trainings_at_once']}",
                         path=source)
    for model, warm in s.get("warmup_models", {}).items():
        if warm == "":  # none: the model file's warm-up, if any
            continue
        unknown = [name for name in (model, warm) if name not in MODELS]
        if unknown:
            raise InputError(f"warmup_models: unknown model {unknown[0]!r}", path=source,
                             hint=f"models: {', '.join(MODELS)}")
        from posepipe.training.config import check_warmup_network

        check_warmup_network(warm, model, source, prefix="warmup_models: ")


def run_demo(workdir: Path, quick: bool, runner: Runner, log, force: bool = False, verbose: bool = False,
             manifest_file: Path | None = None, dataset: str = "pascal3d") -> Path:
    settings = demo_settings(quick, manifest_file, dataset)
    check_settings(settings, manifest_file or demo_file(dataset))
    plan = demo_plan(settings, workdir)
    start = time.monotonic()
    # the trainings read only the data stages' outputs: side by side, one a worker process (each
    # with the manifest's torch threads, so the bytes are those of one after another), all of
    # them at once with trainings_at_once (the cores shared: none idles at the end); the
    # evaluations read only the trainings' and data stages' outputs, each cutting its test crops
    # into its own folder: side by side too, --jobs at a time
    at_once = int(settings["trainings_at_once"])
    steps = [Step(name, values, label=name + (f" {values['model']}" if "model" in values else "")
                  + (f" {values['run']}" if "run" in values else ""),
                  group=name if name in ("train", "evaluate") else "",
                  group_jobs=at_once if name == "train" else 0)
             for name, values in plan]
    results = run_chain(steps, workdir, force=force, runner=runner, log=log, verbose=verbose, announce=True)
    last = results[-1].output if results else Path(workdir)
    log(f"demo finished in {time.monotonic() - start:.1f} s; the report: {Path(last) / 'index.html'}")
    return Path(last)
