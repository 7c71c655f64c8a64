"""Facts of the PASCAL3D+ release 1.1 and Render-for-CNN layouts shared by the stages.

Paths are relative to a release root. See ``../shared/pascal3d/README.md`` for the source.
"""

from __future__ import annotations

CLASSES: tuple[str, ...] = ("aeroplane", "bicycle", "boat", "bottle", "bus", "car", "chair", "diningtable",
                            "motorbike", "sofa", "train", "tvmonitor")

# ShapeNet synsets used by Render-for-CNN folder and file names.
SYNSETS: dict[str, str] = {
    "aeroplane": "02691156", "bicycle": "02834778", "boat": "02858304", "bottle": "02876657",
    "bus": "02924116", "car": "02958343", "chair": "03001627", "diningtable": "04379243",
    "motorbike": "03790512", "sofa": "04256520", "train": "04468005", "tvmonitor": "03211117",
}
CLASS_OF_SYNSET: dict[str, str] = {v: k for k, v in SYNSETS.items()}

# Short names used by the paper's tables (column order of ../shared/paper/pascal3d_results.csv).
SHORT_NAMES: dict[str, str] = {
    "aeroplane": "aero", "bicycle": "bike", "boat": "boat", "bottle": "bottle", "bus": "bus", "car": "car",
    "chair": "chair", "diningtable": "dtable", "motorbike": "mbike", "sofa": "sofa", "train": "train",
    "tvmonitor": "tv",
}

VOC_MAIN = "PASCAL/VOCdevkit/VOC2012/ImageSets/Main"
RENDERFORCNN_DIR = "syn_images_cropped_bkg_overlaid"


def annotation_dir(cls: str, source: str) -> str:
    """``Annotations/{cls}_{imagenet|pascal}``."""
    return f"Annotations/{cls}_{source}"


def image_dir(cls: str, source: str) -> str:
    return f"Images/{cls}_{source}"


def image_extension(source: str) -> str:
    """ImageNet images are ``.JPEG``, Pascal images ``.jpg``."""
    return ".JPEG" if source == "imagenet" else ".jpg"


def check_class(name: str) -> str:
    from posepipe.core.errors import InputError, did_you_mean

    if name not in CLASSES:
        raise InputError(f"unknown class {name!r}", hint=did_you_mean(name, CLASSES, f"classes: {', '.join(CLASSES)}"))
    return name


# --------------------------------------------------------------------------- the class list of a prepared file

DATASET_CLASSES_ATTR = "dataset_classes"  # root attr (JSON list): the data set's whole class list, in its order


def dataset_classes(attrs) -> tuple[str, ...]:
    """The whole class list of the data set a prepared file comes from, in the data set's order.

    ``attrs``: the file's root attributes (``fh.attrs``). ``prepare objectnet3d`` writes the
    JSON attr ``dataset_classes`` into ``annotations.h5`` and ``crop`` / ``jitter`` carry it on
    into ``crops.h5`` / ``jitter.h5``; a file without it (``prepare pascal3d``'s, ``rendered.h5``)
    holds Pascal3D+'s :data:`CLASSES`. The position of a class in this list numbers it (the
    dictionary's seeds), so it is the data set's list, not only the classes a file holds."""
    import json

    value = attrs.get(DATASET_CLASSES_ATTR)
    if value is None:
        return CLASSES
    return tuple(json.loads(value.decode() if isinstance(value, bytes) else value))


def class_order(classes, order=()) -> list[str]:
    """The distinct ``classes`` in the data set's order: those of ``order`` (a
    :func:`dataset_classes` list) as it lists them, the rest alphabetically (both releases list
    their classes alphabetically, so Pascal3D+'s order is :data:`CLASSES`' order)."""
    present = set(classes)
    ordered = [c for c in order if c in present]
    return ordered + sorted(present - set(ordered))


def short_name(cls: str) -> str:
    """The paper's short column name of a Pascal3D+ class (:data:`SHORT_NAMES`), else the class name."""
    return SHORT_NAMES.get(cls, cls)


def check_classes(names, known, path=None) -> list[str]:
    """``names``, each one of ``known`` (a :func:`dataset_classes` list), or the one-line
    :class:`InputError` naming ``path`` (the file whose class list it is)."""
    from posepipe.core.errors import InputError, did_you_mean

    for name in names:
        if name not in known:
            raise InputError(f"unknown class {name!r}", path=path,
                             hint=did_you_mean(name, known, f"{len(known)} classes: {', '.join(known[:20])}"
                                               + (", ..." if len(known) > 20 else "")))
    return list(names)


DATASET_ATTR = "dataset"  # root attr: the data set's name (``objectnet3d``); none in Pascal3D+'s files
PASCAL3D = "pascal3d"


def dataset_name(attrs) -> str:
    """The data set a prepared file comes from: its ``dataset`` attr, else ``pascal3d``."""
    value = attrs.get(DATASET_ATTR, PASCAL3D)
    return value.decode() if isinstance(value, bytes) else str(value)


def carried_attrs(attrs) -> dict[str, str]:
    """The root attributes that name the data set (``dataset``, ``dataset_classes``) for a file
    made from one with ``attrs`` to carry on; none for Pascal3D+'s files (their bytes unchanged)."""
    return {key: (attrs[key].decode() if isinstance(attrs[key], bytes) else str(attrs[key]))
            for key in (DATASET_ATTR, DATASET_CLASSES_ATTR) if key in attrs}


def common_dataset_classes(lists) -> tuple[str, ...]:
    """The class list of several files of one work directory (each a :func:`dataset_classes`):
    the first that is a data set's own, else Pascal3D+'s (``rendered.h5`` names none, so the
    real data's list decides)."""
    return next((tuple(c) for c in lists if tuple(c) != CLASSES), CLASSES)
