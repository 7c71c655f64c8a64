"""``posepipe jitter``: 3D pose jittering through CAD-point homographies -> ``jitter.h5``.

Reference (inputs, outputs and every stored field): ``docs/jitter.md``, section
"Reference: `posepipe jitter`".

Convention: angles in degrees (Pascal3D+ azimuth, elevation, theta); ``rotation`` camera,
    ``rotation_paper`` paper; ``rotvec*`` axis-angle; ``quat*`` canonical, quaternion order
    (all posepipe.geometry); homographies map 0-based source pixels to 0-based patch pixels.
"""

from __future__ import annotations

import json
from array import array
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from posepipe.core.errors import InputError
from posepipe.core.stage import Check, Option, Stage
from posepipe.io import contracts as C
from posepipe.io.h5 import recorded_root
from posepipe.io.handover import INLINE, handover_for
from posepipe.io.image_stacks import CODECS
from posepipe.jitter.grid import check_axis, grid_offsets, parse_grid
from posepipe.jitter.homographies import SKIP_REASONS, VISIBLE_MODES, Guard
from posepipe.jitter.preview import preview_grid
from posepipe.jitter.selection import Paired, select_crops
from posepipe.jitter.validate import format_table, summarise, validate_item, validation_attrs, validation_jobs
from posepipe.jitter.worker import JitterParams, jitter_item
from posepipe.jitter.writer import JitterWriter
from posepipe.pascal3d.layout import carried_attrs

OUTPUT = C.JITTER


def inputs(manifest: dict, workdir: Path) -> dict[str, Path]:
    return {"annotations": Path(workdir) / C.ANNOTATIONS, "crops": Path(workdir) / C.CROPS}


def images_root(manifest: dict, workdir: Path) -> Path | None:
    """The dataset root recorded in ``annotations.h5``: where materialised patches (and, for a
    lazy ``jitter.h5``, training) read the photos; None without annotations."""
    annotations = inputs(manifest, workdir)["annotations"]
    if not annotations.is_file():
        return None
    try:
        return recorded_root(annotations, must_exist=False)
    except OSError:
        return None


def parse_azimuth(text: str) -> list[float]:
    return check_axis("azimuth", parse_grid(text))


def parse_elevation(text: str) -> list[float]:
    return check_axis("elevation", parse_grid(text))


def parse_theta(text: str) -> list[float]:
    return check_axis("theta", parse_grid(text))


def parse_splits(text: str) -> list[str]:
    return [s.strip() for s in str(text).split(",") if s.strip()]


def params_of(manifest: dict, annotations: Path, materialize: bool | None = None, jobs: int = 1) -> JitterParams:
    """The work items' shared settings from the manifest (grids checked here, before any work)."""
    grid = manifest["grid"]
    offsets = grid_offsets(grid["azimuth"], grid["elevation"], grid["theta"])
    guard = Guard(**{k: float(v) for k, v in manifest["guard"].items()})
    return JitterParams(annotations=str(Path(annotations).absolute()), offsets=offsets, flip=bool(manifest["flip"]),
                        size=int(manifest["size"]), visible=manifest["visible"],
                        nearest_fraction=float(manifest["nearest_fraction"]), guard=guard,
                        materialize=bool(manifest["materialize"] if materialize is None else materialize),
                        codec=manifest["codec"], single_thread=jobs > 1)


def _skipped_text(skipped: dict[str, int], without_viewpoint: int) -> str:
    parts = [f"{n} samples: {SKIP_REASONS[r]}" for r, n in sorted(skipped.items()) if n]
    if without_viewpoint:
        parts.append(f"{without_viewpoint} crops without a 3D viewpoint")
    return "; ".join(parts) if parts else "none"


def _root_attrs(manifest: dict, params: JitterParams, samples: int, objects: int, skipped: dict[str, int],
                without_viewpoint: int) -> dict:
    grid = manifest["grid"]
    return {"size": params.size, "grid_azimuth": np.array(grid["azimuth"], dtype=np.float64),
            "grid_elevation": np.array(grid["elevation"], dtype=np.float64),
            "grid_theta": np.array(grid["theta"], dtype=np.float64), "flip": params.flip,
            "visible": params.visible, "materialized": params.materialize, "compression": params.codec,
            "samples": samples, "objects": objects,
            "skipped": json.dumps({r: skipped.get(r, 0) for r in SKIP_REASONS}, sort_keys=True),
            "skipped_without_viewpoint": without_viewpoint}


