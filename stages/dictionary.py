"""Stage ``dictionary``: K-Means pose dictionaries, hard and soft labels -> ``dictionary.h5``.

Reference (inputs, outputs and every stored field): ``docs/dictionary.md``, section
"Reference: `posepipe dictionary`".

Convention: targets ``y*`` are the source file's ``rotvec`` / ``quat`` (camera) or
    ``rotvec_paper`` / ``quat_paper`` (paper) column: axis-angle, or quaternions (quaternion
    order; all posepipe.geometry) put on the hemisphere ``w >= 0``. The rotation ``R*`` is the
    matching ``rotation`` / ``rotation_paper`` column (object-to-camera for ``camera``); a
    target column that disagrees with its rotation column (by more than 1e-5 rad) is refused.
Convention: angles in attributes named ``*_deg`` are degrees (geodesic), everything else radians.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from posepipe.core.cache import StampError, read_stamp
from posepipe.core.errors import InputError, ManifestError
from posepipe.core.manifest import default_manifest, diff_keys, lookup
from posepipe.core.stage import Check, Option, Stage
from posepipe.core.tables import text_table
from posepipe.dictionary import kmeans as pdict
from posepipe.dictionary.fitting import (
    DictionaryConfig,
    check_groups,
    class_list,
    files_text,
    fit_group,
    fit_items,
    group_names,
)
from posepipe.dictionary.samples import read_all
from posepipe.dictionary.writer import Sweep, sweep_table, write_dictionary, write_sweep
from posepipe.io import contracts as C
from posepipe.names import CONVENTIONS, REPRS
from posepipe.pascal3d.layout import check_classes, short_name

FILES = {name: C.CONTRACTS[name].file for name in ("rendered", "crops", "jitter")}
MODEL_DICTIONARIES = "dictionaries"  # the folder of the dictionaries made for the models (model_dictionary)
SOURCES = {"rendered": ("rendered",), "crops": ("crops",), "real": ("crops", "jitter"),
           "all": ("rendered", "crops", "jitter")}
SWEEP = "dictionary-sweep.h5"


# --------------------------------------------------------------------------- manifest helpers

def parse_k(text: str):
    """``--k 200`` -> 200; ``--k 16,50,100`` -> [16, 50, 100] (a sweep)."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise ManifestError(f"--k expects an integer or a comma list of integers, got {text!r}",
                            path="command line") from None
    if not values:
        raise ManifestError("--k needs at least one value", path="command line")
    return values[0] if len(values) == 1 and "," not in str(text) else values


def _comma_list(text: str) -> list[str]:
    return [p.strip() for p in str(text).split(",") if p.strip()]


def requested_ks(manifest: dict) -> list[int]:
    k = manifest["k"]
    ks = k if isinstance(k, list) else [k]
    if not ks or any(isinstance(v, bool) or not isinstance(v, int) or v < 2 for v in ks):
        raise ManifestError(f"key 'k' must be an integer >= 2 or a non-empty list of them, got {k!r}")
    return ks


def is_sweep(manifest: dict) -> bool:
    return isinstance(manifest["k"], list)


def fit_files(manifest: dict) -> tuple[str, ...]:
    return SOURCES[manifest["source"]]


def labelled_files(manifest: dict) -> tuple[str, ...]:
    """Files whose samples get labels: the fit files and ``label``, in FILES order."""
    wanted = set(fit_files(manifest)) | set(manifest["label"])
    if is_sweep(manifest):
        wanted = set(fit_files(manifest))  # a sweep only measures the floor
    return tuple(name for name in FILES if name in wanted)


def _inputs(manifest: dict, workdir: Path) -> dict[str, Path]:
    names = set(labelled_files(manifest))
    if "jitter" in names:
        names.add("crops")  # the split of each jittered crop
    return {name: Path(workdir) / FILES[name] for name in FILES if name in names}


def _output(manifest: dict) -> str:
    """``output`` if set (several dictionaries side by side, e.g. one per K for the models that
    need different K), else ``dictionary.h5`` (``dictionary-sweep.h5`` for a sweep)."""
    if manifest["output"]:
        return manifest["output"]
    return SWEEP if is_sweep(manifest) else C.DICTIONARY


