"""Does the paper's story hold on synthetic data? Every model, the headline ones to convergence.

    .venv/bin/python bench/accuracy.py --workdir bench-accuracy-work        # target <= 90 min on 2 cores
    .venv/bin/python bench/accuracy.py --workdir bench-accuracy-work --smoke           # a 3-minute dry run
    .venv/bin/python bench/accuracy.py --workdir bench-accuracy-work --survey-only     # the survey tier alone (~15 min)
    .venv/bin/python bench/accuracy.py --workdir /scratch/acc-gpu --gpu     # one mg+ run, ResNet-50, GPU

The data: ``synth pascal3d`` with CAD model 6 of every class held out of the training part
and the test part showing only that model (``pascal_heldout_only``), so every test image shows
a CAD model that no training image (real or rendered) uses; ``synth renderforcnn`` from the
same five training models. Every model is trained with the paper's per-model K, alpha and gamma
from scratch with the CPU recipe of docs/train.md (``small_flat`` at 48 px, AdamW, warm-up +
cosine over a step budget, no ms(+) warm-up phase, rg's first half on re's loss (:data:`WARMUP`),
images preloaded, 1 thread, bf16 autocast),
in three tiers (:data:`TIERS`), run as one chain:

1. ``survey``: every model of the paper, the quaternion variants of re, rg, mg, mg+ and the data
   ablation of mg+ (rendered only, real only), 300 steps, 1 trial: the orderings between
   families (one Delta per bin, axis-angle vs quaternion) as paired differences;
2. ``converged``: the headline models (re, rg, c, mg, mg+) and mg+'s quaternion twin
   (:data:`CONVERGED_QUATERNION`), 2,000 steps, 3 trials: the paper's orderings with mean +- std
   over trials;
3. ``selected``: the :data:`SELECTED` Bin & Delta models with the lowest *val* MedErr of the
   survey, 2,400 steps each (side by side with the converged tier, on the core it leaves idle).

The Pascal part is large (~380 test objects a class): each MedErr comes with its bootstrap
standard error. It is not the paper's configuration (ResNet-50, pretrained, many epochs):
compare models with each other, not with the paper's numbers. Nothing is selected on the test
split: the "best model" is the run with the lowest val MedErr.

``--gpu`` trains one mg+ of the paper's network instead (ResNet-50 at 224 px, random
initialisation, bf16, the converged tier's recipe and steps) on the same data, on CUDA;
``--gpu --smoke --device cpu`` checks that path here.

Writes the posepipe report of all runs (``<workdir>/report/``), prints the summary (the tables
and the answers to the paper's questions, read in docs/results.md) and records it
(``bench/record.py``: ``bench/results/accuracy/``, ``accuracy-smoke/``, ``accuracy-gpu/``).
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

from posepipe.core.executor import Step, execute_stage, run_chain
from posepipe.core.manifest import manifest_dir, read_toml
from posepipe.core.parallel import Runner

CLASSES = ["aeroplane", "bicycle", "bus", "car", "chair", "tvmonitor"]
ONE_DELTA = ["ms", "mg", "mr", "mp", "mx", "mxp", "mle"]
MODELS = ["re", "rg", "c"] + [m for b in ONE_DELTA for m in (b, b + "+")]
QUATERNION = ["re", "rg", "mg", "mg+"]

HEADLINE = ("re", "rg", "c", "mg", "mg+")
# the headline models whose quaternion twin the converged tier trains too: axis-angle vs quaternion
# with mean +- std over trials (at 300 steps the survey's gaps between the two were mixed, up to 8
# degrees either way, and closed on val at 2,000 steps); mg+ alone, to stay inside 90 minutes
CONVERGED_QUATERNION = ("mg+",)
BIN_DELTA = [m for m in MODELS if m not in ("re", "rg", "c")]
# the CPU recipe (docs/train.md); bench/pretrain.py trains with it too
RECIPE = {"backbone": "small_flat", "epochs": 1, "steps_per_epoch": 300, "per_category": 6, "lr": 2e-3,
          "warmup_steps": 30, "weight_decay": 0.05, "threads": 1, "monitor_every": 50}
CONFIG = {
    # 450 images a class: 100 in the ImageNet part (training), 350 in the Pascal part, of them 320
    # test and 30 val (the held-out monitor); ~380 test objects a class, so that MedErr's
    # standard error is under a degree. 1,200 renders a class (of the five training CAD models):
    # the selected mxp+ at 2,400 steps had val MedErr 8.0 / Acc_pi/6 0.976 against 9.1 / 0.942 with
    # 400 (bench/val_levers.py, val only; docs/train.md)
    "data": {"per_class": 450, "pascal_fraction": 0.7778, "pascal_val_fraction": 0.9143, "rendered_per_class": 1200,
             "size": 48, "heldout_cad": [6], "seed": 0},
    "train": RECIPE,
}
# The benchmark's three tiers: (tier, steps, trials, monitor every, run-name suffix).
TIERS = {"survey": (300, 1, 50, ""), "converged": (2000, 3, 100, "2000steps"),
         "selected": (2400, 1, 100, "2400steps")}
# bf16 autocast where the CPU has it natively (AMX or AVX512-BF16), fp32 elsewhere (docs/train.md,
# "Precision"); the record names the precision each run trained in.
PRECISION = "auto"
# warm-up losses inside a run's step budget (bench/accuracy.py's one departure from "no warm-up
# phase"): rg trains the first half of its steps on re's Euclidean loss, then the second on its
# geodesic loss. Chosen on val (bench/val_levers.py --model rg --steps 2000 --levers
# plain,re-warmup: val MedErr 21.5 -> 17.7, re 19.8; docs/train.md); the Bin & Delta models'
# ms / ms+ warm-up made no difference at these budgets and is left out
WARMUP = {"rg": "re"}
# how many of the survey's val-best Bin & Delta models the selected tier trains: at 300 steps the
# first two can lie a tenth of a degree of val MedErr apart (mxp 13.2, mxp+ 13.3), closer than one
# trial's spread, so a single pick is a coin flip; the second fits on the core the converged tier
# leaves idle (its 15 trainings of 2,000 steps do not split evenly over 2 workers)
SELECTED = 2
SMOKE = {
    "data": {"per_class": 12, "pascal_fraction": 0.4, "pascal_val_fraction": 0.5, "rendered_per_class": 40,
             "size": 32, "heldout_cad": [6], "seed": 0},
    "train": {**RECIPE, "warmup_steps": 1, "per_category": 3},
    "tiers": {"survey": (3, 1, 1, ""), "converged": (4, 2, 2, "4steps"), "selected": (6, 1, 2, "6steps")},
    "k_cap": 8,  # the smoke data has too few rendered poses for the paper's K
}
# --gpu: one mg+ run of the paper's network on the benchmark's data, for a GPU machine: ResNet-50
# at 224 px from random initialisation (a lent machine has no network for ImageNet weights), bf16,
# the same recipe and step budget as the converged tier, 1 trial; jitter warped on the fly in 8
# DataLoader workers (materialised 224 px patches of the whole grid would take ~5 GB)
GPU = {
    "data": {**CONFIG["data"], "size": 224},
    "train": {**RECIPE, "backbone": "resnet50", "pretrained": "none", "threads": 4, "workers": 8, "preload": False,
              "device": "cuda"},
    "tiers": {"gpu": (2000, 1, 200, "resnet50-224px")},
    "materialize": False,
}
GPU_SMOKE = {**SMOKE, "train": {**SMOKE["train"], **{k: GPU["train"][k] for k in ("backbone", "pretrained", "device")},
                                "workers": 2, "preload": False},
             "tiers": {"gpu": (4, 1, 2, "resnet50-smoke")}, "materialize": False}


def model_loss(model: str, cfg: dict) -> dict:
    loss = dict(read_toml(manifest_dir() / "models" / f"{model}.toml").get("loss", {}))
    if loss.get("k", 0) and cfg.get("k_cap"):
        loss["k"] = min(int(loss["k"]), cfg["k_cap"])
    return loss


def _dictionary_gamma(loss: dict) -> float:
    """The dictionary stage's gamma for a model's loss: 0 (the paper's rule) for gamma = "dictionary"."""
    gamma = loss.get("gamma", 0.0)
    return 0.0 if gamma == "dictionary" else float(gamma)


def dictionary_file(repr_: str, k: int, gamma: float) -> str:
    tag = "aa" if repr_ == "axis-angle" else "quat"
    return f"dictionary-{tag}-k{k}" + (f"-g{gamma:g}" if gamma else "") + ".h5"


def dictionary_of(model: str, repr_: str, cfg: dict) -> tuple[str, int, float] | None:
    """(representation, K, gamma) of the dictionary a model trains on (gamma 0 but for the mx
    models' rule), or None for re / rg."""
    loss = model_loss(model, cfg)
    if not loss.get("k", 0):
        return None
    return repr_, int(loss["k"]), _dictionary_gamma(loss) if model.startswith("mx") else 0.0


def train_values(model: str, repr_: str, name: str, sources: str, cfg: dict, trials: int) -> dict:
    """The ``train`` stage values of one benchmark run: the CPU recipe of ``cfg["train"]``, the
    model's dictionary, the held-out monitor."""
    t, d = cfg["train"], cfg["data"]
    values = {"model": model, "repr": repr_, "name": name, "data.sources": sources,
              "network.backbone": t["backbone"], "network.image_size": d["size"], "epochs": t["epochs"],
              "data.steps_per_epoch": t["steps_per_epoch"], "data.per_category": t["per_category"],
              "data.workers": t.get("workers", 0), "data.preload": t.get("preload", True), "threads": t["threads"],
              "optim.name": "adamw", "optim.lr": t["lr"], "optim.schedule": "cosine",
              "optim.warmup_steps": t["warmup_steps"], "optim.weight_decay": t["weight_decay"],
              "loss.warmup_epochs": 0, "trials": trials, "device": t.get("device", "cpu")}
    if t.get("pretrained"):
        values["network.pretrained"] = t["pretrained"]
    dictionary = dictionary_of(model, repr_, cfg)
    if dictionary:
        values["data.dictionary"] = dictionary_file(*dictionary)
        values["loss.k"] = dictionary[1]
    values["monitor.every"] = t.get("monitor_every", 0)
    if t.get("precision"):
        values["precision"] = t["precision"]
    return values


def tiers_of(cfg: dict) -> dict:
    """The plan's tiers: (steps, trials, monitor every, run-name suffix) by tier name."""
    return cfg.get("tiers", TIERS)


def budget_cfg(cfg: dict, steps: int, every: int) -> dict:
    """``cfg`` with a step budget, a monitor interval and :data:`PRECISION`."""
    return {**cfg, "train": {**cfg["train"], "steps_per_epoch": steps, "monitor_every": every,
                             "precision": PRECISION}}


def tier_cfg(cfg: dict, tier: str) -> dict:
    """``cfg`` with the tier's step budget and monitor interval (:func:`budget_cfg`)."""
    steps, _, every, _ = tiers_of(cfg)[tier]
    return budget_cfg(cfg, steps, every)


def survey_plan(smoke: bool, runs: str = "") -> list[dict]:
    """Every model (axis-angle), the quaternion variants and the data ablation of mg+; ``runs``
    (comma-separated run names, e.g. ``re-axis-angle,rg-quaternion``): only those."""
    out = [{"model": m, "repr": "axis-angle", "sources": "both", "name": ""} for m in MODELS]
    out += [{"model": m, "repr": "quaternion", "sources": "both", "name": ""} for m in QUATERNION]
    out += [{"model": "mg+", "repr": "axis-angle", "sources": s, "name": s} for s in ("rendered", "real")]
    if smoke:
        out = [r for r in out if r["model"] in ("rg", "mg+", "mx") and r["repr"] == "axis-angle"
               and r["sources"] == "both"]
    if runs:
        wanted = [name.strip() for name in runs.split(",") if name.strip()]
        unknown = sorted(set(wanted) - {run_name(r) for r in out})
        if unknown:
            raise SystemExit(f"--runs: not a survey run: {', '.join(unknown)} "
                             f"(one of {', '.join(run_name(r) for r in out)})")
        out = [r for r in out if run_name(r) in wanted]
    return [{**r, "tier": "survey"} for r in out]


def tier_run(model: str, tier: str, cfg: dict, repr_: str = "axis-angle") -> dict:
    return {"model": model, "repr": repr_, "sources": "both", "name": tiers_of(cfg)[tier][3], "tier": tier}


def run_name(r: dict) -> str:
    return f"{r['model']}-{r['repr']}" + (f"-{r['name']}" if r["name"] else "")


def step(log, name: str, workdir: Path, values: dict, runner: Runner):
    t0 = time.monotonic()
    result = execute_stage(name, workdir, values=values, runner=runner, log=lambda line: None)
    state = "up to date" if result.skipped else f"{time.monotonic() - t0:.0f} s"
    log(f"{name} {values.get('model', '')} {values.get('run', '')}: {state}")
    return result


def with_warmup(model: str, values: dict) -> dict:
    """``values`` with the :data:`WARMUP` of ``model``, if any, inside the same step budget (the
    demo's rule, :func:`posepipe.cli.demo.budget_values`: one epoch of the warm-up loss and one of
    the model's, of half the steps each, one AdamW and one cosine across both)."""
    if model not in WARMUP:
        return values
    from posepipe.cli.demo import budget_values

    return {**values, **budget_values(model, {"model_warmup": True, "warmup_models": WARMUP,
                                              "steps_per_epoch": values["data.steps_per_epoch"],
                                              "epochs": values["epochs"]})}


def budget_of(values: dict) -> int:
    """The steps of one trial, warm-up included."""
    return values["data.steps_per_epoch"] * (values["epochs"] + values["loss.warmup_epochs"])


def training_step(r: dict, cfg: dict) -> Step:
    values = with_warmup(r["model"], train_values(r["model"], r["repr"], r["name"], r["sources"],
                                                  tier_cfg(cfg, r["tier"]), tiers_of(cfg)[r["tier"]][1]))
    return Step("train", values, group="train",
                label=f"train {run_name(r)} ({budget_of(values)} steps, {values['trials']} "
                      f"trial{'s' if values['trials'] != 1 else ''})")


def train_side_by_side(plan: list[dict], cfg: dict, workdir: Path, runner: Runner, log) -> list[str]:
    """One side-by-side group (one training a worker, --jobs), the longest first so the workers
    finish together; the runs it trained (not those already up to date)."""
    steps = sorted((training_step(r, cfg) for r in plan),
                   key=lambda s: -budget_of(s.values) * s.values["trials"])
    results = run_chain(steps, workdir, runner=runner, log=log, announce=True)
    return [result.output.name for result in results if not result.skipped]


def monitor_points(workdir: Path, name: str) -> list[list[dict]]:
    """The held-out monitor's points of every trial of a run."""
    out = []
    for history in sorted((workdir / "runs" / name).glob("trial-*/history.json")):
        out.append([p for e in json.loads(history.read_text())["epochs"] for p in e.get("monitor", [])])
    return out


def val_mederr(workdir: Path, name: str, at_fraction: float = 1.0) -> float:
    """The monitor's val MedErr (every val crop) at the last point at or before this fraction
    of the step budget, mean over the run's trials; nan without one."""
    import numpy as np

    values = []
    for points in monitor_points(workdir, name):
        points = [p for p in points if "val" in p]
        if points:
            last = points[-1]["step"]
            values.append([p for p in points if p["step"] <= at_fraction * last][-1]["val"])
    return float(np.mean(values)) if values else float("nan")


def select_on_val(workdir: Path, plan: list[dict], count: int = SELECTED) -> list[str]:
    """The ``count`` Bin & Delta models (axis-angle, both sources) of ``plan`` with the lowest
    val MedErr, the lowest first."""
    candidates = [r for r in plan if r["model"] in BIN_DELTA and r["repr"] == "axis-angle" and r["sources"] == "both"]
    return [r["model"] for r in sorted(candidates, key=lambda r: val_mederr(workdir, run_name(r)))[:count]]


def prepare_data(cfg: dict, workdir: Path, runner: Runner, log) -> None:
    """The benchmark's data stages: synth Pascal3D+ with the held-out CAD model, rendered images,
    crops and the paper's jitter grid."""
    d = cfg["data"]
    step(log, "synth-pascal3d", workdir, {"classes": CLASSES, "per_class": d["per_class"], "seed": d["seed"],
                                          "heldout_cad": d["heldout_cad"], "pascal_heldout_only": True,
                                          "pascal_fraction": d["pascal_fraction"],
                                          "pascal_val_fraction": d["pascal_val_fraction"]}, runner)
    step(log, "prepare-pascal3d", workdir, {}, runner)  # synth renderforcnn's views: annotations.h5's training objects
    step(log, "synth-renderforcnn", workdir, {"classes": CLASSES, "per_class": d["rendered_per_class"],
                                              "seed": d["seed"], "heldout_cad": d["heldout_cad"]}, runner)
    step(log, "prepare-renderforcnn", workdir, {"size": d["size"]}, runner)
    step(log, "crop", workdir, {"size": d["size"]}, runner)
    step(log, "jitter", workdir, {"size": d["size"], "materialize": cfg.get("materialize", True)}, runner)


def make_dictionaries(plan: list[dict], cfg: dict, workdir: Path, runner: Runner, log) -> None:
    dictionaries = {key: None for key in (dictionary_of(r["model"], r["repr"], cfg) for r in plan) if key}
    for (repr_, k, gamma) in sorted(dictionaries):
        out = dictionary_file(repr_, k, gamma)
        step(log, "dictionary", workdir, {"k": k, "repr": repr_, "gamma": gamma, "output": out, "reduce_k": False},
             runner)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=Path("bench-accuracy-work"))
    parser.add_argument("--smoke", action="store_true", help="tiny data and three models: checks the script")
    parser.add_argument("--gpu", action="store_true",
                        help="one mg+ run of ResNet-50 at 224 px on the same data instead")
    parser.add_argument("--device", default="", help="the training device (default: cuda with --gpu, else cpu)")
    parser.add_argument("--survey-only", action="store_true",
                        help="the survey tier alone (every model, 300 steps, 1 trial): no converged or selected tier")
    parser.add_argument("--runs", default="",
                        help="with --survey-only: only these survey runs (comma-separated names, e.g. "
                             "re-axis-angle,rg-quaternion), to compare two commits on the runs a change touches")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--results", type=Path, default=None,
                        help="also write the summary to this file (it is always recorded: bench/record.py)")
    args = parser.parse_args()
    cfg = (GPU_SMOKE if args.smoke else GPU) if args.gpu else SMOKE if args.smoke else CONFIG
    if args.device:
        cfg = {**cfg, "train": {**cfg["train"], "device": args.device}}
    record.variant("-".join(name for name, on in (("gpu", args.gpu), ("smoke", args.smoke),
                                                  ("survey", args.survey_only)) if on) or "")
    workdir = args.workdir.absolute()
    runner = Runner(jobs=args.jobs, show_progress=False)
    start = time.monotonic()

    def log(line: str) -> None:
        print(f"[{time.monotonic() - start:7.0f} s] {line}", flush=True)

    prepare_data(cfg, workdir, runner, log)
    if args.gpu:
        plan = [tier_run("mg+", "gpu", cfg)]
        make_dictionaries(plan, cfg, workdir, runner, log)
        tic = time.monotonic()
        train_side_by_side(plan, cfg, workdir, runner, log)
        train_seconds = time.monotonic() - tic
    else:
        # the survey first: the selected tier's models are chosen on its val MedErr
        survey = survey_plan(args.smoke, args.runs if args.survey_only else "")
        make_dictionaries(survey, cfg, workdir, runner, log)
        trained_now = train_side_by_side(survey, cfg, workdir, runner, log)
        selected = select_on_val(workdir, survey)
        log("selected on val: " + ", ".join(
            f"{m} ({val_mederr(workdir, run_name(tier_run(m, 'survey', cfg))):.1f} deg)" for m in selected)
            + f" at {tiers_of(cfg)['survey'][0]} steps")
        longer = [] if args.survey_only else \
            [tier_run(m, "converged", cfg) for m in HEADLINE if not args.smoke or m in ("rg", "mg+")]
        if not args.survey_only:
            longer += [tier_run(m, "converged", cfg, "quaternion") for m in CONVERGED_QUATERNION]
            longer += [tier_run(m, "selected", cfg) for m in selected]
        make_dictionaries(longer, cfg, workdir, runner, log)
        trained_now += train_side_by_side(longer, cfg, workdir, runner, log)
        plan = survey + longer
    trained = [run_name(r) for r in plan]
    run_chain([Step("evaluate", {"run": name}, label=f"evaluate {name}") for name in trained],
              workdir, runner=runner, log=log, announce=True)
    report = step(log, "report", workdir, {"runs": trained, "title": "posepipe accuracy benchmark (synthetic)"},
                  runner)

    if args.gpu:
        summary = summarise_gpu(workdir, plan[0], cfg, train_seconds, time.monotonic() - start)
    else:
        summary = summarise(workdir, plan, cfg, selected, time.monotonic() - start, trained_now)
    print(summary)
    record.results(summary)
    if args.results:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(summary)
        log(f"summary written to {args.results}")
    log(f"report: {report.output / 'index.html'}")
    return 0


