"""The named test sets of ``posepipe evaluate --test-set NAME``: which objects of ``annotations.h5`` are scored.

Later papers do not share one "Pascal3D+ test set"; each :class:`TestSet` names one of them:
the image list it is drawn from (a source of the prepare protocol, ``pascal:val`` = Pascal VOC
2012 val, ``imagenet:val`` = ImageNet val), the flags that leave objects out, and further
conditions (keypoints, elevation). Every named set needs a fine 3D viewpoint (``has_viewpoint``:
``distance != 0``): an object with coarse angles only is never scored. ``all-crops`` is no
filter: every crop of the split, whatever the crop stage selected.

Definitions, the tools they follow and the counts on the real release: ``docs/evaluate.md``,
section "Test sets".

Convention: elevations in degrees as the records store them (``posecontrast`` leaves out an
    elevation of exactly 90, as PoseContrast's data loader does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posepipe.core.errors import InputError
from posepipe.io import contracts as C
from posepipe.pascal3d.layout import class_order

FLAGS = ("truncated", "occluded", "difficult")


@dataclass(frozen=True)
class TestSet:
    """One named test set: drawn from the images of ``source`` (a prepare-protocol source, ""
    for every crop of the split), objects with a fine viewpoint whose flags in ``exclude`` are
    false, with keypoints when ``keypoints``, and an elevation other than ``not_elevation``
    (None: any)."""

    __test__ = False  # not a pytest test class

    name: str
    definition: str  # one line, for metrics.json and the tables
    source: str = ""
    exclude: tuple[str, ...] = ()
    keypoints: bool = False
    not_elevation: float | None = None
    dataset: str = ""  # "" for Pascal3D+'s sets, else the data set annotations.h5 must record (objectnet3d)
    protocol_list: str = ""  # the data set's sets: the list file the split must be drawn from

    @property
    def is_filter(self) -> bool:
        """False for ``all-crops`` (every crop of the split), True for the named sets."""
        return bool(self.source)

    @property
    def kind(self) -> str:
        """``pascal`` or ``imagenet``: the annotations' ``source`` of its objects."""
        return self.source.split(":")[0]


DEFAULT = "voc12val-easy"
OBJECTNET3D_DEFAULT = "objectnet3d-val"  # the default on an ObjectNet3D work directory
TEST_SETS = {t.name: t for t in (
    TestSet("voc12val-easy", "Pascal VOC 2012 val, neither truncated, occluded nor difficult (the paper's, "
            "Tulsiani & Malik's, Render-for-CNN's)", "pascal:val", FLAGS),
    TestSet("voc12val-easy-with-difficult", "Pascal VOC 2012 val, neither truncated nor occluded, difficult "
            "objects kept (the selection of the paper's released code)", "pascal:val", ("truncated", "occluded")),
    TestSet("voc12val-all", "Pascal VOC 2012 val, every object with a fine viewpoint (truncated, occluded and "
            "difficult ones too)", "pascal:val"),
    TestSet("imagenet-val", "ImageNet val of Pascal3D+, neither truncated, occluded nor difficult (matrix-Fisher's "
            "test images)", "imagenet:val", FLAGS),
    TestSet("posecontrast", "Pascal VOC 2012 val, neither truncated, occluded nor difficult, with keypoints, "
            "elevation not 90 (PoseContrast's)", "pascal:val", FLAGS, keypoints=True, not_elevation=90.0),
    TestSet(OBJECTNET3D_DEFAULT, "ObjectNet3D val (Image_sets/val.txt), every object with a 3D viewpoint, "
            "truncated, occluded and difficult ones too (the toolbox's evaluation reads no flag)",
            "imagenet:val", dataset="objectnet3d", protocol_list="Image_sets/val.txt"),
    TestSet("all-crops", "every crop of the split in crops.h5, as the crop stage selected them (no test-set "
            "filter)"),
)}
NAMES = tuple(TEST_SETS)


def named(name: str) -> TestSet:
    """The test set ``name``; an :class:`InputError` listing the names for an unknown one."""
    try:
        return TEST_SETS[name]
    except KeyError:
        raise InputError(f"unknown test set {name!r}", hint=f"one of {', '.join(NAMES)}") from None


def _check_protocol(spec: TestSet, split: str, protocol: dict | None) -> None:
    """That split ``split`` of the prepare protocol holds the images of ``spec.source`` and no
    other list of that kind (annotations.h5 tells its objects' lists apart by their source kind)."""
    if protocol is None:
        raise InputError("annotations.h5 has no attribute 'splits' (the protocol that made its splits), so the "
                         f"images of test set {spec.name} ({spec.source}) cannot be found",
                         hint=C.rerun_hint("annotations"))
    sources = [str(s).strip() for s in protocol.get(split, [])]
    held = f"{split} = {', '.join(sources)}" if sources else f"the protocol has no split {split!r}"
    if spec.source not in sources:
        holder = [s for s, lists in sorted(protocol.items()) if spec.source in [str(v).strip() for v in lists]]
        hint = (f"evaluate --split {holder[0]}" if holder and len(protocol[holder[0]]) == 1 else
                "prepare with a protocol whose test split is that list alone")
        if spec.source == "imagenet:val" and holder:
            hint = (f"under this protocol the ImageNet val images are in split {holder[0]!r} (the paper trains on "
                    "them): prepare with splits.train = [\"imagenet:train\"] and splits.test = [\"imagenet:val\"]")
        elif split != "test" or not holder:
            hint += f", or --test-set all-crops for every crop of split {split!r}"
        raise InputError(f"test set {spec.name} is drawn from {spec.source}, which split {split!r} does not hold "
                         f"({held})", hint=hint)
    mixed = [s for s in sources if s != spec.source and s.split(":")[0] == spec.kind]
    if mixed:
        raise InputError(f"split {split!r} holds {spec.source} together with {', '.join(mixed)} ({held}): "
                         f"annotations.h5 cannot tell the objects of test set {spec.name} apart",
                         hint=f"prepare with a protocol whose split {split!r} holds {spec.source} alone")


