"""``posepipe crop``: cut the ground-truth box of every selected object into ``crops.h5``.

Reference (inputs, outputs and every stored field): ``docs/prepare.md``, section
"Reference: `posepipe crop`".

Convention: units, axis-angle, quaternion order, column vectors (posepipe.geometry); rotations
    object to camera.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from posepipe.core.stage import Check, Option, Stage
from posepipe.core.tables import text_table
from posepipe.io import contracts as C
from posepipe.io.h5 import recorded_root, stored_root
from posepipe.io.image_stacks import CODECS
from posepipe.names import CROP_MODES as MODES
from posepipe.pascal3d.crops import (
    CropSelection,
    CropSettings,
    cut_crops,
    fill_focal,
    read_crop_objects,
)
from posepipe.pascal3d.layout import class_order

SPLIT_CHOICES = ("train", "val", "test", "none")


def _annotations_path(workdir: Path) -> Path:
    return (Path(workdir) / C.ANNOTATIONS).absolute()


def dataset_root(manifest: dict, workdir: Path) -> Path:
    """``root`` of the manifest; when empty, the ``root`` attr of ``annotations.h5`` (relative to
    the work directory when it lies inside it; an :class:`InputError` naming it when it is gone),
    else the synth default ``WORKDIR/data/pascal3d``."""
    if manifest["root"]:
        return Path(manifest["root"]).absolute()
    annotations = _annotations_path(workdir)
    if annotations.is_file():
        try:
            root = recorded_root(annotations)  # InputError when that folder is gone
        except OSError:
            root = None  # a damaged file is reported by run()
        if root is not None:
            return root
    return (Path(workdir) / "data" / "pascal3d").absolute()


def _inputs(manifest: dict, workdir: Path) -> dict[str, Path]:
    return {"annotations": _annotations_path(workdir), "images": dataset_root(manifest, workdir) / "Images"}


# --------------------------------------------------------------------------- typed configuration

def selection(manifest: dict) -> CropSelection:
    select = manifest["select"]
    return CropSelection(require_viewpoint=bool(select["require_viewpoint"]),
                         require_angles=bool(select["require_angles"]),
                         include_truncated=bool(select["include_truncated"]),
                         include_occluded=bool(select["include_occluded"]),
                         include_difficult=bool(select["include_difficult"]),
                         splits=tuple(select["splits"]), classes=tuple(select["classes"]))


def settings(manifest: dict) -> CropSettings:
    return CropSettings(size=int(manifest["size"]), mode=manifest["mode"], border=manifest["border"],
                        fill=int(manifest["fill"]), codec=manifest["codec"])


# --------------------------------------------------------------------------- stage

def _summary(objects, n_images: int, crop: CropSettings) -> str:
    counts = Counter(zip(objects.classes, objects.splits))
    class_list = class_order(objects.classes, objects.dataset_classes)
    split_list = [s for s in ("train", "val", "test", "") if any(s == k[1] for k in counts)]
    lines = [f"{len(objects)} crops of {n_images} images, {crop.size} x {crop.size}, mode {crop.mode}", ""]
    lines += text_table(["class"] + [s or "none" for s in split_list],
                        [[c] + [counts[(c, s)] for s in split_list] for c in class_list],
                        min_widths=[0] + [7] * len(split_list))
    return "\n".join(lines)


def run(manifest: dict, inputs) -> dict:
    annotations = inputs.paths["annotations"]
    root = dataset_root(manifest, inputs.workdir)
    crop = settings(manifest)
    objects = read_crop_objects(annotations, selection(manifest), clip_boxes=bool(manifest["clip_boxes"]))
    if crop.mode == "perspective":
        fill_focal(objects, manifest["focal_pixels"])
    attrs = {"annotations": stored_root(annotations, inputs.workdir), "root": stored_root(root, inputs.workdir)}
    attrs |= objects.carried  # the data set's name and class list travel on (Pascal3D+'s files name none)
    images = cut_crops(objects, root, crop, inputs.runner, inputs.output, attrs)
    return {"summary": _summary(objects, images, crop),
            "attrs": {"crops": len(objects), "size": crop.size, "mode": crop.mode}}


def _comma_list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


STAGE = Stage(
    name="crop",
    version=2,
    run=run,
    output=C.CROPS,
    inputs=_inputs,
    upstream=("prepare-pascal3d",),
    dataset_root=dataset_root,
    options=(
        Option(("--size",), "size", "Crop side in pixels (default 224).", metavar="PIXELS"),
        Option(("--mode",), "mode", "stretch (the paper: box scaled per axis), pad (aspect ratio kept) or "
               "perspective (camera turned toward the box, label turned with it).", choices=MODES),
        Option(("--codec",), "codec", "Lossless codec of the stored images: none (default: written in place "
               "by the workers), lz4, zstd or gzip.",
               choices=CODECS),
        Option(("--root",), "root", "Dataset folder (default: the root recorded in annotations.h5).",
               metavar="DIR"),
        Option(("--splits",), "select.splits", "Comma-separated splits to crop (train,val,test,none).",
               parse=_comma_list, metavar="LIST"),
        Option(("--classes",), "select.classes", "Comma-separated classes to crop (default: all).",
               parse=_comma_list, metavar="LIST"),
    ),
    checks={
        "size": Check(min=8, max=4096),
        "mode": Check(choices=MODES),
        "border": Check(choices=("constant", "replicate")),
        "fill": Check(min=0, max=255),
        "codec": Check(choices=CODECS),
        "focal_pixels": Check(min=1e-6),
        "select.splits": Check(types=(list,), choices=SPLIT_CHOICES),
        "select.classes": Check(types=(list,)),  # checked against annotations.h5's class list
    },
    examples="""
posepipe crop                                  # 224 x 224 stretched boxes, the paper's selection
posepipe crop --size 112 --mode pad
posepipe crop --mode perspective --splits test
""",
)