def metrics_of(workdir: Path, name: str, split: str = "test") -> dict:
    return json.loads((workdir / "evaluations" / name / split / "metrics.json").read_text())


def mean_std(metrics: dict, metric: str) -> tuple[float, float]:
    """Mean over classes of the per-class value, mean and std over trials (camera convention)."""
    summary = metrics["metrics"]["camera"]["mean"][metric]
    return float(summary["mean"]), float(summary.get("std") or 0.0)


def trial_mederrs(workdir: Path, name: str):
    """Each trial's test MedErr (mean over classes, camera convention), in trial order."""
    import numpy as np

    return np.array([t["mean"]["MedErr"] for t in metrics_of(workdir, name)["metrics"]["camera"]["trials"]])


def mederr_standard_error(workdir: Path, name: str) -> float:
    """Bootstrap standard error of the test MedErr over the run's trials
    (posepipe.evaluation.metrics.mederr_standard_error: objects resampled within classes)."""
    import h5py
    import numpy as np

    from posepipe.evaluation.metrics import mederr_standard_error as standard_error

    with h5py.File(workdir / "evaluations" / name / "test" / "predictions.h5", "r") as f:
        classes = f["class"][:].astype(str)
        errors = np.stack([f[t]["error"][:] for t in sorted(f) if t.startswith("trial-")])
    se = standard_error(errors, classes)
    return float("nan") if se is None else se  # None: a class with a single test object (the smoke data)