def run(manifest: dict, inputs) -> dict:
    jobs = getattr(inputs.runner, "jobs", 1)
    params = params_of(manifest, inputs.paths["annotations"], jobs=jobs)
    selection = select_crops(inputs.paths["crops"], inputs.paths["annotations"], splits=manifest["splits"],
                             need_images=params.materialize)
    items = selection.items
    if not items:
        raise InputError(f"none of the {selection.without_viewpoint} selected crops has a 3D viewpoint",
                         path=inputs.paths["crops"], hint="jitter needs objects with a fine viewpoint and CAD model")
    per_object = len(params.offsets) * (2 if params.flip else 1)
    inputs.log(f"jitter: {len(items)} crops x {per_object} samples"
               + (" (materialised)" if params.materialize else " (lazy: homographies only)"))
    skipped: dict[str, int] = {}
    jittered = array("q")  # the positions of the items with at least one sample, for the validation
    # in worker processes, materialised or not: threads of this process (the warps and LZ4
    # release the GIL) were slower at 48, 112 and 224 px on an idle machine (docs/jitter.md)
    handing = handover_for(inputs.output, inputs.runner) if params.materialize else nullcontext(INLINE)
    with JitterWriter.create(inputs.output, params.size, params.materialize, params.codec) as writer, \
            handing as handover:
        work = replace(params, handover=handover)  # patches from worker processes: in shard files
        results = inputs.runner.map(jitter_item, Paired(work, items), desc="jitter", unit="object")
        try:
            for k, result in enumerate(results):
                writer.add(result)
                for reason, n in result.samples.skipped.items():
                    skipped[reason] = skipped.get(reason, 0) + n
                if len(result):
                    jittered.append(k)
        finally:  # a failed write stops the workers before their shard folder goes
            results.close()
        writer.flush()
        if writer.count == 0:
            raise InputError(f"no sample could be made ({_skipped_text(skipped, selection.without_viewpoint)})",
                             path=inputs.paths["crops"], hint="see docs/jitter.md: guards and visible points")
        writer.set_attrs(_root_attrs(manifest, params, writer.count, len(jittered), skipped,
                                     selection.without_viewpoint))
        with C.open_input(inputs.paths["crops"], "crops") as crops:
            carried = carried_attrs(crops.attrs)
        if carried:  # the data set's name and class list travel on (Pascal3D+'s files name none)
            writer.set_attrs(carried)
        lines = [f"{writer.count} samples of {len(jittered)} objects ({per_object} an object, "
                 f"{'materialised' if params.materialize else 'lazy'}, {params.size} px); skipped: "
                 f"{_skipped_text(skipped, selection.without_viewpoint)}"]
        if manifest["validate"]:
            summary = validate(manifest["validation"], params, items.pick(jittered), inputs.runner)
            writer.set_attrs(validation_attrs(summary))
            lines.append(format_table(summary, params.size))
    return {"summary": "\n".join(lines)}


def validate(settings: dict, params: JitterParams, items: list, runner) -> dict:
    """Validation figures of a seeded choice of jittered objects (the ``[validation]`` table)."""
    checks = []
    jobs = validation_jobs(params, items, settings["seed"], settings["objects"], settings["keypoint_tolerance"])
    for result in runner.map(validate_item, jobs, desc="validate", unit="object"):
        checks += result
    return summarise(checks)


