"""Does Render-for-CNN's recipe on many textured models help? mg+ trained on two rendered sets.

    .venv/bin/python bench/renderforcnn_evidence.py --workdir bench-evidence-work      # about 1 h of CPU
    .venv/bin/python bench/renderforcnn_evidence.py --workdir bench-evidence-work --steps 300 --rendered-per-class 300
    .venv/bin/python bench/renderforcnn_evidence.py --workdir /scratch/ev --smoke        # a dry run

``--steps`` and ``--rendered-per-class`` size it to the machine (the same for both arms; the
record's command line says which were used).

The data are bench/accuracy.py's synthetic benchmark (fewer images, see :data:`DATA`): ``synth
pascal3d`` with CAD model 6 of every class held out of the training part and the test part
showing only that model, so every test image shows a model that no training image (real or
rendered) uses. Two rendered sets, both made by ``synth renderforcnn`` with the same recipe
(views and truncations from the work directory's annotations, Render-for-CNN's lights, crops and
background overlay, 12 % of 1920 x 1080) and the same number of images a class:

- ``textured``: posepipe's ShapeNet-layout folder of :data:`TEXTURED_MODELS` procedural models a
  class (all but the held-out sixth), OBJ + MTL + textures, read by the ShapeNet reader and drawn
  by the textured renderer;
- ``untextured``: the 6 procedural models a class (5 without the held-out one) as untextured
  meshes with a random colour a part and image: posepipe's rendered set before Render-for-CNN's
  recipe had ShapeNet (the models, not the old renderer).

Both train mg+ (rendered + real jittered crops, the CPU recipe of bench/accuracy.py: small_flat
at 48 px, AdamW, warm-up + cosine, no ms+ warm-up) for the same step budget, 3 trials each (with
``--jobs 2`` the two arms side by side, one process each). The
step budget is fixed before the runs (``--steps``), nothing is selected on test: the val MedErr
of the held-out monitor is shown beside the test figures. The table gives each arm's test
MedErr and Acc_pi/6 (mean over classes; mean +- std over the 3 trials) and whether the
difference of the means exceeds 2 standard deviations of the trials (pooled).

Records the summary (``bench/record.py``: ``bench/results/renderforcnn_evidence/``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import accuracy as A
import record

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

from posepipe.core.executor import Step, run_chain
from posepipe.core.parallel import Runner

TEXTURED_MODELS = 60
UNTEXTURED_MODELS = 6
# bench/accuracy.py's data, smaller: 300 images a class (67 training photos, 213 test, 20 val),
# 600 renders a class
DATA = {**A.CONFIG["data"], "per_class": 300, "rendered_per_class": 600}
SMOKE_DATA = {**A.SMOKE["data"], "rendered_per_class": 24}
ARMS = {"textured": {"builtin": "shapenet", "builtin_models": TEXTURED_MODELS},
        "untextured": {"builtin": "procedural", "builtin_models": UNTEXTURED_MODELS}}
RENDER_PERCENTAGE = 12
TRIALS = 3
REAL_FILES = ("annotations.h5", "crops.h5", "jitter.h5")


def real_data(data: dict, workdir: Path, runner: Runner, log, materialize: bool) -> None:
    """The benchmark's real part (bench/accuracy.py's data stages but the rendered ones)."""
    A.step(log, "synth-pascal3d", workdir, {"classes": A.CLASSES, "per_class": data["per_class"], "seed": data["seed"],
                                            "heldout_cad": data["heldout_cad"], "pascal_heldout_only": True,
                                            "pascal_fraction": data["pascal_fraction"],
                                            "pascal_val_fraction": data["pascal_val_fraction"]}, runner)
    A.step(log, "prepare-pascal3d", workdir, {}, runner)
    A.step(log, "crop", workdir, {"size": data["size"]}, runner)
    A.step(log, "jitter", workdir, {"size": data["size"], "materialize": materialize}, runner)


def share_real_data(source: Path, target: Path) -> None:
    """The second arm's work directory gets the first's real data as hard links (the same bytes,
    the same stamps: its data stages are up to date)."""
    target.mkdir(parents=True, exist_ok=True)
    if not (target / "data" / "pascal3d").exists():
        shutil.copytree(source / "data" / "pascal3d", target / "data" / "pascal3d", copy_function=os.link)
    for name in REAL_FILES:
        if not (target / name).exists():
            os.link(source / name, target / name)


def rendered_data(arm: str, data: dict, workdir: Path, runner: Runner, log) -> None:
    A.step(log, "synth-renderforcnn", workdir, {"classes": A.CLASSES, "per_class": data["rendered_per_class"],
                                                "seed": data["seed"], "heldout_cad": data["heldout_cad"],
                                                "resolution_percentage": RENDER_PERCENTAGE, **ARMS[arm]}, runner)
    A.step(log, "prepare-renderforcnn", workdir, {"size": data["size"]}, runner)


def summary(workdirs: dict[str, Path], steps: int, cfg: dict, seconds: float) -> str:
    import numpy as np

    rows, trials = [], {}
    for arm, workdir in workdirs.items():
        names = [A.run_name(run_of(arm, trial)) for trial in range(TRIALS)]
        means = [A.metrics_of(workdir, name)["metrics"]["camera"]["mean"] for name in names]
        trials[arm] = (np.array([m["MedErr"]["mean"] for m in means]), np.array([m["Acc_pi/6"]["mean"] for m in means]))
        med, med_sd = float(trials[arm][0].mean()), float(trials[arm][0].std(ddof=1))
        acc, acc_sd = float(trials[arm][1].mean()), float(trials[arm][1].std(ddof=1))
        val = float(np.mean([A.val_mederr(workdir, name) for name in names]))
        info = json.loads((workdir / "data" / "renderforcnn" / "synth.json").read_text())
        models = sum(c["models"] for c in info["classes"].values()) // len(info["classes"])
        images = sum(c["images"] for c in info["classes"].values())
        rows.append(f"| {arm} | {models} | {images} | {med:.1f} ± {med_sd:.1f} | {acc:.3f} ± {acc_sd:.3f} | "
                    f"{val:.1f} | {', '.join(f'{v:.1f}' for v in trials[arm][0])} |")
    lines = [f"# mg+ on two rendered sets: {TEXTURED_MODELS - 1} textured ShapeNet-format models a class against "
             f"{UNTEXTURED_MODELS - 1} untextured ones", "",
             f"Data: bench/accuracy.py's synthetic benchmark, {len(A.CLASSES)} classes ({', '.join(A.CLASSES)}), "
             f"{cfg['per_class']} images a class, CAD model {cfg['heldout_cad']} held out of every training image "
             f"and the only model of the test images; {cfg['rendered_per_class']} renders a class "
             f"({RENDER_PERCENTAGE} % of 1920 x 1080, the same recipe for both). mg+ on small_flat at "
             f"{cfg['size']} px, {steps} steps, {TRIALS} trials, no ms+ warm-up. Test = the held-out CAD model; "
             f"val MedErr from the held-out monitor (nothing selected on test). Wall time {seconds / 60:.0f} min.",
             "", "| rendered set | models a class | images | test MedErr (deg) | test Acc_pi/6 | val MedErr | "
             "MedErr of each trial |", "|---|---:|---:|---:|---:|---:|---|", *rows, ""]
    (tm, ta), (um, ua) = trials["textured"], trials["untextured"]
    for label, a, b, unit in (("MedErr", um, tm, " deg"), ("Acc_pi/6", ua, ta, "")):
        diff = float(b.mean() - a.mean())
        pooled = float(np.sqrt((a.var(ddof=1) + b.var(ddof=1)) / 2)) if len(a) > 1 else float("nan")
        verdict = "exceeds" if abs(diff) > 2 * pooled else "does not exceed"
        lines.append(f"- {label}: textured - untextured = {diff:+.3f}{unit}; the pooled std of the trials is "
                     f"{pooled:.3f}{unit}: the difference {verdict} 2 std.")
    return "\n".join(lines) + "\n"


def train_arm(arm: str, workdir: Path, cfg: dict, log) -> None:
    """One arm's dictionary, its :data:`TRIALS` trials side by side (one run of one trial each,
    seeds 0, 1, 2: one process a trial) and their evaluation."""
    plan = [run_of(arm, trial) for trial in range(TRIALS)]
    runner = Runner(jobs=TRIALS, show_progress=False)
    A.make_dictionaries(plan[:1], cfg, workdir, runner, log)
    steps = []
    for trial, r in enumerate(plan):
        base = A.training_step(r, cfg)
        steps.append(Step("train", {**base.values, "seed": trial}, group="train", group_jobs=TRIALS,
                          label=f"{base.label}, seed {trial}"))
    run_chain(steps, workdir, runner=runner, log=log, announce=True)
    for r in plan:
        A.step(log, "evaluate", workdir, {"run": A.run_name(r)}, runner)


def run_of(arm: str, trial: int) -> dict:
    return {"model": "mg+", "repr": "axis-angle", "sources": "both", "name": f"{arm}-rendered-seed{trial}",
            "tier": "evidence"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=Path("bench-evidence-work"))
    parser.add_argument("--steps", type=int, default=1000, help="training steps of each trial")
    parser.add_argument("--rendered-per-class", type=int, default=DATA["rendered_per_class"],
                        help="renders a class in each arm")
    parser.add_argument("--smoke", action="store_true", help="tiny data, a few steps: checks the script")
    parser.add_argument("--jobs", type=int, default=2, help="2 or more: the two arms train side by side")
    parser.add_argument("--train-arm", choices=list(ARMS), help=argparse.SUPPRESS)  # the side-by-side children
    args = parser.parse_args()
    record.variant("smoke" if args.smoke else "")
    data = SMOKE_DATA if args.smoke else {**DATA, "rendered_per_class": args.rendered_per_class}
    steps = 4 if args.smoke else args.steps
    base = {**(A.SMOKE if args.smoke else A.CONFIG), "data": data}
    cfg = {**base, "tiers": {"evidence": (steps, 1, max(1, steps // 5), "")}}
    runner = Runner(jobs=args.jobs, show_progress=False)
    start = time.monotonic()

    def log(line: str) -> None:
        print(f"[{time.monotonic() - start:7.0f} s] {line}", flush=True)

    root = args.workdir.absolute()
    workdirs = {arm: root / arm for arm in ARMS}
    if args.train_arm:
        train_arm(args.train_arm, workdirs[args.train_arm], cfg, log)
        return 0
    first = workdirs["textured"]
    real_data(data, first, runner, log, materialize=not args.smoke)
    share_real_data(first, workdirs["untextured"])
    for arm, workdir in workdirs.items():
        rendered_data(arm, data, workdir, runner, log)
    if args.jobs >= 2:
        # the two arms train at the same time, one process each, which trains its trials side by side
        children = {}
        for arm, workdir in workdirs.items():
            out = (workdir / "train.log").open("w")
            children[arm] = (subprocess.Popen([sys.executable, __file__, *sys.argv[1:], "--train-arm", arm],
                                              stdout=out, stderr=subprocess.STDOUT,
                                              env={**os.environ, "POSEPIPE_BENCH_RECORD": "0"}), out)
            log(f"training {arm} in process {children[arm][0].pid} (log: {workdir / 'train.log'})")
        for arm, (child, out) in children.items():
            code = child.wait()
            out.close()
            log(f"training {arm}: exit {code}")
            if code:
                raise SystemExit(f"training {arm} failed: see {workdirs[arm] / 'train.log'}")
    else:
        for arm, workdir in workdirs.items():
            train_arm(arm, workdir, cfg, log)
    text = summary(workdirs, steps, data, time.monotonic() - start)
    print(text)
    record.results(text)
    return 0


if __name__ == "__main__":
    sys.exit(record.run("renderforcnn_evidence", main))
