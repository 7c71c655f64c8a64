"""Levers of the demo measured on val only, on another draw of the demo's synthetic data.

    .venv/bin/python bench/demo_levers.py --workdir bench-levers-work
    .venv/bin/python bench/demo_levers.py --workdir bench-levers-r600-work --rendered 600 --levers plain
    .venv/bin/python bench/demo_levers.py --workdir W --models re,ms+,mx+ --levers plain --steps 300

The demo's settings (``manifests/demo.toml``, table ``full``, without its ``model_warmup``: the
base every lever here, that one included, was measured from) with two changes to its data, so
that nothing here is the demo's own test: another seed of the synthetic data (``--data-seed``,
default 1: other procedural CAD models, other photos, other renders) and a larger val split
(``--val-fraction`` of the Pascal part goes to val instead of the demo's 0.1: with 0.5, 60 val
images a class, 883 objects; the rest is a test split nothing here reads). Trains each of
``--models`` (default mg and mg+, the pair the demo cannot tell apart; any of the 17 models, each
on the demo's one K = 16 dictionary) with each lever of
``--levers`` on the demo's recipe, side by side (``--at-once`` trainings at a time, 1 torch
thread each, as the demo), with the held-out monitor on val only, then scores every run with
``evaluate --split val``. Levers (the train stage's ``[augment]`` table; 1 trial each):

- ``plain``: the demo's recipe without a warm-up phase (the demo before ``model_warmup``);
- ``shift``: 2D shifts of up to 4 pixels (of 48);
- ``colour``: brightness, contrast and saturation factors in [0.6, 1.4] (torchvision's
  ``ColorJitter(0.4, 0.4, 0.4)``);
- ``shift-colour``: both;
- ``ms-warmup``: the paper's start for mg, mg+, mr, mr+ (their model files' ``ms`` / ``ms+``
  warm-up) within the demo's step budget: its first half on the warm-up loss, the second on the model's,
  one optimiser and one cosine schedule across the two (kept: the demo's ``model_warmup``);
- ``re-warmup`` (rg only): the same split with re's Euclidean loss before rg's geodesic loss;
- ``demo``: the demo's recipe as ``manifests/demo.toml`` sets it (``model_warmup`` with its
  ``warmup_models``: ``ms-warmup`` for mg and mg+, ``re-warmup`` for rg, ``plain`` for the rest).

Beside the levers: ``--builtin procedural`` renders the built-in models untextured (``synth
renderforcnn --builtin``; the default is the demo's ``shapenet``, textured), ``--set KEY=VALUE``
(repeatable; a TOML value) sets a train-stage key on every training, ``--size PX`` makes the
crops, renders and patches at another side (the network's input with them), ``--paper-k`` trains
each dictionary model with its model file's K (the paper's: 200 for c and mg, 16 for mg+) on a
dictionary of that K (``dictionary-k<K>.h5``) instead of the demo's one K = 16 dictionary, and
``--tag NAME`` names those runs apart (``<model>-axis-angle-<lever>-<tag>``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import record

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

import accuracy as bench

from posepipe.cli.demo import budget_values, demo_plan, demo_settings
from posepipe.core.executor import Step, execute_stage, run_chain
from posepipe.core.parallel import Runner
from posepipe.names import DICTIONARY_FREE

COLOUR = {"augment.brightness": 0.4, "augment.contrast": 0.4, "augment.saturation": 0.4}
# ms-warmup: the model file's warm-up loss first, inside the same budget (lever_values)
LEVERS = {"plain": {}, "shift": {"augment.shift": 4}, "colour": COLOUR, "shift-colour": {"augment.shift": 4, **COLOUR},
          "ms-warmup": {}, "re-warmup": {}, "demo": {}}


def lever_values(lever: str, model: str, steps: int) -> dict:
    """The train values of ``lever`` for ``model`` and a budget of ``steps`` steps in one epoch;
    ``ms-warmup`` and ``re-warmup`` split the budget as the demo's ``model_warmup`` does
    (:func:`posepipe.cli.demo.budget_values`: two epochs of half the steps where the model has a
    warm-up loss, the whole budget where it has none)."""
    values = dict(LEVERS[lever])
    if not lever_applies(lever, model):
        raise ValueError(f"the {lever} lever is rg's (the Euclidean loss before the geodesic), not {model}'s")
    if lever in ("ms-warmup", "re-warmup", "demo"):
        warmups = dict(demo_settings(quick=False)["warmup_models"]) if lever == "demo" else \
            {"rg": "re"} if lever == "re-warmup" else {}
        budget = {"model_warmup": True, "steps_per_epoch": steps, "epochs": 1, "warmup_models": warmups}
        values.update(budget_values(model, budget))
    return values


def model_k(model: str) -> int:
    """K of ``model``'s model file (``manifests/models``): the paper's number of key poses."""
    from posepipe.stages.train import defaults

    return int(defaults({"model": model})["loss"]["k"])


def paper_k_dictionaries(models, values: dict, demo_k: int) -> list[dict]:
    """``--paper-k``: the dictionary stage's values for each K of the model files of ``models``
    other than the demo's ``demo_k`` (whose dictionary, made with ``values``, is ``dictionary.h5``):
    the same values with that K, into ``dictionary-k<K>.h5``."""
    ks = sorted({model_k(model) for model in models if model not in DICTIONARY_FREE} - {int(demo_k)})
    return [{**values, "k": k, "output": f"dictionary-k{k}.h5"} for k in ks]


def paper_k_values(model: str, demo_k: int) -> dict:
    """``--paper-k``: the train values that give ``model`` its model file's K and the dictionary
    of that K (:func:`paper_k_dictionaries`); none where that K is the demo's or it has no dictionary."""
    k = 0 if model in DICTIONARY_FREE else model_k(model)
    if k in (0, int(demo_k)):
        return {}
    return {"loss.k": k, "data.dictionary": f"dictionary-k{k}.h5"}


