"""``posepipe synth renderforcnn``: Render-for-CNN's rendered training set, rebuilt.

Reference (inputs, outputs and every stored field): ``docs/synth.md``, section
"Reference: `posepipe synth renderforcnn`".

Convention: views in degrees (Pascal3D+ azimuth, elevation, theta; Render-for-CNN's file names
    carry ``tilt = (-theta) mod 360``), distances in the model's units.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.core.stage import Check, Option, Stage
from posepipe.core.tables import text_table
from posepipe.io import contracts as C
from posepipe.objectnet3d.layout import synset_table
from posepipe.pascal3d.layout import CLASSES
from posepipe.shapenet import read_views
from posepipe.shapenet.layout import check_rendered_class
from posepipe.stages.synth_pascal3d import cad_root_path, parse_int_list
from posepipe.stages.synth_pascal3d import stage_inputs as cad_inputs
from posepipe.synth import models as M
from posepipe.synth.kde import DensitySettings, class_distributions, read_statistics
from posepipe.synth.overlay import index_backgrounds
from posepipe.synth.release import write_file
from posepipe.synth.renderforcnn import RecipeSettings, Shard, images_per_model, render_shard
from posepipe.synth.scene import training_indices
from posepipe.synth.shards import DONE, ShardStore, progress, read_done

DEFAULT_OUT = "data/renderforcnn"
BUILTIN_FOLDER = "shapenet"      # posepipe's own ShapeNet folder, in the work folder and then the output
SKIPPED_FILE = "skipped_models.txt"
SHOWN_SKIPPED = 20               # skipped models logged one a line; the rest are counted


def output_dir(manifest: dict) -> str:
    return manifest["out"] or DEFAULT_OUT


def _absolute(path: str) -> Path:
    """A path the user gave, from the current directory."""
    return Path(path).expanduser().absolute()


def source_of(manifest: dict) -> str:
    """Which models: ``shapenet`` (``--shapenet``), ``cad`` (``--cad-root``), else the built-in
    ones (``builtin = "shapenet"``: posepipe's ShapeNet folder; ``"procedural"``: untextured)."""
    if manifest["shapenet"] and manifest["cad_root"]:
        raise InputError("--shapenet and --cad-root are two sources of models; give one")
    if manifest["shapenet"]:
        return "shapenet"
    if manifest["cad_root"]:
        return "cad"
    return "builtin" if manifest["builtin"] == "shapenet" else "procedural"


def parse_classes(text: str) -> list[str]:
    """``--classes``: comma-separated classes, each with a ShapeNet synset."""
    return [check_rendered_class(name.strip()) for name in text.split(",") if name.strip()]


def selected_classes(manifest: dict) -> list[str]:
    """The manifest's classes (default Pascal3D+'s 12), each one with a ShapeNet synset
    (:func:`posepipe.objectnet3d.layout.synset_table`: ObjectNet3D's classes too, drawn by the
    built-in models of their stand-in class)."""
    classes = manifest["classes"] or list(CLASSES)
    for c in classes:
        check_rendered_class(c)
    return classes


def shapenet_root(manifest: dict, classes: list[str]) -> Path:
    """The ``--shapenet`` root, checked: a folder with the synset folder of every class."""
    root = _absolute(manifest["shapenet"])
    if not root.is_dir():
        raise InputError("ShapeNet folder not found", path=root, hint="--shapenet takes a ShapeNetCore v1 or v2 root")
    synsets = synset_table()
    missing = [c for c in classes if not (root / synsets[c]).is_dir()]
    if len(missing) == len(classes) and not any((root / s).is_dir() for s in synsets.values()):
        raise InputError("not a ShapeNetCore folder: no synset folder of the 12 classes (e.g. 02958343 for car)",
                         path=root, hint="--shapenet takes the folder that holds the synset folders")
    if missing:
        raise InputError(f"no folder {synsets[missing[0]]} ({missing[0]}) in the ShapeNet folder", path=root,
                         hint="choose the classes it has with --classes")
    return root


def viewpoints_file(manifest: dict, workdir: Path) -> Path | None:
    """The annotations the densities are estimated from: ``--viewpoints FILE``; by default the
    work directory's ``annotations.h5`` when it exists; None for the built-in prior."""
    value = manifest["viewpoints"]
    if value == "prior":
        return None
    if value:
        return _absolute(value)
    default = Path(workdir).absolute() / C.ANNOTATIONS
    return default if default.is_file() else None


def stage_inputs(manifest: dict, workdir: Path) -> dict[str, Path]:
    """Every file the images depend on: the ShapeNet folders of the classes, the CAD files, the
    background folder, the views file and the annotations of the densities."""
    classes = selected_classes(manifest)
    source = source_of(manifest)
    out: dict[str, Path] = {}
    if source == "shapenet":
        root = shapenet_root(manifest, classes)
        out.update({f"shapenet/{synset_table()[c]}": root / synset_table()[c] for c in classes})
    elif source == "cad":
        out.update(cad_inputs(manifest, workdir))
    if manifest["backgrounds"]:
        out["backgrounds"] = _absolute(manifest["backgrounds"])
    if manifest["views"]:
        out["views"] = _absolute(manifest["views"])
    annotations = viewpoints_file(manifest, workdir)
    if annotations is not None and not manifest["views"]:
        out["viewpoints"] = annotations
    return out


# --------------------------------------------------------------------------- typed configuration

def density_settings(manifest: dict) -> DensitySettings:
    rule = manifest["bandwidth"]
    if isinstance(rule, str) and rule not in ("render-for-cnn", "scott"):
        raise InputError(f"bandwidth must be \"render-for-cnn\", \"scott\" or a number, got {rule!r}")
    low, high = manifest["prior_distance"]
    if len(manifest["prior_distance"]) != 2 or low > high:
        raise InputError(f"prior_distance must be [low, high], got {manifest['prior_distance']}")
    return DensitySettings(bandwidth=rule, outlier_ratio=manifest["outlier_ratio"],
                           min_objects=manifest["min_objects"], prior_distance=(float(low), float(high)))


def recipe_settings(manifest: dict, backgrounds_digest: str) -> RecipeSettings:
    folder = str(_absolute(manifest["backgrounds"])) if manifest["backgrounds"] else ""
    return RecipeSettings(seed=manifest["seed"], resolution_percentage=manifest["resolution_percentage"],
                          truncation=manifest["truncation"], cluttered_ratio=manifest["cluttered_ratio"],
                          backgrounds=folder, backgrounds_digest=backgrounds_digest,
                          jpeg_quality=manifest["jpeg_quality"], max_faces=manifest["max_faces"],
                          supersample=manifest["supersample"])


@dataclass(frozen=True)
class Run:
    """Everything one run renders: the classes, each class's models, the shards."""

    classes: list[str]
    models: dict[str, list[M.ModelRef]]
    shards: list[Shard]
    facts: dict


def builtin_folder(work: Path, manifest: dict, classes: list[str]) -> Path:
    """posepipe's own ShapeNet folder in the work folder, written once (whole, or not at all)."""
    folder = work / BUILTIN_FOLDER
    if not folder.is_dir():
        partial = work / f".partial-{BUILTIN_FOLDER}"
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir()
        M.write_builtin_folder(partial, classes, manifest["builtin_models"], manifest["heldout_cad"])
        partial.rename(folder)
    return folder


def class_models(manifest: dict, classes: list[str], work: Path) -> dict[str, list[M.ModelRef]]:
    """Each class's models: found, held-out ones left out, then the seeded sample."""
    source = source_of(manifest)
    heldout = list(manifest["heldout_cad"])
    if source in ("builtin", "procedural"):
        for cls in classes:
            training_indices(manifest["builtin_models"], heldout, cls)  # refuses holding out every model
    if source == "shapenet":
        found = M.find_shapenet_models(shapenet_root(manifest, classes), classes)
    elif source == "builtin":
        found = M.find_shapenet_models(builtin_folder(work, manifest, classes), classes)
    elif source == "procedural":
        found = {c: M.procedural_refs(c, manifest["builtin_models"], heldout) for c in classes}
    else:
        found = {c: M.cad_refs(cad_root_path(manifest), c, heldout) for c in classes}
    for cls in classes:
        if not found[cls] and source == "shapenet":
            raise InputError(f"no model of {cls} in folder {synset_table()[cls]}",
                             path=_absolute(manifest["shapenet"]))
        if not found[cls]:
            raise InputError(f"heldout_cad {heldout} holds out every {source} model of {cls!r}",
                             hint="hold out fewer CAD indices")
    return {c: M.select(found[c], manifest["models_per_class"], manifest["seed"]) for c in classes}


def plan_run(manifest: dict, workdir: Path, work: Path) -> Run:
    classes = selected_classes(manifest)
    models = class_models(manifest, classes, work)
    annotations = viewpoints_file(manifest, workdir)
    stats = read_statistics(annotations, tuple(manifest["viewpoint_splits"])) if annotations else None
    distributions = class_distributions(classes, stats, density_settings(manifest))
    digest = ""
    bg_facts: dict[str, object] = {"folder": "procedural"}
    if manifest["backgrounds"]:
        index = index_backgrounds(str(_absolute(manifest["backgrounds"])))
        digest = index.digest
        bg_facts = {"images": len(index), "grey_left_out": index.grey}
    settings = recipe_settings(manifest, digest)
    views = tuple(read_views(_absolute(manifest["views"]))) if manifest["views"] else None
    shards = []
    for cls in classes:
        counts = images_per_model(manifest["per_class"], len(models[cls]))
        for ref, count in zip(models[cls], counts):
            if views is not None or count:
                shards.append(Shard(ref, count, distributions[cls], settings, views))
    facts = {"distributions": {c: distributions[c].facts() for c in classes}, "backgrounds": bg_facts,
             "views": "annotations" if annotations and not views else "views file" if views else "prior"}
    return Run(classes, models, shards, facts)


# --------------------------------------------------------------------------- the stage

def _report_skipped(entry, log, shown: list[str]) -> None:
    line = f"model {entry.model_id} ({entry.synset}): {entry.error}"
    shown.append(line)
    if len(shown) <= SHOWN_SKIPPED:
        log(f"warning: skipped {line}")
    elif len(shown) == SHOWN_SKIPPED + 1:
        log("warning: more models skipped: see skipped_models.txt in the output")


def run(manifest: dict, inputs) -> dict:
    if manifest["truncation"] not in ("kde", "none"):
        raise InputError(f"truncation must be kde or none, got {manifest['truncation']!r}")
    work = Path(inputs.scratch) / "work"
    work.mkdir(parents=True, exist_ok=True)
    plan = plan_run(manifest, inputs.workdir, work)
    store = ShardStore(work)
    done = store.open(len(plan.shards), sum(s.planned for s in plan.shards))
    todo = [s for s in plan.shards if (s.model.synset, s.model.model_id) not in done]
    if len(todo) < len(plan.shards):
        inputs.log(f"resuming: {len(plan.shards) - len(todo)} of {len(plan.shards)} models already rendered")
    shown: list[str] = []
    for result in inputs.runner.map(render_shard, todo, desc="synth renderforcnn", unit="model", batch_size=1):
        if result.error and manifest["strict"]:
            raise InputError(result.error, hint="run without --strict to skip the models that fail")
        entry = store.install(result)
        if entry.error:
            _report_skipped(entry, inputs.log, shown)
    return finish(manifest, inputs, plan, store, work)


def finish(manifest: dict, inputs, plan: Run, store: ShardStore, work: Path) -> dict:
    """Move the tree (and posepipe's ShapeNet folder) into the output; write synth.json."""
    out = Path(inputs.output)
    entries = read_done(work / DONE)
    store.move_into(out)
    if (work / BUILTIN_FOLDER).is_dir():
        shutil.move(str(work / BUILTIN_FOLDER), str(out / BUILTIN_FOLDER))
    by_class: dict[str, Counter] = {c: Counter() for c in plan.classes}
    cls_of = {synset_table()[c]: c for c in plan.classes}
    skipped = []
    for key in sorted(entries):
        e = entries[key]
        counts = by_class[cls_of[e.synset]]
        counts.update(images=e.images, empty_renders=e.empty, duplicate_views=e.duplicates,
                      scaled_backgrounds=e.scaled, models=int(not e.error), skipped_models=int(bool(e.error)))
        if e.error:
            skipped.append(f"{e.synset}/{e.model_id}: {e.error}\n")
    counts_out = {c: {k: by_class[c][k] for k in ("models", "images", "skipped_models", "empty_renders",
                                                      "duplicate_views", "scaled_backgrounds")} for c in plan.classes}
    info = {"generator": "posepipe synth renderforcnn", "manifest": manifest, "classes": counts_out,
            "skipped_models": sum(by_class[c]["skipped_models"] for c in plan.classes),
            "models": {c: [r.model_id for r in plan.models[c]] for c in plan.classes},
            "heldout_cad": manifest["heldout_cad"], "source": source_of(manifest), **plan.facts}
    write_file(out / "synth.json", (json.dumps(info, indent=1, sort_keys=True) + "\n").encode())
    if skipped:
        write_file(out / SKIPPED_FILE, "".join(skipped).encode())
    rows = [[c, counts_out[c]["models"], counts_out[c]["images"], counts_out[c]["skipped_models"]]
            for c in plan.classes]
    table = text_table(["class", "models", "images", "skipped"], rows, min_widths=[12, 6, 8, 7])
    total = sum(counts_out[c]["images"] for c in plan.classes)
    return {"summary": "\n".join(table), "attrs": {"images": total, "classes": plan.classes,
                                                   "skipped_models": info["skipped_models"]}}


def progress_line(scratch: Path) -> str | None:
    """``posepipe status``'s note on an interrupted run: how many images are rendered."""
    found = progress(Path(scratch) / "work")
    if found is None:
        return None
    done, total = found
    return f"{done:,} of {total:,} images rendered by an interrupted run; the same command goes on from there"


STAGE = Stage(
    name="synth-renderforcnn",
    version=2,
    run=run,
    output=output_dir,
    output_kind="dir",
    inputs=stage_inputs,
    upstream=("prepare-pascal3d",),
    progress=progress_line,
    options=(
        Option(("--out",), "out", "output folder (default data/renderforcnn in the work directory)", metavar="DIR"),
        Option(("--shapenet",), "shapenet", "render the models of a ShapeNetCore v1 or v2 folder (default: "
               "posepipe's own ShapeNet-layout folder of its procedural models)", metavar="ROOT"),
        Option(("--per-class",), "per_class", "rendered images per class, spread over its models (the paper's "
               "set: 200000)", parse=int, metavar="N"),
        Option(("--models-per-class",), "models_per_class", "a seeded sample of N models a class (0: all)",
               parse=int, metavar="N"),
        Option(("--classes",), "classes", "comma-separated classes (default all 12)", parse=parse_classes,
               metavar="LIST"),
        Option(("--seed",), "seed", "random seed: the same seed writes the same bytes", parse=int, metavar="S"),
        Option(("--views",), "views", "render every model at the views of FILE, one a line 'azimuth elevation "
               "theta distance', instead of drawing them", metavar="FILE"),
        Option(("--viewpoints",), "viewpoints", "annotations.h5 whose training objects' views and truncations "
               "the densities are estimated from (default the work directory's, when it exists; 'prior': the "
               "built-in prior)", metavar="FILE"),
        Option(("--truncation",), "truncation", "crop to the silhouette box stretched by truncations drawn from "
               "the annotations (kde) or to the box itself (none)", choices=("kde", "none")),
        Option(("--backgrounds",), "backgrounds", "cluttered backgrounds from a folder of JPEG/PNG images, e.g. "
               "SUN2012's JPEGImages (default: posepipe's procedural ones)", metavar="DIR"),
        Option(("--resolution-percentage",), "resolution_percentage", "render at PCT % of 1920 x 1080 (Render-for-CNN: "
               "50, 960 x 540)", parse=int, metavar="PCT"),
        Option(("--strict",), "strict", "stop at the first model that fails to load instead of skipping it",
               is_flag=True),
        Option(("--builtin",), "builtin", "without --shapenet / --cad-root: the built-in models as a ShapeNet "
               "folder (shapenet) or as untextured meshes (procedural)", choices=("shapenet", "procedural")),
        Option(("--cad-root",), "cad_root", "render the Pascal3D+ CAD models of ROOT/CAD/{cls}.mat (or "
               "CAD/{cls}/NN.off, meshes/{cls}NN.json)", metavar="ROOT"),
        Option(("--heldout-cad",), "heldout_cad", "comma-separated 1-based CAD indices of the built-in or CAD "
               "models never rendered", parse=parse_int_list, metavar="LIST"),
    ),
    checks={
        "per_class": Check(min=1, max=10000000),
        "classes": Check(types=(list,), choices=tuple(synset_table())),
        "models_per_class": Check(min=0),
        "builtin": Check(choices=("shapenet", "procedural")),
        "builtin_models": Check(min=1, max=1000),
        "heldout_cad": Check(types=(list,), min=1),
        "viewpoint_splits": Check(types=(list,), choices=("train", "val", "test")),
        "bandwidth": Check(types=(str, float)),
        "outlier_ratio": Check(min=0.0, max=1.0),
        "min_objects": Check(min=2),
        "prior_distance": Check(types=(list,), min=0.01, max=1000.0),
        "truncation": Check(choices=("kde", "none")),
        "cluttered_ratio": Check(min=0.0, max=1.0),
        "resolution_percentage": Check(min=1, max=100),
        "jpeg_quality": Check(min=10, max=100),
        "max_faces": Check(min=1),
        "supersample": Check(min=1, max=8),
    },
    examples="""  posepipe synth renderforcnn                      # 12 classes x 500 images from the built-in models
  posepipe synth renderforcnn --shapenet ~/ShapeNetCore.v1 --backgrounds ~/SUN2012/JPEGImages --per-class 200000
  posepipe synth renderforcnn --views views.txt --classes chair --models-per-class 10
  posepipe synth renderforcnn --cad-root ../shared/pascal3d       # render the Pascal3D+ CAD models
""",
)
