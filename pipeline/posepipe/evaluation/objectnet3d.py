"""The ObjectNet3D toolbox's detection and viewpoint metrics: AP, AP of the viewpoint subset, AVP, AVS.

As ``VOCevaldetview_validation.m`` of the toolbox (yuxng/ObjectNet3D_toolbox) computes them, for
one class:

- the ground truth of an image is every object of the class (``difficult`` is not read: every
  object counts); an object whose ``viewpoint`` is empty is *ignored* for the viewpoint curves
  (it still counts for AP);
- detections are sorted by decreasing score (stable: ties keep file order, as MATLAB's
  ``sort``); each goes to the object of its image it overlaps most (VOC overlap, boxes 1-based
  inclusive: ``+ 1`` in widths), a true positive when that overlap is at least ``min_overlap``
  (0.5) and the object is not taken yet, else a false positive (a duplicate also when the
  object was taken). A detection whose best object is ignored is left out of the viewpoint
  curves, true positive or duplicate;
- for a true positive of an object with a viewpoint: the angle ``||logm(R_gt^T R)||_F / sqrt 2``
  between the rotations (here the geodesic angle, which equals it on SO(3)), *viewpoint
  similarity* ``(1 + cos angle) / 2`` and *viewpoint correct* when the angle is under pi/6;
- ``AP`` = VOCap(recall, precision) over all detections (recall over every object of the
  class); over the detections not left out, with recall over the objects with a viewpoint:
  ``AP_view`` (precision), ``AVP`` (cumulative correct viewpoints / rank) and ``AVS``
  (cumulative similarity / rank), each through VOCap.

Convention: angles in degrees in and out of this module's API; the toolbox's rotation is
    ``rotation_matrix(a, e, theta) = Rz(-theta) Rx(pi/2 + e) Rz(-a)`` of the radians (its
    ``rotation_matrix.m``); the toolbox's detection files hold radians, converted by the caller.
Convention: with ``record_order_quirk`` the viewpoint of the class's j-th object is that of the
    record's j-th object of any class, as the toolbox's loop reads ``recs{i}.objects(j)``
    (a quirk of its code that matters only where a record's first objects are of other
    classes); without it (the default) each object's own viewpoint.
Convention: a class without objects with a viewpoint has NaN viewpoint metrics (the toolbox
    divides by zero there).

Everything here is pure NumPy; the caller reads the files.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from posepipe.geometry.so3 import rotmat_geodesic_distance
from posepipe.pascal3d.detections import voc_ap

VIEW_THRESHOLD = math.pi / 6


@dataclass(frozen=True)
class TruthObject:
    """One object of a record as the toolbox reads it: class, box (x1 y1 x2 y2, 1-based), and
    its viewpoint in degrees (``azimuth`` / ``elevation`` from the fine fields, else the
    ``_coarse`` ones), None when the record's ``viewpoint`` is empty."""

    cls: str
    bbox: tuple[float, float, float, float]
    viewpoint: tuple[float, float, float] | None = None  # (azimuth, elevation, theta) degrees


@dataclass(frozen=True)
class ClassDetections:
    """Detections of one class: image ids, boxes (M, 4) 1-based, scores (M,), and angles (M, 3)
    (azimuth, elevation, theta) in degrees."""

    images: Sequence[str]
    boxes: np.ndarray
    scores: np.ndarray
    angles: np.ndarray


def toolbox_rotation(azimuth, elevation, theta) -> np.ndarray:
    """``rotation_matrix.m`` of the toolbox for angles in degrees: (..., 3, 3)."""
    a, e, t = (-np.deg2rad(np.asarray(azimuth, dtype=np.float64)),
               np.pi / 2 + np.deg2rad(np.asarray(elevation, dtype=np.float64)),
               -np.deg2rad(np.asarray(theta, dtype=np.float64)))

    def rz(x):
        c, s, z, o = np.cos(x), np.sin(x), np.zeros_like(x), np.ones_like(x)
        return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)

    c, s, z, o = np.cos(e), np.sin(e), np.zeros_like(e), np.ones_like(e)
    rx = np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)
    return rz(t) @ rx @ rz(a)


def _overlaps(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """VOC overlap of one box with each of ``boxes``; -inf where they do not intersect."""
    if boxes.size == 0:
        return np.zeros(0)
    iw = np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]) + 1
    ih = np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]) + 1
    union = ((box[2] - box[0] + 1) * (box[3] - box[1] + 1) + (boxes[:, 2] - boxes[:, 0] + 1)
             * (boxes[:, 3] - boxes[:, 1] + 1) - iw * ih)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((iw > 0) & (ih > 0), iw * ih / union, -np.inf)


