"""Does the paper's story hold on synthetic data? Train and evaluate every model, 3 trials each.

    .venv/bin/python bench/accuracy.py --workdir bench-accuracy-work        # about 50-60 min on 2 cores
    .venv/bin/python bench/accuracy.py --workdir /tmp/acc --smoke           # a 3-minute dry run
    .venv/bin/python bench/accuracy.py --workdir bench-accuracy-work --long # re, rg, c, mg, mg+ trained 8x longer

The data: ``synth pascal3d`` with CAD model 6 of every class held out of the training part
and the test part showing only that model (``pascal_heldout_only``), so every test image shows
a CAD model that no training image (real or rendered) uses; ``synth renderforcnn`` from the
same five training models. Every model of the paper (and the quaternion variants of re, rg, mg,
mg+) is trained with the paper's per-model K, alpha and gamma on the small CNN from scratch,
plus the data ablation of mg+ (rendered only, real only). The configuration below is what fits
in an hour on 2 CPU cores; it is not the paper's (ResNet-50, pretrained, many epochs), so compare
models with each other, not with the paper's numbers.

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

from posepipe.core.executor import execute_stage  # noqa: E402
from posepipe.core.manifest import manifest_dir, read_toml  # noqa: E402
from posepipe.core.parallel import Runner  # noqa: E402

CLASSES = ["aeroplane", "bicycle", "bus", "car", "chair", "tvmonitor"]
ONE_DELTA = ["ms", "mg", "mr", "mp", "mx", "mxp", "mle"]
MODELS = ["re", "rg", "c"] + [m for b in ONE_DELTA for m in (b, b + "+")]
QUATERNION = ["re", "rg", "mg", "mg+"]

CONFIG = {
    "data": {"per_class": 100, "rendered_per_class": 400, "size": 48, "heldout_cad": [6], "seed": 0},
    "train": {"backbone": "small", "epochs": 3, "steps_per_epoch": 40, "lr": 1e-3, "lr_decay": 0.3,
              "trials": 3, "workers": 2},
}
# A longer schedule for the headline models only (1 trial): how far training alone takes them.
LONG = {
    "data": CONFIG["data"],
    "train": {"backbone": "small", "epochs": 4, "steps_per_epoch": 250, "lr": 1e-3, "lr_decay": 0.5,
              "trials": 1, "workers": 2},
    "models": ["re", "rg", "c", "mg", "mg+"],
    "name": "long",
}
SMOKE = {
    "data": {"per_class": 12, "rendered_per_class": 40, "size": 32, "heldout_cad": [6], "seed": 0},
    "train": {"backbone": "small", "epochs": 1, "steps_per_epoch": 3, "lr": 1e-3, "lr_decay": 0.3,
              "trials": 1, "workers": 0},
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
                        help="re, rg, c, mg, mg+ with an 8x longer schedule, 1 trial (runs named *-long)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--results", type=Path, default=Path(__file__).resolve().parent / "results" / "accuracy.md")
    args = parser.parse_args()
    cfg = SMOKE if args.smoke else LONG if args.long else CONFIG
    if args.long and args.results.name == "accuracy.md":
        args.results = args.results.with_name("accuracy-long.md")
    workdir = args.workdir.absolute()
    runner = Runner(jobs=args.jobs, show_progress=False)
    start = time.monotonic()

    def log(line: str) -> None:
        print(f"[{time.monotonic() - start:7.0f} s] {line}", flush=True)

    d = cfg["data"]
    step(log, "synth-pascal3d", workdir, {"classes": CLASSES, "per_class": d["per_class"], "seed": d["seed"],
                                          "heldout_cad": d["heldout_cad"], "pascal_heldout_only": True}, runner)
    step(log, "synth-renderforcnn", workdir, {"classes": CLASSES, "per_class": d["rendered_per_class"],
                                              "seed": d["seed"], "heldout_cad": d["heldout_cad"]}, runner)
    step(log, "prepare-pascal3d", workdir, {}, runner)
    step(log, "prepare-renderforcnn", workdir, {"size": d["size"]}, runner)
    step(log, "crop", workdir, {"size": d["size"]}, runner)
    step(log, "jitter", workdir, {"size": d["size"]}, runner)

    plan = runs(args.smoke, cfg)
    dictionaries = {}
    for r in plan:
        loss = model_loss(r["model"], cfg)
        if loss.get("k", 0):
            gamma = _dictionary_gamma(loss) if r["model"].startswith("mx") else 0.0
            dictionaries[(r["repr"], int(loss["k"]), gamma)] = None
    for (repr_, k, gamma) in sorted(dictionaries):
        out = dictionary_file(repr_, k, gamma)
        step(log, "dictionary", workdir, {"k": k, "repr": repr_, "gamma": gamma, "output": out, "reduce_k": False},
             runner)

    t = cfg["train"]
    trained = []
    for r in plan:
        loss = model_loss(r["model"], cfg)
        values = {"model": r["model"], "repr": r["repr"], "name": r["name"], "data.sources": r["sources"],
                  "network.backbone": t["backbone"], "network.image_size": d["size"], "epochs": t["epochs"],
                  "data.steps_per_epoch": t["steps_per_epoch"], "data.workers": t["workers"],
                  "optim.lr": t["lr"], "optim.lr_decay": t["lr_decay"], "trials": t["trials"], "device": "cpu"}
        if loss.get("k", 0):
            gamma = _dictionary_gamma(loss) if r["model"].startswith("mx") else 0.0
            values["data.dictionary"] = dictionary_file(r["repr"], int(loss["k"]), gamma)
            values["loss.k"] = int(loss["k"])
        step(log, "train", workdir, values, runner)
        step(log, "evaluate", workdir, {"run": run_name(r)}, runner)
        trained.append(run_name(r))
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


def mean_std(metrics: dict, metric: str) -> tuple[float, float]:
    """Mean over classes of the per-class value, mean and std over trials (camera convention)."""
    summary = metrics["metrics"]["camera"]["mean"][metric]
    return float(summary["mean"]), float(summary.get("std") or 0.0)


def summarise(workdir: Path, plan: list[dict], cfg: dict, seconds: float) -> str:
    rows, values = [], {}
    for r in plan:
        name = run_name(r)
        try:
            m = metrics_of(workdir, name)
            med, med_sd = mean_std(m, "MedErr")
            acc, acc_sd = mean_std(m, "Acc_pi/6")
        except (OSError, KeyError, ValueError) as exc:
            rows.append(f"| {name} | (no metrics: {exc}) | |")
            continue
        values[name] = (med, acc)
        rows.append(f"| {name} | {med:.1f} ± {med_sd:.1f} | {acc:.3f} ± {acc_sd:.3f} |")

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
    lines = [
        "# Accuracy on synthetic Pascal3D+ (bench/accuracy.py)",
        "",
        f"Configuration: classes {', '.join(CLASSES)}; synth pascal3d {cfg['data']['per_class']} images a class "
        f"(test images show only CAD model {cfg['data']['heldout_cad']}, which no training image uses), "
        f"synth renderforcnn {cfg['data']['rendered_per_class']} a class, crops / patches of "
        f"{cfg['data']['size']} px, the paper's jitter grid; small CNN from scratch, "
        f"{cfg['train']['epochs']} epochs x {cfg['train']['steps_per_epoch']} steps, Adam lr "
        f"{cfg['train']['lr']:g} x {cfg['train']['lr_decay']:g} per epoch, {cfg['train']['trials']} trials, the "
        f"paper's K / alpha / gamma per model. Test split, ground-truth boxes, camera convention; mean over "
        f"classes of the per-class value, mean ± std over trials. Wall time {seconds / 60:.0f} min on this "
        "machine's 2 cores.",
        "",
        "| run | MedErr (deg) | Acc_pi/6 |",
        "|---|---:|---:|",
        *rows,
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