def paired(label: str, pairs: list[tuple[str, float, float]]) -> str:
    """Paired differences b - a over families (a better when positive): mean +- std of the
    differences, and whether the mean exceeds 2 standard errors of the mean (std / sqrt n)."""
    import numpy as np

    pairs = [p for p in pairs if p[1] == p[1] and p[2] == p[2]]
    if len(pairs) < 2:
        return ""
    diff = np.array([b - a for _, a, b in pairs])
    mean, sd = float(diff.mean()), float(diff.std(ddof=1))
    sem = sd / len(diff) ** 0.5
    verdict = "yes" if mean > 0 else "no"
    sig = "> 2 standard errors" if abs(mean) > 2 * sem else "within 2 standard errors"
    each = ", ".join(f"{n} {a:.1f} / {b:.1f}" for n, a, b in pairs)
    return (f"- {label}: {verdict}, by {mean:+.1f} ± {sd:.1f} deg (mean ± std of the {len(diff)} paired "
            f"differences; standard error {sem:.1f}: {sig}). {each}.")


def summarise_gpu(workdir: Path, r: dict, cfg: dict, train_seconds: float, seconds: float) -> str:
    """The --gpu run's table: test MedErr (SE), Acc_pi/6, val MedErr, and the training's samples/s
    (the train stage's wall time: data loading, the held-out monitor and checkpoints included)."""
    import torch

    name = run_name(r)
    m = metrics_of(workdir, name)
    history = json.loads((workdir / "runs" / name / "trial-0" / "history.json").read_text())
    samples = sum(e["samples"] for e in history["epochs"])
    precision = history["epochs"][-1]["precision"]
    t, d = cfg["train"], cfg["data"]
    device = t["device"]
    where = torch.cuda.get_device_name(0) if device.startswith("cuda") and torch.cuda.is_available() else device
    steps = tiers_of(cfg)[r["tier"]][0]
    return "\n".join([
        f"# mg+ with {t['backbone']} at {d['size']} px on {where} (bench/accuracy.py --gpu)",
        "",
        f"Data: the benchmark's (bench/results/accuracy/: test images show only the held-out CAD model "
        f"{d['heldout_cad']}), crops and jitter at {d['size']} px; {t['backbone']} from random initialisation, "
        f"{precision}, r = {t['per_category']}, AdamW lr {t['lr']:g} (wd {t['weight_decay']:g}), "
        f"{t['warmup_steps']} warm-up steps + cosine over {steps} steps, 1 trial. Wall time "
        f"{seconds / 60:.1f} min (data stages included).",
        "",
        "| run | steps | samples/s (train stage) | MedErr (deg) | SE | Acc_pi/6 | val MedErr |",
        "|---|---:|---:|---:|---:|---:|---:|",
        f"| {name} | {steps} | {samples / train_seconds:.0f} | {mean_std(m, 'MedErr')[0]:.1f} | "
        f"{mederr_standard_error(workdir, name):.2f} | {mean_std(m, 'Acc_pi/6')[0]:.3f} | "
        f"{val_mederr(workdir, name):.1f} |",
        "",
    ])


