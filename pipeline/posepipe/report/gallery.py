"""The report's error figures: a gallery of failing objects per class, errors against object
attributes, and the share of near-180-degree errors.

Gallery: for the best evaluation (lowest mean MedErr, camera convention) and each class, its
worst and its median test object (trial 0): the crop from ``crops.h5``, the CAD model's
silhouette outline (``annotations.h5`` ``cad/{class}/{cad_index}``, its triangles projected
with the object's Pascal3D+ camera, :mod:`posepipe.geometry.camera`, and filled) at the true
pose (green) and at the predicted pose (red), mapped into the crop by the crop's ``homography``; titles give the
geodesic error and azimuth / elevation / theta of both. Where the CAD model or the camera is
missing, the crop is shown without outlines.

The predicted rotation is in the crop's frame (the crop's ``rotation``, which includes a
perspective crop's camera turn); it is brought into the source camera's frame by
``R_src = R_annotation @ R_crop_true.T @ R_pred`` (the identity turn for stretch and pad crops).

Convention: camera (posepipe.geometry); angles and errors in degrees; pixels of the source
    image 1-based as the Pascal3D+ toolkit projects them, crop homographies on 0-based pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from posepipe.evaluation.sources import EvaluatedPredictions, error_key
from posepipe.io.h5 import read_strings
from posepipe.names import ANGLE_KEYS
from posepipe.pascal3d.layout import class_order, short_name

NEAR_180_DEG = 150.0  # an error above this is counted as a front/back (near-180-degree) confusion
TRUE_COLOR, PRED_COLOR = (40, 200, 40), (230, 30, 30)
PANEL = 192  # pixels of a gallery panel


@dataclass
class Case:
    """One gallery panel."""

    kind: str  # "worst" | "median"
    cls: str
    object: int
    error: float
    true_angles: tuple[float, float, float]
    pred_angles: tuple[float, float, float]
    image: np.ndarray  # uint8 RGB (PANEL, PANEL, 3) with the outlines drawn


def _rows_by_object(values: np.ndarray) -> dict[int, int]:
    return {int(o): i for i, o in enumerate(values)}


def trial_zero(predictions: EvaluatedPredictions | None) -> dict | None:
    """Trial 0 of an evaluation's predictions as arrays by name (``object``, ``class``, ``error``,
    ``rotation``, the predicted and ``true_`` angles, NaN where the file lacks them); None without
    trial 0's errors and rotations."""
    if predictions is None or not predictions.trials:
        return None
    t, error = predictions.trials[0], error_key("camera")
    if error not in t or "rotation" not in t:
        return None
    n = len(t[error])
    out = {"object": predictions.object, "class": predictions.classes, "error": t[error].astype(float),
           "rotation": t["rotation"].astype(float)}
    for name in ANGLE_KEYS:
        out[name] = t[name].astype(float) if name in t else np.full(n, np.nan)
        key = f"true_{name}"
        out[key] = predictions.truth[key].astype(float) if key in predictions.truth else np.full(n, np.nan)
    return out


def attributes(annotations: Path, objects: np.ndarray) -> dict[str, np.ndarray]:
    """``occluded``, ``truncated`` (bool), ``size`` (box diagonal, pixels) of annotation rows
    ``objects``; NaN / False where the file lacks a column."""
    n = len(objects)
    out = {"occluded": np.zeros(n, bool), "truncated": np.zeros(n, bool), "size": np.full(n, np.nan)}
    try:
        with h5py.File(annotations, "r") as fh:
            g = fh["objects"]
            for name in ("occluded", "truncated"):
                if name in g:
                    out[name] = g[name][()].astype(bool)[objects]
            if "bbox" in g:
                b = g["bbox"][()].astype(float)[objects]
                out["size"] = np.hypot(b[:, 2] - b[:, 0] + 1, b[:, 3] - b[:, 1] + 1)
    except (OSError, KeyError, IndexError):
        pass
    return out


def _outline(image: np.ndarray, uv: np.ndarray, faces: np.ndarray, color, thickness: int = 2) -> None:
    """Draw the outline of the projected mesh's silhouette (its triangles filled, then the mask's
    contours) onto ``image`` (uint8 RGB, modified in place)."""
    import cv2

    h, w = image.shape[:2]
    tri = uv[faces]  # (F, 3, 2)
    ok = np.all(np.isfinite(tri.reshape(len(tri), -1)), axis=1) & np.all(np.abs(tri.reshape(len(tri), -1)) < 1e4,
                                                                         axis=1)
    m = max(h, w)  # a margin: where the silhouette leaves the crop, no contour is drawn along its border
    mask = np.zeros((h + 2 * m, w + 2 * m), np.uint8)
    cv2.fillPoly(mask, list(np.round((tri[ok] + m) * 16).astype(np.int32)), 255, cv2.LINE_8, shift=4)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image, contours, -1, color, thickness, cv2.LINE_AA, offset=(-m, -m))