def preview(value, manifest: dict, workdir, log=print) -> Path:
    """Write ``previews/jitter-object<OBJECT>.png``: the jittered samples of one object."""
    workdir = Path(workdir)
    try:
        obj = int(str(value).strip())
    except ValueError:
        raise InputError(f"--preview needs an object number (a row of annotations.h5), got {value!r}") from None
    paths = inputs(manifest, workdir)
    with C.open_input(paths["crops"], "crops", require=("object",)) as fh:
        objects = np.asarray(fh["object"][()])
        rows = np.flatnonzero(objects == obj)
        if len(rows) == 0:
            raise InputError(f"no crop of object {obj} in crops.h5", path=paths["crops"],
                             hint=f"objects with crops: {_some(np.unique(objects))}")
        crop_image = fh["images"][int(rows[0])] if "images" in fh else None
    selection = select_crops(paths["crops"], paths["annotations"], crop_rows=rows[:1], need_images=True)
    if not selection.items:
        raise InputError(f"object {obj} has no 3D viewpoint, so it cannot be jittered", path=paths["annotations"])
    params = params_of(manifest, paths["annotations"], materialize=True)
    result = jitter_item((params, selection.items[0]), encode=False)
    grid = preview_grid(result, crop_image, params.offsets, params.flip, tile=min(params.size, 128))
    out = workdir / "previews" / f"jitter-object{obj}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
        raise InputError("cannot write the preview", path=out)
    log(f"preview of object {obj}: {len(result)} samples")
    return out


def _some(values, limit: int = 8) -> str:
    values = [int(v) for v in values]
    text = ", ".join(map(str, values[:limit]))
    return text + (", ..." if len(values) > limit else "") if values else "none"


STAGE = Stage(
    name="jitter",
    version=3,
    run=run,
    output=OUTPUT,
    inputs=inputs,
    upstream=("prepare-pascal3d", "crop"),
    dataset_root=images_root,
    options=(
        Option(("--az",), "grid.azimuth", "Azimuth offsets in degrees: a list -1,0,1 or a range A..B[:STEP].",
               parse=parse_azimuth, metavar="LIST"),
        Option(("--el",), "grid.elevation", "Elevation offsets in degrees (same syntax).", parse=parse_elevation,
               metavar="LIST"),
        Option(("--ct",), "grid.theta", "Camera-tilt offsets in degrees (same syntax), e.g. -4..4:2.",
               parse=parse_theta, metavar="LIST"),
        Option(("--flip/--no-flip",), "flip", "Also emit the mirrored version of every sample."),
        Option(("--materialize",), "materialize", "Also store the patches (not only their homographies).",
               is_flag=True),
        Option(("--codec",), "codec", "Lossless codec of materialised patches: lz4 (default), zstd, gzip or none.",
               choices=CODECS),
        Option(("--validate",), "validate", "Measure keypoint error and silhouette IoU against true re-renders.",
               is_flag=True),
        Option(("--visible",), "visible", "Visible CAD points: rendered (depth test) or nearest (the paper's 25 %).",
               choices=VISIBLE_MODES),
        Option(("--size",), "size", "Patch side in pixels.", parse=int, metavar="PIXELS"),
        Option(("--splits",), "splits", "Comma list of crops.h5 splits to jitter (default train).",
               parse=parse_splits, metavar="LIST"),
        Option(("--preview",), "preview", "Write a PNG grid of one object's samples (a row of annotations.h5) "
               "instead of running the stage.", action=preview, metavar="OBJECT"),
    ),
    checks={
        "grid.azimuth": Check(min=-45.0, max=45.0),
        "grid.elevation": Check(min=-45.0, max=45.0),
        "grid.theta": Check(min=-180.0, max=180.0),
        "size": Check(min=8, max=4096),
        "visible": Check(choices=VISIBLE_MODES),
        "nearest_fraction": Check(min=0.001, max=1.0),
        "codec": Check(choices=CODECS),
        "guard.paper_factor": Check(min=1.0),
        "guard.min_conditioning": Check(min=0.0, max=1.0),
        "guard.max_area_change": Check(min=1.0),
        "validation.objects": Check(min=1),
        "validation.keypoint_tolerance": Check(min=0.0, max=0.5),
    },
    examples="""\
posepipe jitter                         # the paper's grid, 90 lazy samples an object
posepipe jitter --materialize           # also store the patches
posepipe jitter --az -2..2 --el -1,0,1 --ct -4..4:2 --no-flip
posepipe jitter --validate              # keypoint error and silhouette IoU against re-renders
posepipe jitter --preview 12            # PNG grid of object 12's samples
""",
)