def model_dictionary(k: int, repr: str, convention: str, gamma: float, per_class: bool) -> dict:
    """This stage's values (dotted keys) for the dictionary a model trains on: ``k``, ``repr``,
    ``convention``, ``gamma`` (0: the paper's rule), ``per_class``, the other keys this stage's
    defaults; and its ``output``: ``dictionary.h5`` when these are the defaults (what
    ``posepipe dictionary`` writes without flags), else a file named after what it holds,
    ``dictionaries/<repr>-k<K>[-gamma<g>][-per-class][-paper].h5`` (e.g.
    ``dictionaries/axis-angle-k16.h5``, ``dictionaries/axis-angle-k100-gamma10.h5``). The same
    values from the command line (``posepipe dictionary --k 16 --output dictionaries/axis-angle-k16.h5``)
    make the same file with the same cache key."""
    values = {"k": int(k), "repr": repr, "convention": convention, "gamma": float(gamma), "per_class": bool(per_class)}
    base, _ = default_manifest(STAGE)
    if all(base[key] == value for key, value in values.items()):
        return {**values, "output": ""}
    name = (f"{repr}-k{int(k)}" + (f"-gamma{float(gamma):g}" if gamma else "") + ("-per-class" if per_class else "")
            + ("" if convention == "camera" else f"-{convention}"))
    return {**values, "output": f"{MODEL_DICTIONARIES}/{name}.h5"}


def instances(workdir: Path) -> list[dict]:
    """The values of the default dictionary and of every dictionary made for the models
    (``dictionaries/*.h5``, read from their stamps), for ``posepipe status``."""
    out: list[dict] = [{}]
    base, _ = default_manifest(STAGE)
    for path in sorted(Path(workdir, MODEL_DICTIONARIES).glob("*.h5")):
        try:
            stamp = read_stamp(path, "h5")
        except StampError:
            stamp = None
        made = (stamp or {}).get("manifest") or {}
        if not made:  # unreadable, or not a posepipe output: its own row says so
            out.append({"output": f"{MODEL_DICTIONARIES}/{path.name}"})
            continue
        out.append({key: lookup(made, key) for key in diff_keys(base, made) if lookup(made, key) is not None})
    return out


def config_of(manifest: dict) -> DictionaryConfig:
    """The typed configuration of a run; an unknown representation or metric is refused here,
    before any work."""
    return DictionaryConfig(
        ks=tuple(requested_ks(manifest)), sweep=is_sweep(manifest), repr=pdict.check_repr(manifest["repr"]),
        convention=manifest["convention"], metric=pdict.check_metric(manifest["metric"]),
        source=manifest["source"], fit_files=fit_files(manifest), label_files=labelled_files(manifest),
        per_class=bool(manifest["per_class"]), classes=tuple(manifest["classes"]),
        train_splits=tuple(manifest["train_splits"]), seed=manifest["seed"], gamma=manifest["gamma"],
        reduce_k=bool(manifest["reduce_k"]), compare=bool(manifest["compare"]),
        kmeans=pdict.KMeansSettings(n_init=manifest["n_init"], max_iter=manifest["max_iter"], tol=manifest["tol"],
                                    minibatch_above=manifest["minibatch_above"], batch_size=manifest["batch_size"]))


# --------------------------------------------------------------------------- summaries

def _fmt(value) -> str:
    if isinstance(value, float):
        return "-" if value != value else f"{value:.2f}"
    return str(value)


def table(headers: list[str], rows: list[list]) -> str:
    """A Markdown table, columns padded."""
    return "\n".join(text_table(headers, [[_fmt(v) for v in row] for row in rows], markdown=True))


def _label(group: str) -> str:
    return short_name(group)


def _floor_summary(config: DictionaryConfig, floors: dict[str, dict]) -> str:
    metrics = config.metrics
    rows = [[_label(group), entry["samples"], entry["k"]] + [entry[m] for m in metrics]
            for group, entry in floors.items()]
    headers = ["class", "samples", "K"] + [f"floor {m} (deg)" + (" *" if m == config.metric else "") for m in metrics]
    if len(rows) > 1:
        rows.append(["mean", sum(r[1] for r in rows), "", *np.mean([r[3:] for r in rows], axis=0).tolist()])
    return (f"quantization floor (median geodesic error of a perfect classifier, {config.convention} "
            f"convention, {config.repr}; * = the metric of the stored dictionaries):\n" + table(headers, rows))


def _sweep_summary(config: DictionaryConfig, sweep: Sweep, groups: list[str]) -> tuple[str, dict]:
    """The summary text and the ``quantization_floor_sweep`` attr: per metric, group and K the floor."""
    ks = config.ks
    parts, floors = [], {}
    for m in config.metrics:
        values = np.asarray(sweep.floors[m]).reshape(len(groups), len(ks))
        floors[m] = {g: dict(zip(map(str, ks), values[i].tolist())) for i, g in enumerate(groups)}
        rows = [[k] + values[:, j].tolist() + ([float(values[:, j].mean())] if len(groups) > 1 else [])
                for j, k in enumerate(ks)]
        headers = ["K"] + [_label(g) for g in groups] + (["mean"] if len(groups) > 1 else [])
        parts.append(f"quantization floor, {m} K-Means (median geodesic error in degrees, "
                     f"{config.convention} convention, {config.repr}):\n" + table(headers, rows))
    reduced = [(g, k, u) for g, k, u in zip(sweep.group, sweep.k, sweep.k_used) if k != u]
    if reduced:
        parts.append("K reduced to the distinct poses for: "
                     + ", ".join(f"{_label(g)} {k}->{u}" for g, k, u in reduced))
    return "\n\n".join(parts), floors