def _projector(fh: h5py.File, obj: int):
    """(project, faces, annotated rotation) of annotation row ``obj``: ``project(R)`` gives the 0-based
    source-image pixels of the CAD vertices at rotation R (camera convention); None when the
    CAD model or the camera is missing."""
    from posepipe.geometry.camera import Viewpoint, project_points

    g = fh["objects"]
    need = ("cad_index", "distance", "focal", "viewport", "px", "py", "class")
    if any(name not in g for name in need):
        return None
    cls = g["class"][obj]
    cls = cls.decode() if isinstance(cls, bytes) else str(cls)
    key = f"cad/{cls}/{int(g['cad_index'][obj])}"  # cad_index is 1-based, as the group names
    if key not in fh or "vertices" not in fh[key]:
        return None
    vertices = fh[key]["vertices"][()].astype(float)
    faces = fh[key]["faces"][()].astype(np.int64)
    view = Viewpoint(0.0, 0.0, 0.0, float(g["distance"][obj]), float(g["focal"][obj]), float(g["viewport"][obj]),
                     float(g["px"][obj]), float(g["py"][obj]))
    if not view.distance > 0:
        return None
    annotated = g["rotation"][obj].astype(float) if "rotation" in g else None

    def project(rotation: np.ndarray) -> np.ndarray:
        return project_points(vertices, view, rotmat=rotation) - 1.0  # 0-based source pixels

    return project, faces, annotated