def lever_applies(lever: str, model: str) -> bool:
    """Whether ``lever`` is defined for ``model`` (``re-warmup`` only for rg); the scripts skip the
    pairs where it is not."""
    return lever != "re-warmup" or model == "rg"


def parse_levers(text: str) -> list[str]:
    """``--levers``: comma-separated names of LEVERS."""
    levers = text.split(",")
    unknown = [lever for lever in levers if lever not in LEVERS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown lever {unknown[0]!r}: one of {', '.join(LEVERS)}")
    return levers


def parse_setting(text: str) -> tuple[str, object]:
    """``--set KEY=VALUE``: a dotted train key and its TOML value."""
    import tomllib
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value  # a bare word: a string


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--models", default="mg,mg+")
    parser.add_argument("--levers", type=parse_levers, default=list(LEVERS),
                        help=f"comma-separated, of {', '.join(LEVERS)}")
    parser.add_argument("--data-seed", type=int, default=1, help="seed of the synthetic data (the demo's: 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the trainings (the demo's: 0)")
    parser.add_argument("--val-fraction", type=float, default=0.5, help="share of the Pascal part in val")
    parser.add_argument("--rendered", type=int, default=0, help="renders a class (0: the demo's)")
    parser.add_argument("--at-once", type=int, default=4, help="trainings at a time")
    parser.add_argument("--steps", type=int, default=0, help="steps of each training (0: the demo's)")
    parser.add_argument("--size", type=int, default=0,
                        help="side of the crops, renders and patches and the network's input (0: the demo's)")
    parser.add_argument("--builtin", choices=("shapenet", "procedural"), default="shapenet",
                        help="synth renderforcnn --builtin (the demo's: shapenet, textured)")
    parser.add_argument("--set", dest="train_values", type=parse_setting, action="append", default=[],
                        metavar="KEY=VALUE", help="a train-stage key set on every training (a TOML value)")
    parser.add_argument("--tag", default="", help="suffix of the run names")
    parser.add_argument("--paper-k", action="store_true",
                        help="each dictionary model with its model file's K (the paper's: 200 for c and mg, 16 for "
                             "mg+), on a dictionary of that K, instead of the demo's one K = 16 dictionary")
    args = parser.parse_args()
    levers = args.levers
    settings = dict(demo_settings(quick=False))
    settings["models"] = args.models.split(",")  # any of the models, not only the demo's five
    settings["model_warmup"] = False  # the base the levers were measured from; ms-warmup is the demo's model_warmup
    settings["pascal_val_fraction"] = 1.0 - args.val_fraction  # the demo.toml key is the test share
    if args.steps:
        settings["steps_per_epoch"] = args.steps
    if args.rendered:
        settings["rendered_per_class"] = args.rendered
    if args.size:
        settings["size"] = args.size
    plan = demo_plan(settings)
    workdir = args.workdir.absolute()
    runner = Runner(jobs=2, show_progress=False)
    start = time.monotonic()

    def log(line: str) -> None:
        print(f"[{time.monotonic() - start:7.0f} s] {line}", flush=True)

    steps, runs = [], []
    for name, values in plan:
        if name.startswith("synth-"):
            builtin = {"builtin": args.builtin} if name == "synth-renderforcnn" else {}
            steps.append(Step(name, {**values, "seed": args.data_seed, **builtin}, label=name))
        elif name == "dictionary" and args.paper_k:
            steps.append(Step(name, values, label=name))
            steps += [Step(name, v, label=f"{name} k {v['k']}")
                      for v in paper_k_dictionaries(settings["models"], values, settings["k"])]
        elif name == "train" and values["model"] in args.models.split(","):
            if args.paper_k:
                values = {**values, **paper_k_values(values["model"], settings["k"])}
            for lever in (lever for lever in levers if lever_applies(lever, values["model"])):
                # one run folder a training seed: the seeds of a lever sit side by side
                name = lever if args.seed == 0 else f"{lever}-seed{args.seed}"
                name += f"-{args.tag}" if args.tag else ""
                v = {**values, **lever_values(lever, values["model"], settings["steps_per_epoch"]),
                     **dict(args.train_values),
                     "seed": args.seed, "name": name, "monitor.splits": ["val"]}
                runs.append((values["model"], lever, f"{values['model']}-axis-angle-{name}"))
                steps.append(Step("train", v, label=f"train {runs[-1][2]}", group="train", group_jobs=args.at_once))
        elif name not in ("train", "evaluate", "report"):
            steps.append(Step(name, values, label=name))
    run_chain(steps, workdir, runner=runner, log=log, announce=True)
    print(f"\nval split, camera convention (data seed {args.data_seed}, training seed {args.seed}, "
          f"{settings['rendered_per_class']} renders a class, {settings['size']} px, "
          f"{settings['steps_per_epoch']} steps, "
          f"builtin {args.builtin}, set {dict(args.train_values) or 'nothing'}"
          f"{', K of the model files' if args.paper_k else ''}):")
    print("| model | lever | val MedErr (deg) | val Acc_pi/6 | monitor (step: val MedErr) |")
    print("| --- | --- | ---: | ---: | --- |")
    for model, lever, name in runs:
        # every val crop: the named test sets are drawn from the test split
        execute_stage("evaluate", workdir, values={"run": name, "split": "val", "convention": "camera",
                                                   "test_set": "all-crops"},
                      runner=runner)
        metrics = bench.metrics_of(workdir, name, split="val-all-crops")  # the folder of that test set
        med, acc = bench.mean_std(metrics, "MedErr")[0], bench.mean_std(metrics, "Acc_pi/6")[0]
        curve = " ".join(f"{p['step']}:{p['val']:.1f}" for p in bench.monitor_points(workdir, name)[0]
                         if p["step"] >= 300)
        print(f"| {model} | {lever} | {med:.2f} | {acc:.3f} | {curve} |")
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(record.run("demo_levers", main))