# --------------------------------------------------------------------------- the stage

def _run(manifest: dict, inputs) -> dict:
    config = config_of(manifest)
    samples = read_all(inputs.paths, config.label_files, config.repr, config.convention, config.train_splits,
                       config.classes)
    fits = config.fit_files
    check_classes(config.classes, class_list(samples), samples[fits[0]].path)
    if sum(len(samples[f].index) for f in fits) == 0:
        raise InputError(f"no training samples in {files_text(fits)}"
                         + (f" for classes {', '.join(manifest['classes'])}" if manifest["classes"] else ""),
                         path=samples[fits[0]].path,
                         hint=f"check train_splits = {manifest['train_splits']}" if "crops" in fits else None)
    groups = group_names(config, samples)
    if not config.sweep:
        check_groups(config, samples, groups)
    items = fit_items(config, samples, groups, inputs.log)
    results = list(inputs.runner.map(fit_group, items, desc="K-Means", unit="dictionary"))
    if config.sweep:
        sweep = sweep_table(items, results, config.ks, config.metrics)
        write_sweep(inputs.output, config, sweep)
        summary, floors = _sweep_summary(config, sweep, [it.group for it in items])
        return {"summary": summary, "attrs": {"quantization_floor_sweep": floors}}
    floors = write_dictionary(inputs.output, config, samples, items, results)
    return {"summary": _floor_summary(config, floors), "attrs": {"quantization_floor_deg": floors}}


STAGE = Stage(
    name="dictionary",
    version=1,
    run=_run,
    output=_output,
    inputs=_inputs,
    upstream=("prepare-renderforcnn", "crop", "jitter"),
    instances=instances,
    options=(
        Option(("--k",), "k", "Key poses per dictionary; a comma list (16,50,100,200,400) runs a sweep of the "
               "quantization floor into dictionary-sweep.h5.", parse=parse_k, metavar="K|K1,K2,..."),
        Option(("--repr",), "repr", "Target representation (shared with train and evaluate).", choices=REPRS),
        Option(("--output",), "output", "Output file in the work directory (default dictionary.h5), e.g. "
               "dictionary-k16.h5 beside the K = 200 one.", metavar="FILE"),
        Option(("--source",), "source", "Targets to cluster: rendered.h5 (the paper), crops.h5 training split, "
               "real (crops + jitter.h5) or all.", choices=tuple(SOURCES)),
        Option(("--per-class/--shared",), "per_class",
               "One dictionary per class, or one shared by all classes (default, the paper's code)."),
        Option(("--convention",), "convention", "Target rotation convention.", choices=CONVENTIONS),
        Option(("--metric",), "metric", "K-Means in the representation's coordinates (euclidean, the paper) or "
               "on SO(3) (geodesic assignment, chordal-mean centres).", choices=pdict.METRICS),
        Option(("--label",), "label", "Further files to label with the dictionaries: comma list of rendered, "
               "crops, jitter (default jitter; \"\" for none).", parse=_comma_list, metavar="FILES"),
        Option(("--classes",), "classes", "Only these classes (comma list; default all present).",
               parse=_comma_list, metavar="CLASSES"),
        Option(("--seed",), "seed", "Seed of the K-Means initialisations.", metavar="INT"),
        Option(("--gamma",), "gamma", "Soft-label gamma; 0 = 0.5 / min distance^2 between key poses.",
               metavar="FLOAT"),
        Option(("--reduce-k/--no-reduce-k",), "reduce_k", "Lower K for a class with fewer distinct poses "
               "instead of stopping."),
        Option(("--compare/--no-compare",), "compare", "Also fit with the other metric to compare floors."),
    ),
    checks={
        "k": Check(types=(int, list), min=2),
        "repr": Check(choices=REPRS),
        "convention": Check(choices=CONVENTIONS),
        "metric": Check(choices=pdict.METRICS),
        "source": Check(choices=tuple(SOURCES)),
        "label": Check(types=(list,), choices=tuple(FILES)),
        "classes": Check(types=(list,)),  # checked against the files' class list
        "seed": Check(min=0),
        "n_init": Check(min=1, max=100),
        "max_iter": Check(min=1),
        "tol": Check(min=0.0),
        "minibatch_above": Check(min=1),
        "batch_size": Check(min=1),
        "gamma": Check(min=0.0),
    },
    examples="""\
posepipe dictionary                          # K = 200 shared by all classes on rendered.h5; labels rendered + jitter
posepipe dictionary --label ""               # rendered.h5 only
posepipe dictionary --repr quaternion --metric geodesic --label crops,jitter
posepipe dictionary --source real --shared --k 100
posepipe dictionary --k 16,50,100,200,400    # quantization-floor sweep -> dictionary-sweep.h5
""",
)