def _to_crop(uv: np.ndarray, homography: np.ndarray) -> np.ndarray:
    h = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.asarray(homography, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        out = h[:, :2] / h[:, 2:3]
    out[h[:, 2] <= 0] = np.nan
    return out


def gallery_cases(predictions: EvaluatedPredictions | None, crops: Path, annotations: Path | None) -> list[Case]:
    """Worst and median test object per class of an evaluation's ``predictions`` (see the module docstring)."""
    import cv2

    pred = trial_zero(predictions)
    if pred is None:
        return []
    try:
        cfh = h5py.File(crops, "r")
    except OSError:
        return []
    afh = None
    if annotations is not None:
        try:
            afh = h5py.File(annotations, "r")
        except OSError:
            afh = None
    cases = []
    with cfh:
        crop_row = _rows_by_object(cfh["object"][()])
        splits = read_strings(cfh["split"]) if "split" in cfh else None
        if splits is not None:  # the row of the evaluated split when an object has crops in several
            crop_row = {int(o): i for i, o in enumerate(cfh["object"][()]) if splits[i] == "test"} or crop_row
        for cls in class_order(pred["class"].tolist()):
            idx = np.flatnonzero((pred["class"] == cls) & np.isfinite(pred["error"]))
            idx = [i for i in idx if int(pred["object"][i]) in crop_row]
            if not idx:
                continue
            order = sorted(idx, key=lambda i: (pred["error"][i], int(pred["object"][i])))
            picks = [("worst", order[-1]), ("median", order[(len(order) - 1) // 2])][:min(2, len(order))]
            for kind, i in picks:
                obj = int(pred["object"][i])
                row = crop_row[obj]
                crop = np.asarray(cfh["images"][row], np.uint8)
                scale = PANEL / crop.shape[0]
                image = np.ascontiguousarray(cv2.resize(crop, (PANEL, PANEL), interpolation=cv2.INTER_NEAREST))
                proj = _projector(afh, obj) if afh is not None else None
                if proj is not None and "homography" in cfh:
                    project, faces, annotated = proj
                    crop_true = cfh["rotation"][row].astype(float)
                    turn = (annotated if annotated is not None else crop_true) @ crop_true.T
                    H = np.diag([scale, scale, 1.0]) @ cfh["homography"][row].astype(float)
                    for rotation, color in ((turn @ crop_true, TRUE_COLOR), (turn @ pred["rotation"][i], PRED_COLOR)):
                        _outline(image, _to_crop(project(rotation), H), faces, color)
                cases.append(Case(kind, cls, obj, float(pred["error"][i]),
                                  tuple(float(pred[f"true_{a}"][i]) for a in ANGLE_KEYS),
                                  tuple(float(pred[a][i]) for a in ANGLE_KEYS), image))
    if afh is not None:
        afh.close()
    return cases


# --------------------------------------------------------------------------- figures

def _angles(a) -> str:
    return "/".join("?" if not np.isfinite(v) else f"{v:.0f}" for v in a)


def gallery_figure(cases: list[Case], cls: str, dpi: int = 100) -> bytes | None:
    """The worst and the median object of one class, outlines at the true (green) and predicted (red) pose."""
    from posepipe.report.figures import _png, _pyplot

    cases = [c for c in cases if c.cls == cls]
    if not cases:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(cases), figsize=(3.4 * len(cases), 4.2), squeeze=False, layout="constrained")
    for ax, case in zip(axes.ravel(), cases):
        ax.imshow(case.image)
        ax.set_xticks([]), ax.set_yticks([])
        ax.set_title(f"{cls}, {case.kind}: object {case.object}\nerror {case.error:.1f} deg (trial 0)\n"
                     f"true az/el/th {_angles(case.true_angles)}\npredicted {_angles(case.pred_angles)}", fontsize=8)
    return _png(fig, dpi)


def _binned_median(x: np.ndarray, e: np.ndarray, edges: np.ndarray):
    centers, medians = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (x >= lo) & (x < hi) & np.isfinite(e)
        if sel.sum():
            centers.append((lo + hi) / 2)
            medians.append(float(np.median(e[sel])))
    return centers, medians


def attribute_figure(series: list[tuple[str, np.ndarray, dict, np.ndarray]], dpi: int = 100) -> bytes | None:
    """Median error against occlusion, truncation, object size and true azimuth, one line or bar per model.

    ``series``: (label, errors (N,), attributes of :func:`attributes`, true azimuth (N,)).
    """
    from posepipe.report.figures import _bar_styles, _distinct_lines, _legend, _png, _pyplot

    series = [s for s in series if np.size(s[1])]
    if not series:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(13.0, 3.4), layout="constrained")
    width = 0.8 / len(series)
    for ax in axes[2:]:
        _distinct_lines(ax)
    for j, ((label, errors, attrs, azimuth), style) in enumerate(zip(series, _bar_styles(len(series)))):
        errors = np.asarray(errors, float)
        for ax, name in zip(axes[:2], ("occluded", "truncated")):
            flag = np.asarray(attrs[name], bool)
            vals = [np.median(errors[flag == v]) if np.any(flag == v) else np.nan for v in (False, True)]
            ax.bar(np.arange(2) + (j - (len(series) - 1) / 2) * width, vals, width, label=label, **style)
        size = np.asarray(attrs["size"], float)
        if np.isfinite(size).any():
            edges = np.quantile(size[np.isfinite(size)], np.linspace(0, 1, 6))
            edges[-1] += 1e-9
            axes[2].plot(*_binned_median(size, errors, edges), marker="o", label=label)
        axes[3].plot(*_binned_median(np.mod(azimuth, 360.0), errors, np.linspace(0, 360, 13)), marker="o",
                     label=label)
    for ax, name, flag in zip(axes[:2], ("occlusion", "truncation"), ("occluded", "truncated")):
        ax.set_xticks([0, 1], [f"not {flag}", flag])
        ax.set_title(f"by {name}", fontsize=9)
    axes[2].set_xlabel("box diagonal (pixels), quintiles")
    axes[2].set_title("by object size", fontsize=9)
    axes[3].set_xlabel("true azimuth (degrees)")
    axes[3].set_xticks([0, 90, 180, 270, 360])
    axes[3].set_title("by azimuth", fontsize=9)
    for ax in axes:
        ax.set_ylabel("median error (degrees)", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    _legend(axes[3], len(series), fontsize="x-small", fig=fig)  # beside all four panels for many runs
    return _png(fig, dpi)


def near_180_shares(pred_errors: np.ndarray, classes: np.ndarray) -> dict[str, float]:
    """Fraction of errors above :data:`NEAR_180_DEG` per class (and ``mean`` over classes)."""
    out = {}
    for cls in class_order(np.asarray(classes).tolist()):
        e = pred_errors[(classes == cls) & np.isfinite(pred_errors)]
        if e.size:
            out[cls] = float(np.mean(e > NEAR_180_DEG))
    if out:
        out["mean"] = float(np.mean(list(out.values())))
    return out


def near_180_figure(series: list[tuple[str, dict[str, float]]], dpi: int = 100) -> bytes | None:
    """Grouped bars of the near-180-degree share per class, one bar per model."""
    from posepipe.report.figures import _bar_styles, _legend, _png, _pyplot

    series = [(label, s) for label, s in series if s]
    if not series:
        return None
    plt = _pyplot()
    classes = class_order({c for _, s in series for c in s if c != "mean"})
    x = np.arange(len(classes) + 1)
    width = 0.8 / len(series)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.6 * len(x) * max(1, len(series)) ** 0.5 + 2), 3.6))
    for i, ((label, s), style) in enumerate(zip(series, _bar_styles(len(series)))):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, [s.get(c, np.nan) for c in classes] + [s["mean"]], width,
               label=label, **style)
    ax.set_xticks(x, [short_name(c) for c in classes] + ["mean"], rotation=45, ha="right")
    ax.set_ylabel(f"share of errors > {NEAR_180_DEG:.0f} deg")
    ax.set_title("Near-180-degree errors (front/back confusions) per class, trial 0")
    _legend(ax, len(series), ncol=min(4, len(series)))
    ax.grid(axis="y", alpha=0.3)
    return _png(fig, dpi)
