"""``posepipe synth objectnet3d``: a synthetic data set in the exact ObjectNet3D release layout.

Reference (inputs, outputs and every quirk written): ``docs/prepare.md``, section "ObjectNet3D",
and :mod:`posepipe.synth.objectnet3d`.

Convention: angles in degrees; Pascal3D+'s camera with viewport 2000; pixels 1-based in records.
"""

from __future__ import annotations

import json
from pathlib import Path

from posepipe.core.errors import InputError, did_you_mean
from posepipe.core.stage import Check, Option, Stage
from posepipe.objectnet3d.detections import toolbox_detection_files
from posepipe.synth.objectnet3d import (
    DETECTIONS,
    STAND_INS,
    ImageItem,
    Objectnet3dSettings,
    cad_files,
    class_models,
    detection_rows,
    drawable,
    image_name,
    list_files,
    make_image,
    summary_lines,
    write_all,
)

DEFAULT_OUT = "data/objectnet3d"
DEFAULT_CLASSES = ("bottle", "can", "car", "chair", "cup")  # two of them ObjectNet3D's own (stand-in shapes)
FRACTIONS = ("val_fraction", "test_fraction", "v73_fraction", "tool_fraction", "signed_azimuth_fraction",
             "no_viewpoint_fraction", "zero_distance_fraction", "empty_viewport_fraction", "shapenet_fraction")


def output_dir(manifest: dict) -> str:
    return manifest["out"] or DEFAULT_OUT


def parse_classes(text: str) -> list[str]:
    return [] if text.strip().lower() in ("", "default") else [c.strip() for c in text.split(",") if c.strip()]


def selected_classes(manifest: dict) -> tuple[str, ...]:
    """The manifest's classes (sorted, as the release's classes.txt), each one the synth can draw."""
    classes = sorted(set(manifest["classes"] or DEFAULT_CLASSES))
    for cls in classes:
        if not drawable(cls):
            from posepipe.pascal3d.layout import CLASSES

            known = sorted(set(CLASSES) | set(STAND_INS))
            raise InputError(f"cannot draw class {cls!r}",
                             hint=did_you_mean(cls, known, f"drawable: {', '.join(known)}"))
    return tuple(classes)


def settings_of(manifest: dict) -> Objectnet3dSettings:
    if manifest["image_min"] > manifest["image_max"]:
        raise InputError(f"image_min {manifest['image_min']} is larger than image_max {manifest['image_max']}")
    if manifest["val_fraction"] + manifest["test_fraction"] > 1.0:
        raise InputError("val_fraction + test_fraction is more than 1")
    keys = ("seed", "models_per_class", "image_min", "image_max", "max_objects", "jpeg_quality") + FRACTIONS
    return Objectnet3dSettings(classes=selected_classes(manifest), **{k: manifest[k] for k in keys})


def run(manifest: dict, inputs) -> dict:
    settings = settings_of(manifest)
    out = Path(inputs.output)
    for i, cls in enumerate(settings.classes):
        # every other class's CAD .mat as v7.3 when v7.3 files are asked for
        write_all(out, cad_files(cls, list(class_models(cls, settings.models_per_class)),
                                 v73=settings.v73_fraction > 0 and i % 2 == 1))
    items = [ImageItem(i, image_name(i), settings) for i in range(manifest["images"])]
    made = []
    for image in inputs.runner.map(make_image, items, desc="synth objectnet3d", unit="image"):
        write_all(out, image.files)
        made.append(image)
    write_all(out, list_files(settings.classes, made))
    detected = detection_rows(settings.classes, made, settings.seed)
    write_all(out, {f"{DETECTIONS}/{name}": data for name, data in toolbox_detection_files(detected).items()})
    info = {"generator": "posepipe synth objectnet3d", "manifest": manifest, "classes": list(settings.classes),
            "stand_ins": {c: STAND_INS[c] for c in settings.classes if c in STAND_INS}}
    write_all(out, {"synth.json": (json.dumps(info, indent=1, sort_keys=True) + "\n").encode()})
    return {"summary": "\n".join(summary_lines(settings.classes, made)),
            "attrs": {"images": len(made), "classes": list(settings.classes)}}


STAGE = Stage(
    name="synth-objectnet3d",
    version=1,
    run=run,
    output=output_dir,
    output_kind="dir",
    inputs=lambda manifest, workdir: {},
    options=(
        Option(("--out",), "out", "output folder (default data/objectnet3d in the work directory)", metavar="DIR"),
        Option(("--images",), "images", "number of images", parse=int, metavar="N"),
        Option(("--classes",), "classes", f"comma-separated classes (default {','.join(DEFAULT_CLASSES)})",
               parse=parse_classes, metavar="LIST"),
        Option(("--seed",), "seed", "random seed: the same seed writes the same bytes", parse=int, metavar="S"),
    ),
    checks={
        "images": Check(min=1, max=1000000),
        "classes": Check(types=(list,)),
        "models_per_class": Check(min=1, max=64),
        "max_objects": Check(min=1, max=6),
        "image_min": Check(min=64, max=4000),
        "image_max": Check(min=64, max=4000),
        "jpeg_quality": Check(min=10, max=100),
        **{k: Check(min=0.0, max=1.0) for k in FRACTIONS},
    },
    examples="""  posepipe synth objectnet3d                        # 60 images of 5 classes into data/objectnet3d
  posepipe synth objectnet3d --images 200 --classes bottle,cup,chair --seed 1
""",
)