def select(spec: TestSet, objects: dict, split: str) -> np.ndarray:
    """Rows of ``annotations.h5`` ``objects`` (:func:`posepipe.evaluation.sources.read_objects`)
    in test set ``spec`` on ``split``, ascending. Raises :class:`InputError` (one line) when the
    split does not hold the set's images or a column it needs is missing."""
    if not spec.is_filter:
        raise ValueError("all-crops selects crops, not annotation rows")
    dataset = (objects.get("dataset") or {}).get("dataset")
    if spec.dataset:
        return _select_listed(spec, objects, split, dataset)
    if dataset is not None:  # the named sets are drawn from Pascal3D+'s lists
        raise InputError(f"test set {spec.name} is one of Pascal3D+'s; annotations.h5 holds {dataset}",
                         hint=f"--test-set all-crops scores every crop of split {split!r} (prepare {dataset} puts "
                              "its evaluation list there)")
    _check_protocol(spec, split, objects.get("protocol"))
    if "source" not in objects:
        raise InputError("annotations.h5 objects lack 'source' (imagenet or pascal)",
                         hint=C.rerun_hint("annotations"))
    keep = (objects["split"] == split) & (objects["source"] == spec.kind) & objects["has_viewpoint"]
    for flag in spec.exclude:
        keep &= ~objects[flag]
    if spec.keypoints:
        if "has_keypoints" not in objects:
            raise InputError(f"annotations.h5 objects lack 'has_keypoints', which test set {spec.name} selects on "
                             "(written by an older posepipe)", hint=C.rerun_hint("annotations", "--force"))
        keep &= objects["has_keypoints"]
    if spec.not_elevation is not None:
        keep &= objects["elevation"] != spec.not_elevation
    return np.flatnonzero(keep)


def _select_listed(spec: TestSet, objects: dict, split: str, dataset: str | None) -> np.ndarray:
    """A data set's own test set: the objects of ``split`` with a 3D viewpoint, where the
    protocol draws ``split`` from the set's list alone."""
    if dataset != spec.dataset:
        pascal = ", ".join(n for n, t in TEST_SETS.items() if not t.dataset)
        raise InputError(f"test set {spec.name} is {spec.dataset}'s; annotations.h5 holds {dataset or 'Pascal3D+'}",
                         hint=f"one of {pascal}")
    protocol = objects.get("protocol")
    held = None if protocol is None else str(protocol.get(split, ""))
    if held != spec.protocol_list:
        holder = [s for s, v in sorted((protocol or {}).items()) if str(v) == spec.protocol_list]
        raise InputError(f"test set {spec.name} is drawn from {spec.protocol_list}, which split {split!r} does not "
                         f"hold ({held or 'no such split'})",
                         hint=f"evaluate --split {holder[0]}" if holder else
                         f"prepare with {spec.protocol_list[len('Image_sets/'):-4]} as the test list, or "
                         f"--test-set all-crops for every crop of split {split!r}")
    return np.flatnonzero((objects["split"] == split) & objects["has_viewpoint"])


def record(spec: TestSet, classes) -> dict:
    """``metrics.json``'s ``test_set``: its name, definition, the number of objects scored and
    their count per class (in the release's class order)."""
    classes = np.asarray(list(classes), dtype=object)
    per_class = {c: int(np.sum(classes == c)) for c in class_order(classes.tolist())}
    return {"name": spec.name, "definition": spec.definition, "objects": int(len(classes)), "per_class": per_class}


def folder_name(split: str, test_set: str, error: str) -> str:
    """The evaluation's folder under ``evaluations/<name>/``: the split for the default test set
    (Pascal3D+'s or ObjectNet3D's) and the geodesic error (``test``), else the split, the test set
    and the evaluator joined by ``-`` (``test-posecontrast``, ``test-spectral-norm``)."""
    default = test_set in (DEFAULT, OBJECTNET3D_DEFAULT)
    parts = [split] + ([] if default else [test_set]) + ([error] if error != "geodesic" else [])
    return "-".join(parts)


def count_line(test_set: dict | None) -> str:
    """``test set voc12val-easy: 2113 objects`` (the line every table carries), "" without a record."""
    if not test_set:
        return ""
    return f"test set {test_set.get('name')}: {test_set.get('objects')} objects"