def summarise(workdir: Path, plan: list[dict], cfg: dict, selected: list[str], seconds: float,
              trained_now: list[str]) -> str:
    tiers = tiers_of(cfg)
    rows, values, spread, val, late = [], {}, {}, {}, {}
    for r in plan:
        name = run_name(r)
        steps, trials = tiers[r["tier"]][:2]
        try:
            m = metrics_of(workdir, name)
            med, med_sd = mean_std(m, "MedErr")
            acc, acc_sd = mean_std(m, "Acc_pi/6")
            se = mederr_standard_error(workdir, name)
        except (OSError, KeyError, ValueError) as exc:
            rows.append(f"| {r['tier']} | {name} | {steps} | {trials} | (no metrics: {exc}) | | | | |")
            continue
        values[name], spread[name] = (med, acc), med_sd
        val[name] = val_mederr(workdir, name)
        late[name] = val_mederr(workdir, name, 0.75)
        sd = f" ± {med_sd:.1f}" if trials > 1 else ""
        asd = f" ± {acc_sd:.3f}" if trials > 1 else ""
        se = f"{se:.2f}" if se == se else "-"
        rows.append(f"| {r['tier']} | {name} | {steps} | {trials} | {med:.1f}{sd} | {se} | {acc:.3f}{asd} | "
                    f"{val[name]:.1f} | {late[name]:.1f} → {val[name]:.1f} |")

    def get(name, i=0):
        return values.get(name, (float("nan"), float("nan")))[i]

    def order(a: str, b: str) -> str:
        """a's MedErr below b's? mean +- std over trials of each, and whether the gap > 2 std."""
        if a not in values or b not in values:
            return ""
        gap, sd = values[b][0] - values[a][0], (spread[a] ** 2 + spread[b] ** 2) ** 0.5
        verdict = "yes" if gap > 0 else "no"
        sig = "> 2 std" if sd > 0 and abs(gap) > 2 * sd else "within 2 std" if sd > 0 else "1 trial"
        line = (f"- {a} better than {b}: {verdict} ({values[a][0]:.1f} ± {spread[a]:.1f} vs "
                f"{values[b][0]:.1f} ± {spread[b]:.1f} deg; gap {gap:+.1f}, {sig})")
        model_a, model_b = a.split("-")[0], b.split("-")[0]
        if WARMUP.get(model_a) == model_b:  # trial i of a is trial i of b up to the switch: paired
            diffs = trial_mederrs(workdir, b) - trial_mederrs(workdir, a)
            if len(diffs) > 1:
                sd_pair = float(diffs.std(ddof=1))
                line += (f"; paired over trials (trial i of {model_a} trains the first half of its steps as "
                         f"trial i of {model_b} does, bit for bit): {', '.join(f'{d:+.1f}' for d in diffs)} "
                         f"(mean {diffs.mean():+.1f} ± {sd_pair:.1f}), "
                         + ("> 2 std" if abs(diffs.mean()) > 2 * sd_pair else "within 2 std"))
        return line

    conv = f"-{tiers['converged'][3]}"
    orderings = [order(f"{a}-axis-angle{conv}", f"{b}-axis-angle{conv}")
                 for a, b in (("rg", "re"), ("mg", "rg"), ("mg", "re"), ("mg", "c"), ("mg+", "mg"), ("mg+", "rg"),
                              ("mg+", "re"), ("mg+", "c"))]
    orderings += [order(f"{m}-axis-angle{conv}", f"{m}-quaternion{conv}") for m in CONVERGED_QUATERNION]
    bd = [get(f"{m}-axis-angle") for m in BIN_DELTA]
    bd = [v for v in bd if v == v]
    best = min(values, key=lambda n: val.get(n, float("inf"))) if values else ""
    sel = [f"{m}-axis-angle-{tiers['selected'][3]}" for m in selected]
    converged = [n for n in values if n.endswith(conv) or n in sel]
    gains = {n: late[n] - val[n] for n in converged}
    t = cfg["train"]
    lines = [
        "# Accuracy on synthetic Pascal3D+ (bench/accuracy.py)",
        "",
        f"Configuration: classes {', '.join(CLASSES)}; synth pascal3d {cfg['data']['per_class']} images a class "
        f"(test images show only CAD model {cfg['data']['heldout_cad']}, which no training image uses), "
        f"synth renderforcnn {cfg['data']['rendered_per_class']} a class, crops / patches of "
        f"{cfg['data']['size']} px, the paper's jitter grid; {t['backbone']} from scratch, {PRECISION} autocast, "
        f"r = {t['per_category']}, AdamW lr {t['lr']:g} (wd {t['weight_decay']:g}), {t['warmup_steps']} "
        f"warm-up steps + cosine over each run's steps, the paper's K / alpha / gamma per model; "
        + "".join(f"{m} trains the first half of its steps on {w}'s loss, then its own; " for m, w in WARMUP.items())
        + f"Tiers: survey "
        f"{tiers['survey'][0]} steps x {tiers['survey'][1]} trial (every model), converged "
        f"{tiers['converged'][0]} steps x {tiers['converged'][1]} trials (re, rg, c, mg, mg+; "
        f"{', '.join(CONVERGED_QUATERNION)} in quaternions too), selected "
        f"{tiers['selected'][0]} steps (the survey's {len(selected)} val-best Bin & Delta models: "
        f"{', '.join(selected)}). Test split, "
        "ground-truth boxes, camera convention; mean over classes of the per-class value, mean ± std over "
        "trials; SE: bootstrap standard error of MedErr over the run's trials (objects resampled within classes); "
        "val: the held-out "
        "monitor's val MedErr at the last step (every val crop, mean over trials) and from 3/4 of the steps to "
        f"the end. Wall time of this invocation {seconds / 60:.0f} min on this machine's 2 cores, which trained "
        + ("every run" if len(trained_now) == len(plan) else
           f"{len(trained_now)} of the {len(plan)} runs ({', '.join(trained_now) or 'none'}; the others were up to "
           "date in the work directory)") + ".",
        "",
        "| tier | run | steps | trials | MedErr (deg) | SE | Acc_pi/6 | val MedErr | val, 3/4 → end |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        f"## The paper's orderings ({tiers['converged'][0]} steps, MedErr, mean ± std over trials)",
        "",
        *[o for o in orderings if o],
        "",
        f"## Between families ({tiers['survey'][0]} steps, 1 trial a model: paired differences over families)",
        "",
        paired("One Delta per bin (`+` better than its one-Delta model)",
               [(b, get(f"{b}+-axis-angle"), get(f"{b}-axis-angle")) for b in ONE_DELTA]),
        paired("Axis-angle better than quaternion",
               [(m, get(f"{m}-axis-angle"), get(f"{m}-quaternion")) for m in QUATERNION]),
        (f"- Bin & Delta vs pure regression and classification: {sum(v < get('rg-axis-angle') for v in bd)} "
         f"of {len(bd)} Bin & Delta models below rg ({get('rg-axis-angle'):.1f} deg), "
         f"{sum(v < get('re-axis-angle') for v in bd)} below re ({get('re-axis-angle'):.1f}), "
         f"{sum(v < get('c-axis-angle') for v in bd)} below c ({get('c-axis-angle'):.1f}); their mean "
         f"{sum(bd) / len(bd):.1f} deg.") if bd else "",
        (f"- Data: mg+ on rendered + jittered real {get('mg+-axis-angle'):.1f} deg, rendered only "
         f"{get('mg+-axis-angle-rendered'):.1f}, jittered real only {get('mg+-axis-angle-real'):.1f} (1 trial "
         "each)."),
        "",
        "## What the numbers say",
        "",
        f"- Best model, chosen on val: {best} with test MedErr {get(best):.1f} deg and Acc_pi/6 "
        f"{get(best, 1):.3f} (val {val.get(best, float('nan')):.1f}); target: under 10 deg and over 0.9 "
        f"({'both met' if get(best) < 10 and get(best, 1) > 0.9 else 'not both met'}).",
        "- Convergence: val MedErr gained over the last quarter of the steps (cosine to 0): "
        + ", ".join(f"{n} {g:+.1f} deg" for n, g in gains.items()) + ".",
        "",
    ]
    # a question the plan did not measure (the smoke plan has no quaternion runs) is left out
    return "\n".join(line for line in lines if "nan" not in line)


if __name__ == "__main__":
    sys.exit(record.run("accuracy", main, markdown=True))
