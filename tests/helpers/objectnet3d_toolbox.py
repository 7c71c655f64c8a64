"""An independent transcription, step by step, of the ObjectNet3D toolbox's evaluation
(``VOCevaldetview_validation.m``, ``VOCap.m``, ``rotation_matrix.m`` of yuxng/ObjectNet3D_toolbox),
the oracle of tests/evaluation/test_objectnet3d.py.

It follows the MATLAB code's own flow and data: records as MATLAB would load them (dicts with
``objects``, each with ``class``, ``bbox`` and ``viewpoint``, a dict of degrees or None when
empty), detections as the rows of a ``detections_<cls>.txt`` file (id, x1, y1, x2, y2,
confidence, azimuth, elevation, rotation, the angles in radians), 1-based MATLAB-style loops
turned into Python ones, ``logm`` from SciPy for the viewpoint angle. It keeps the loop's
reading of ``recs{i}.objects(j)`` (the record's j-th object, not the class's) when asked.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg


def rotation_matrix(a: float, e: float, theta: float) -> np.ndarray:
    a = -a
    e = math.pi / 2 + e
    theta = -theta
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(e), -math.sin(e)], [0, math.sin(e), math.cos(e)]])
    rz2 = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    return rz2 @ rx @ rz


def vocap(rec: list[float], prec: list[float]) -> float:
    mrec = [0.0] + list(rec) + [1.0]
    mpre = [0.0] + list(prec) + [0.0]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    total = 0.0
    for i in range(1, len(mrec)):
        if mrec[i] != mrec[i - 1]:
            total += (mrec[i] - mrec[i - 1]) * mpre[i]
    return total


def evaluate_class(recs: dict[str, dict], cls: str, rows: list[tuple], minoverlap: float = 0.5,
                   record_order: bool = False) -> dict:
    gtids = list(recs)
    gt = {}
    npos = 0
    npos_view = 0
    for i in gtids:
        objects = recs[i]["objects"]
        clsinds = [k for k, o in enumerate(objects) if o["class"] == cls]
        entry = {"BB": [objects[k]["bbox"] for k in clsinds], "det": [False] * len(clsinds),
                 "ignore": [False] * len(clsinds), "view": [None] * len(clsinds)}
        for j in range(len(clsinds)):
            viewpoint = (objects[j] if record_order else objects[clsinds[j]])["viewpoint"]
            if viewpoint is None:
                entry["ignore"][j] = True
                continue
            a = viewpoint["azimuth"] if viewpoint.get("azimuth") is not None else viewpoint["azimuth_coarse"]
            e = viewpoint["elevation"] if viewpoint.get("elevation") is not None else viewpoint["elevation_coarse"]
            entry["view"][j] = rotation_matrix(a * math.pi / 180, e * math.pi / 180, viewpoint["theta"] * math.pi / 180)
            npos_view += 1
        npos += len(clsinds)
        gt[i] = entry

    order = sorted(range(len(rows)), key=lambda d: -rows[d][5])  # Python's sort is stable, as MATLAB's
    rows = [rows[d] for d in order]
    nd = len(rows)
    tp, fp, vp, vs = [0.0] * nd, [0.0] * nd, [0.0] * nd, [0.0] * nd
    ignore = [False] * nd
    for d in range(nd):
        ident, b1, b2, b3, b4, _, azimuth, elevation, rotation = rows[d]
        if ident not in gt:
            raise ValueError(f'unrecognized image "{ident}"')
        g = gt[ident]
        bb = [b1, b2, b3, b4]
        ovmax, jmax = -math.inf, -1
        for j, bbgt in enumerate(g["BB"]):
            bi = [max(bb[0], bbgt[0]), max(bb[1], bbgt[1]), min(bb[2], bbgt[2]), min(bb[3], bbgt[3])]
            iw = bi[2] - bi[0] + 1
            ih = bi[3] - bi[1] + 1
            if iw > 0 and ih > 0:
                ua = ((bb[2] - bb[0] + 1) * (bb[3] - bb[1] + 1) + (bbgt[2] - bbgt[0] + 1) * (bbgt[3] - bbgt[1] + 1)
                      - iw * ih)
                ov = iw * ih / ua
                if ov > ovmax:
                    ovmax, jmax = ov, j
        if ovmax >= minoverlap:
            if not g["det"][jmax]:
                tp[d] = 1
                g["det"][jmax] = True
                rgt = g["view"][jmax]
                if rgt is not None:
                    r = rotation_matrix(azimuth, elevation, rotation)
                    x = scipy.linalg.logm(rgt.T @ r)
                    angle = float(np.real(1 / math.sqrt(2) * np.linalg.norm(x, "fro")))
                    vs[d] = (1 + math.cos(angle)) / 2
                    if abs(angle) < math.pi / 6:
                        vp[d] = 1
            else:
                fp[d] = 1
            if g["ignore"][jmax]:
                ignore[d] = True
        else:
            fp[d] = 1

    def cumsum(values):
        return list(np.cumsum(values)) if values else []

    tp_det, fp_det = cumsum(tp), cumsum(fp)
    rec_det = [t / npos for t in tp_det]
    prec_det = [t / (f + t) for t, f in zip(tp_det, fp_det)]
    out = {"AP": vocap(rec_det, prec_det)}
    keep = [d for d in range(nd) if not ignore[d]]
    fp_view = cumsum([fp[d] for d in keep])
    tp_view = cumsum([tp[d] for d in keep])
    vp_view = cumsum([vp[d] for d in keep])
    vs_view = cumsum([vs[d] for d in keep])
    if npos_view == 0:
        return out | {"AP_view": math.nan, "AVP": math.nan, "AVS": math.nan}
    rec_view = [t / npos_view for t in tp_view]
    out["AP_view"] = vocap(rec_view, [t / (f + t) for t, f in zip(tp_view, fp_view)])
    out["AVP"] = vocap(rec_view, [v / (f + t) for v, t, f in zip(vp_view, tp_view, fp_view)])
    out["AVS"] = vocap(rec_view, [v / (f + t) for v, t, f in zip(vs_view, tp_view, fp_view)])
    return out