def class_scores(truth: Mapping[str, Sequence[TruthObject]], cls: str, detections: ClassDetections,
                 min_overlap: float = 0.5, record_order_quirk: bool = False) -> dict:
    """``{"AP", "AP_view", "AVP", "AVS", "objects", "objects_with_viewpoint", "detections"}`` of
    one class (the module docstring's rules). ``truth``: every image id of the evaluated set ->
    its record's objects in record order; a detection of another image raises ValueError."""
    boxes, views, taken = {}, {}, {}
    n_objects = n_view = 0
    for image, objects in truth.items():
        members = [i for i, o in enumerate(objects) if o.cls == cls]
        boxes[image] = np.array([objects[i].bbox for i in members], dtype=np.float64).reshape(-1, 4)
        sources = [objects[j] for j in range(len(members))] if record_order_quirk else [objects[i] for i in members]
        views[image] = [None if o.viewpoint is None else toolbox_rotation(*o.viewpoint) for o in sources]
        taken[image] = np.zeros(len(members), dtype=bool)
        n_objects += len(members)
        n_view += sum(v is not None for v in views[image])
    scores = np.asarray(detections.scores, dtype=np.float64).reshape(-1)
    order = np.argsort(-scores, kind="stable")
    det_boxes = np.asarray(detections.boxes, dtype=np.float64).reshape(-1, 4)
    det_angles = np.asarray(detections.angles, dtype=np.float64).reshape(-1, 3)
    n = len(order)
    tp, fp, vp, vs = (np.zeros(n) for _ in range(4))
    ignore = np.zeros(n, dtype=bool)
    for d, k in enumerate(order):
        image = detections.images[k]
        if image not in boxes:
            raise ValueError(f"detection of unknown image {image!r}")
        ov = _overlaps(det_boxes[k], boxes[image])
        if ov.size == 0 or not np.isfinite(ov.max()) or ov.max() < min_overlap:
            fp[d] = 1
            continue
        j = int(np.argmax(ov))  # the first of equal overlaps, as the toolbox's strict ">"
        truth_rotation = views[image][j]
        if not taken[image][j]:
            tp[d] = 1
            taken[image][j] = True
            if truth_rotation is not None:
                angle = float(rotmat_geodesic_distance(truth_rotation, toolbox_rotation(*det_angles[k])))
                vs[d] = (1 + math.cos(angle)) / 2
                vp[d] = float(abs(angle) < VIEW_THRESHOLD)
        else:
            fp[d] = 1
        ignore[d] = truth_rotation is None
    ranks = np.cumsum(tp) + np.cumsum(fp)
    out = {"AP": voc_ap(np.cumsum(tp) / n_objects, np.cumsum(tp) / ranks) if n_objects else math.nan,
           "objects": n_objects, "objects_with_viewpoint": n_view, "detections": n}
    keep = ~ignore
    tp_v, fp_v = np.cumsum(tp[keep]), np.cumsum(fp[keep])
    if n_view == 0:
        return out | {"AP_view": math.nan, "AVP": math.nan, "AVS": math.nan}
    recall = tp_v / n_view
    rank_v = tp_v + fp_v
    return out | {"AP_view": voc_ap(recall, tp_v / rank_v), "AVP": voc_ap(recall, np.cumsum(vp[keep]) / rank_v),
                  "AVS": voc_ap(recall, np.cumsum(vs[keep]) / rank_v)}


def toolbox_scores(truth: Mapping[str, Sequence[TruthObject]], classes: Sequence[str],
                   detections: Mapping[str, ClassDetections], min_overlap: float = 0.5,
                   record_order_quirk: bool = False) -> dict:
    """Per class (:func:`class_scores`; a class without detections has none) and the mean over
    the classes of each metric, as the toolbox's ``mAP`` line (NaN where a class's is NaN)."""
    empty = ClassDetections((), np.zeros((0, 4)), np.zeros(0), np.zeros((0, 3)))
    per_class = {cls: class_scores(truth, cls, detections.get(cls, empty), min_overlap, record_order_quirk)
                 for cls in classes}
    mean = {m: float(np.mean([per_class[c][m] for c in classes])) if classes else math.nan
            for m in ("AP", "AP_view", "AVP", "AVS")}
    return {"per_class": per_class, "mean": mean}
