"""Does the paper's story hold on synthetic data? Train and evaluate every model, 3 trials each.

    .venv/bin/python bench/accuracy.py --workdir bench-accuracy-work        # target <= 90 min on 2 cores
    .venv/bin/python bench/accuracy.py --workdir /tmp/acc --smoke           # a 3-minute dry run
    .venv/bin/python bench/accuracy.py --workdir bench-accuracy-work --long # headline + val-best, 4x longer

The data: ``synth pascal3d`` with CAD model 6 of every class held out of the training part
and the test part showing only that model (``pascal_heldout_only``), so every test image shows
a CAD model that no training image (real or rendered) uses; ``synth renderforcnn`` from the
same five training models. Every model of the paper (and the quaternion variants of re, rg, mg,
mg+) is trained with the paper's per-model K, alpha and gamma from scratch with the CPU recipe
of docs/train.md (``small_flat`` at 48 px, AdamW, warm-up + cosine over a step budget, no
ms(+) warm-up phase, images preloaded, 1 thread), plus the data ablation of mg+ (rendered only,
real only). The headline models (re, rg, c, mg, mg+) get 3 trials, the others 1. The Pascal
part is large (~150 test objects a class) so the mean-of-medians' standard error is ~1 deg. It
is not the paper's configuration (ResNet-50, pretrained, many epochs): compare models with each
other, not with the paper's numbers. Nothing is selected on the test split.

Writes the posepipe report of all runs (``<workdir>/report/``) and ``bench/results/accuracy.md``
(the summary table and the answers to the questions of the README's accuracy section), and prints the summary.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

from posepipe.core.executor import Step, execute_stage, run_chain  # noqa: E402
from posepipe.core.manifest import manifest_dir, read_toml  # noqa: E402
from posepipe.core.parallel import Runner  # noqa: E402

CLASSES = ["aeroplane", "bicycle", "bus", "car", "chair", "tvmonitor"]
ONE_DELTA = ["ms", "mg", "mr", "mp", "mx", "mxp", "mle"]
MODELS = ["re", "rg", "c"] + [m for b in ONE_DELTA for m in (b, b + "+")]
QUATERNION = ["re", "rg", "mg", "mg+"]

HEADLINE = ("re", "rg", "c", "mg", "mg+")
# the CPU recipe (docs/train.md); "trials" for the headline models, "other_trials" for the rest
RECIPE = {"backbone": "small_flat", "epochs": 1, "steps_per_epoch": 300, "per_category": 6, "lr": 2e-3,
          "warmup_steps": 30, "weight_decay": 0.05, "threads": 1, "trials": 3, "other_trials": 1,
          "monitor_every": 50}
CONFIG = {
    "data": {"per_class": 250, "pascal_fraction": 0.6, "pascal_val_fraction": 0.8, "rendered_per_class": 400,
             "size": 48, "heldout_cad": [6], "seed": 0},
    "train": RECIPE,
}
# A 4x longer schedule (1 trial): how far training alone takes the headline models and the two
# Bin & Delta models with the lowest val MedErr of the main run (mxp+ 13.6, mp+ 14.0 deg; chosen
# on the val split, not on test).
LONG = {
    "data": CONFIG["data"],
    "train": {**RECIPE, "steps_per_epoch": 1200, "trials": 1, "monitor_every": 100},
    "models": list(HEADLINE) + ["mxp+", "mp+"],
    "name": "long",
}
SMOKE = {
    "data": {"per_class": 12, "pascal_fraction": 0.4, "pascal_val_fraction": 0.5, "rendered_per_class": 40,
             "size": 32, "heldout_cad": [6], "seed": 0},
    "train": {**RECIPE, "steps_per_epoch": 3, "warmup_steps": 1, "per_category": 3, "trials": 1},
    "k_cap": 8,  # the smoke data has too few rendered poses for the paper's K
}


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
              "data.workers": 0, "data.preload": True, "threads": t["threads"], "optim.name": "adamw",
              "optim.lr": t["lr"], "optim.schedule": "cosine", "optim.warmup_steps": t["warmup_steps"],
              "optim.weight_decay": t["weight_decay"], "loss.warmup_epochs": 0, "trials": trials, "device": "cpu"}
    dictionary = dictionary_of(model, repr_, cfg)
    if dictionary:
        values["data.dictionary"] = dictionary_file(*dictionary)
        values["loss.k"] = dictionary[1]
    values["monitor.every"] = t.get("monitor_every", 0)
    return values


def runs(smoke: bool, cfg: dict | None = None) -> list[dict]:
    if cfg and cfg.get("models"):
        return [{"model": m, "repr": "axis-angle", "sources": "both", "name": cfg["name"]} for m in cfg["models"]]
    out = [{"model": m, "repr": "axis-angle", "sources": "both", "name": ""} for m in MODELS]
    out += [{"model": m, "repr": "quaternion", "sources": "both", "name": ""} for m in QUATERNION]
    out += [{"model": "mg+", "repr": "axis-angle", "sources": s, "name": s} for s in ("rendered", "real")]
    if smoke:
        out = [r for r in out if r["model"] in ("rg", "mg+", "mx") and r["repr"] == "axis-angle"]
    return out


def run_name(r: dict) -> str:
    return f"{r['model']}-{r['repr']}" + (f"-{r['name']}" if r["name"] else "")


def step(log, name: str, workdir: Path, values: dict, runner: Runner):
    t0 = time.monotonic()
    result = execute_stage(name, workdir, values=values, runner=runner, log=lambda line: None)
    state = "up to date" if result.skipped else f"{time.monotonic() - t0:.0f} s"
    log(f"{name} {values.get('model', '')} {values.get('run', '')}: {state}")
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=Path("bench-accuracy-work"))
    parser.add_argument("--smoke", action="store_true", help="tiny data and three models: checks the script")
    parser.add_argument("--long", action="store_true",
                        help="re, rg, c, mg, mg+, mxp+, mp+ with a 4x longer schedule, 1 trial (runs named *-long)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--results", type=Path, default=Path(__file__).resolve().parent / "results" / "accuracy.md")
    parser.add_argument("--steps", type=int, default=0,
                        help="with --long: this many steps instead of 1,200 (runs named *-long<STEPS>)")
    parser.add_argument("--models", default="", help="with --long: these models only (comma-separated)")
    args = parser.parse_args()
    if (args.steps or args.models) and not args.long:
        parser.error("--steps and --models go with --long")
    cfg = SMOKE if args.smoke else LONG if args.long else CONFIG
    if args.steps:
        cfg = {**cfg, "train": {**cfg["train"], "steps_per_epoch": args.steps}, "name": f"long{args.steps}"}
    if args.models:
        cfg = {**cfg, "models": [m.strip() for m in args.models.split(",") if m.strip()]}
    if args.long and args.results.name == "accuracy.md":
        args.results = args.results.with_name(f"accuracy-{cfg['name']}.md")
    workdir = args.workdir.absolute()
    runner = Runner(jobs=args.jobs, show_progress=False)
    start = time.monotonic()

    def log(line: str) -> None:
        print(f"[{time.monotonic() - start:7.0f} s] {line}", flush=True)

    d = cfg["data"]
    step(log, "synth-pascal3d", workdir, {"classes": CLASSES, "per_class": d["per_class"], "seed": d["seed"],
                                          "heldout_cad": d["heldout_cad"], "pascal_heldout_only": True,
                                          "pascal_fraction": d["pascal_fraction"],
                                          "pascal_val_fraction": d["pascal_val_fraction"]}, runner)
    step(log, "synth-renderforcnn", workdir, {"classes": CLASSES, "per_class": d["rendered_per_class"],
                                              "seed": d["seed"], "heldout_cad": d["heldout_cad"]}, runner)
    step(log, "prepare-pascal3d", workdir, {}, runner)
    step(log, "prepare-renderforcnn", workdir, {"size": d["size"]}, runner)
    step(log, "crop", workdir, {"size": d["size"]}, runner)
    step(log, "jitter", workdir, {"size": d["size"], "materialize": True}, runner)

    plan = runs(args.smoke, cfg)
    dictionaries = {key: None for key in (dictionary_of(r["model"], r["repr"], cfg) for r in plan) if key}
    for (repr_, k, gamma) in sorted(dictionaries):
        out = dictionary_file(repr_, k, gamma)
        step(log, "dictionary", workdir, {"k": k, "repr": repr_, "gamma": gamma, "output": out, "reduce_k": False},
             runner)

    t = cfg["train"]
    trained, trainings = [], []
    for r in plan:
        headline = r["model"] in HEADLINE and r["repr"] == "axis-angle" and r["sources"] == "both"
        values = train_values(r["model"], r["repr"], r["name"], r["sources"], cfg,
                              t["trials"] if headline else t.get("other_trials", t["trials"]))
        trainings.append(Step("train", values, label=f"train {run_name(r)} ({values['trials']} trials)",
                              group="train"))
        trained.append(run_name(r))
    # every training reads only the data stages' outputs: side by side, one a worker (--jobs), the
    # 3-trial runs first so the workers finish together; then the evaluations, one after another
    trainings.sort(key=lambda st: -st.values["trials"])
    run_chain(trainings + [Step("evaluate", {"run": name}, label=f"evaluate {name}") for name in trained],
              workdir, runner=runner, log=log, announce=True)
    report = step(log, "report", workdir, {"runs": trained, "title": "posepipe accuracy benchmark (synthetic)"},
                  runner)

    summary = summarise(workdir, plan, cfg, time.monotonic() - start)
    print(summary)
    if not args.smoke:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(summary)
        log(f"summary written to {args.results}")
    log(f"report: {report.output / 'index.html'}")
    return 0


def metrics_of(workdir: Path, name: str) -> dict:
    return json.loads((workdir / "evaluations" / name / "test" / "metrics.json").read_text())


def val_mederr(workdir: Path, name: str) -> str:
    """The held-out monitor's last val MedErr (every val crop), mean over the run's trials, or "-"."""
    import numpy as np

    values = []
    for history in sorted((workdir / "runs" / name).glob("trial-*/history.json")):
        points = [p for e in json.loads(history.read_text())["epochs"] for p in e.get("monitor", [])]
        if points and "val" in points[-1]:
            values.append(points[-1]["val"])
    return f"{np.mean(values):.1f}" if values else "-"


def mean_std(metrics: dict, metric: str) -> tuple[float, float]:
    """Mean over classes of the per-class value, mean and std over trials (camera convention)."""
    summary = metrics["metrics"]["camera"]["mean"][metric]
    return float(summary["mean"]), float(summary.get("std") or 0.0)


def summarise(workdir: Path, plan: list[dict], cfg: dict, seconds: float) -> str:
    rows, values, spread = [], {}, {}
    for r in plan:
        name = run_name(r)
        try:
            m = metrics_of(workdir, name)
            med, med_sd = mean_std(m, "MedErr")
            acc, acc_sd = mean_std(m, "Acc_pi/6")
        except (OSError, KeyError, ValueError) as exc:
            rows.append(f"| {name} | (no metrics: {exc}) | | |")
            continue
        values[name] = (med, acc)
        spread[name] = med_sd
        rows.append(f"| {name} | {med:.1f} ± {med_sd:.1f} | {acc:.3f} ± {acc_sd:.3f} | {val_mederr(workdir, name)} |")

    suffix = f"-{cfg['name']}" if cfg.get("name") else ""

    def get(name, i=0):
        if name in values:
            return values[name][i]
        return values.get(name + suffix, (float("nan"), float("nan")))[i]

    bd = [f"{m}-axis-angle" for m in MODELS if m not in ("re", "rg", "c")]
    bd = [n for n in bd if get(n) == get(n)]  # measured ones (nan != nan)
    best_bd = min(bd, key=lambda n: get(n)) if bd else ""
    best = min(values, key=lambda n: values[n][0]) if values else ""
    one = [get(f"{b}-axis-angle") for b in ONE_DELTA]
    plus = [get(f"{b}+-axis-angle") for b in ONE_DELTA]
    def order(a: str, b: str) -> str:
        """a's MedErr below b's? mean +- std over trials of each, and whether the gap > 2 std."""
        if a not in values or b not in values:
            return ""
        gap, sd = values[b][0] - values[a][0], (spread[a] ** 2 + spread[b] ** 2) ** 0.5
        verdict = "yes" if gap > 0 else "no"
        sig = "> 2 std" if sd > 0 and abs(gap) > 2 * sd else "within 2 std" if sd > 0 else "1 trial"
        return (f"- {a} better than {b}: {verdict} ({values[a][0]:.1f} ± {spread[a]:.1f} vs "
                f"{values[b][0]:.1f} ± {spread[b]:.1f} deg; gap {gap:+.1f}, {sig})")

    orderings = [order(f"{a}-axis-angle{suffix}", f"{b}-axis-angle{suffix}")
                 for a, b in (("rg", "re"), ("mg", "rg"), ("mg", "c"), ("mg+", "mg"), ("mg+", "rg"), ("mg+", "c"))]
    lines = [
        "# Accuracy on synthetic Pascal3D+ (bench/accuracy.py)",
        "",
        f"Configuration: classes {', '.join(CLASSES)}; synth pascal3d {cfg['data']['per_class']} images a class "
        f"(test images show only CAD model {cfg['data']['heldout_cad']}, which no training image uses), "
        f"synth renderforcnn {cfg['data']['rendered_per_class']} a class, crops / patches of "
        f"{cfg['data']['size']} px, the paper's jitter grid; {cfg['train']['backbone']} from scratch, "
        f"{cfg['train']['epochs'] * cfg['train']['steps_per_epoch']} steps of r = {cfg['train']['per_category']}, "
        f"AdamW lr {cfg['train']['lr']:g} (wd {cfg['train']['weight_decay']:g}), {cfg['train']['warmup_steps']} "
        f"warm-up steps + cosine, {cfg['train']['trials']} trials (headline models; others "
        f"{cfg['train'].get('other_trials', cfg['train']['trials'])}), the "
        f"paper's K / alpha / gamma per model. Test split, ground-truth boxes, camera convention; mean over "
        f"classes of the per-class value, mean ± std over trials. Wall time {seconds / 60:.0f} min on this "
        "machine's 2 cores.",
        "",
        "| run | MedErr (deg) | Acc_pi/6 | val MedErr (deg, monitor) |",
        "|---|---:|---:|---:|",
        *rows,
        "",
        "## The paper's orderings (MedErr, mean ± std over trials)",
        "",
        *[o for o in orderings if o],
        "",
        "## What the numbers say",
        "",
        f"- Geodesic vs Euclidean regression: rg {get('rg-axis-angle'):.1f} deg vs re {get('re-axis-angle'):.1f} deg "
        f"MedErr (Acc {get('rg-axis-angle', 1):.3f} vs {get('re-axis-angle', 1):.3f}).",
        f"- Bin & Delta vs pure regression / classification: best Bin & Delta {best_bd} "
        f"{get(best_bd):.1f} deg vs rg {get('rg-axis-angle'):.1f} and c {get('c-axis-angle'):.1f}.",
        f"- One Delta per bin: mean over the 7 families {sum(plus) / len(plus):.1f} deg with, "
        f"{sum(one) / len(one):.1f} deg without." if len(one) == len(ONE_DELTA) else "- One Delta per bin: n/a",
        f"- Axis-angle vs quaternion: " + ", ".join(
            f"{m} {get(f'{m}-axis-angle'):.1f} / {get(f'{m}-quaternion'):.1f}" for m in QUATERNION) + " deg.",
        f"- Data: mg+ on rendered + jittered real {get('mg+-axis-angle'):.1f} deg, rendered only "
        f"{get('mg+-axis-angle-rendered'):.1f}, real (jittered) only {get('mg+-axis-angle-real'):.1f}.",
        f"- Best model: {best} with MedErr {get(best):.1f} deg and Acc_pi/6 {get(best, 1):.3f} "
        f"(target: under 10 deg and over 0.9).",
        "",
    ]
    # a question the plan did not measure (e.g. --long has no quaternion runs) is left out
    return "\n".join(line for line in lines if "nan" not in line)


if __name__ == "__main__":
    sys.exit(main())
