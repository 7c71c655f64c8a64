"""posepipe.evaluation.objectnet3d: the toolbox's AP, AP_view, AVP and AVS agree with a transcription
of VOCevaldetview_validation.m (tests/helpers/objectnet3d_toolbox.py) on constructed detections."""

from __future__ import annotations

import math

import numpy as np
import pytest

from posepipe.evaluation.objectnet3d import ClassDetections, TruthObject, class_scores, toolbox_rotation, toolbox_scores

from helpers.objectnet3d_toolbox import evaluate_class

CLASSES = ("bottle", "cup", "chair")


def _records(rng: np.random.Generator, n_images: int = 12) -> dict[str, dict]:
    """Records as MATLAB loads them: several classes an image, empty viewpoints, angles only in
    the _coarse fields, azimuths in (-180, 180]."""
    recs = {}
    for i in range(n_images):
        objects = []
        for _ in range(int(rng.integers(1, 5))):
            x1, y1 = rng.uniform(1, 200, size=2)
            box = [float(x1), float(y1), float(x1 + rng.uniform(20, 120)), float(y1 + rng.uniform(20, 120))]
            u = rng.uniform()
            az, el, th = float(rng.uniform(-180, 180)), float(rng.uniform(-20, 60)), float(rng.uniform(-20, 20))
            if u < 0.2:
                viewpoint = None
            elif u < 0.6:
                viewpoint = {"azimuth_coarse": az, "elevation_coarse": el, "theta": th}
            else:
                viewpoint = {"azimuth": az, "elevation": el, "theta": th, "azimuth_coarse": 0.0,
                             "elevation_coarse": 0.0}
            objects.append({"class": str(rng.choice(CLASSES)), "bbox": box, "viewpoint": viewpoint})
        recs[f"n0000000{i}_1"] = {"objects": objects}
    return recs


def _detections(rng: np.random.Generator, recs: dict, cls: str) -> list[tuple]:
    """Rows of a detections_<cls>.txt: jittered objects (some twice), false positives, tied
    scores; angles in radians with errors from small to large."""
    rows = []
    for ident, rec in recs.items():
        for o in rec["objects"]:
            if o["class"] != cls or rng.uniform() < 0.15:
                continue
            vp = o["viewpoint"] or {"azimuth": 0.0, "elevation": 0.0, "theta": 0.0}
            a = vp.get("azimuth", vp.get("azimuth_coarse"))
            e = vp.get("elevation", vp.get("elevation_coarse"))
            for _ in range(1 + int(rng.uniform() < 0.2)):
                jitter = rng.normal(0, 6, size=4)
                error = rng.choice([2.0, 15.0, 40.0, 120.0])
                angles = [math.radians(a + rng.normal(0, error)), math.radians(e + rng.normal(0, error / 3)),
                          math.radians(vp["theta"] + rng.normal(0, error / 4))]
                score = float(np.round(rng.uniform(), 1))  # ties
                rows.append((ident, *(np.array(o["bbox"]) + jitter).tolist(), score, *angles))
        for _ in range(int(rng.integers(0, 2))):
            x1, y1 = rng.uniform(1, 200, size=2)
            box = [float(x1), float(y1), float(x1 + 30), float(y1 + 30)]
            rows.append((ident, *box, float(rng.uniform()), 0.1, 0.2, 0.0))
    return rows


def _truth(recs: dict) -> dict[str, list[TruthObject]]:
    out = {}
    for ident, rec in recs.items():
        objects = []
        for o in rec["objects"]:
            vp = o["viewpoint"]
            view = None if vp is None else (vp.get("azimuth", vp.get("azimuth_coarse")),
                                            vp.get("elevation", vp.get("elevation_coarse")), vp["theta"])
            objects.append(TruthObject(o["class"], tuple(o["bbox"]), view))
        out[ident] = objects
    return out


def _class_detections(rows: list[tuple]) -> ClassDetections:
    return ClassDetections([r[0] for r in rows], np.array([r[1:5] for r in rows]).reshape(-1, 4),
                           np.array([r[5] for r in rows]), np.degrees(np.array([r[6:9] for r in rows]).reshape(-1, 3)))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("quirk", [False, True])
def test_metrics_match_the_transcription_of_the_toolbox(seed, quirk):
    rng = np.random.default_rng(seed)
    recs = _records(rng)
    truth = _truth(recs)
    for cls in CLASSES:
        rows = _detections(rng, recs, cls)
        want = evaluate_class(recs, cls, rows, record_order=quirk)
        got = class_scores(truth, cls, _class_detections(rows), record_order_quirk=quirk)
        for metric in ("AP", "AP_view", "AVP", "AVS"):
            assert got[metric] == pytest.approx(want[metric], abs=1e-9, nan_ok=True), (cls, metric)


def test_the_record_order_quirk_changes_the_viewpoints_read():
    # the cup is the record's second object: the quirk reads the bottle's (empty) viewpoint for it
    recs = {"a": {"objects": [{"class": "bottle", "bbox": [1, 1, 50, 50], "viewpoint": None},
                              {"class": "cup", "bbox": [60, 60, 120, 120],
                               "viewpoint": {"azimuth": 30.0, "elevation": 10.0, "theta": 0.0}}]}}
    rows = [("a", 60.0, 60.0, 120.0, 120.0, 0.9, math.radians(30.0), math.radians(10.0), 0.0)]
    truth = _truth(recs)
    own = class_scores(truth, "cup", _class_detections(rows))
    quirk = class_scores(truth, "cup", _class_detections(rows), record_order_quirk=True)
    assert own["AVP"] == pytest.approx(1.0) and own["AVS"] == pytest.approx(1.0)
    assert math.isnan(quirk["AVP"])  # its only object is then ignored: no object with a viewpoint
    assert evaluate_class(recs, "cup", rows, record_order=True)["AVP"] != evaluate_class(recs, "cup", rows)["AVP"]


def test_one_object_by_hand():
    """One object, three detections: the right box 40 degrees off in azimuth (score 0.9), a
    duplicate (0.8) and a miss (0.7): AP = AP_view = 1, AVP = 0, AVS = (1 + cos 40deg) / 2."""
    truth = {"a": [TruthObject("cup", (10, 10, 60, 60), (350.0, 10.0, 0.0))]}
    det = ClassDetections(["a", "a", "a"], np.array([[10, 10, 60, 60], [11, 10, 60, 60], [200, 200, 230, 230]]),
                          np.array([0.9, 0.8, 0.7]), np.array([[30.0, 10.0, 0.0]] * 3))
    got = class_scores(truth, "cup", det)
    assert got["AP"] == pytest.approx(1.0) and got["AP_view"] == pytest.approx(1.0)
    assert got["AVP"] == 0.0
    assert got["AVS"] == pytest.approx((1 + math.cos(math.radians(40.0))) / 2)
    close = ClassDetections(["a"], np.array([[10, 10, 60, 60]]), np.array([0.9]), np.array([[-15.0, 10.0, 0.0]]))
    assert class_scores(truth, "cup", close)["AVP"] == pytest.approx(1.0)  # 25 degrees: under pi/6


def test_detections_of_ignored_objects_leave_the_viewpoint_curves():
    truth = {"a": [TruthObject("cup", (10, 10, 60, 60), None), TruthObject("cup", (100, 100, 160, 160), (0, 0, 0))]}
    det = ClassDetections(["a", "a"], np.array([[10, 10, 60, 60], [100, 100, 160, 160]]), np.array([0.9, 0.5]),
                          np.zeros((2, 3)))
    got = class_scores(truth, "cup", det)
    assert got["AP"] == pytest.approx(1.0)
    # without the ignored one the first kept detection is right: precision 1 at recall 1
    assert got["AP_view"] == pytest.approx(1.0) and got["AVP"] == pytest.approx(1.0)


def test_toolbox_rotation_is_rotation_matrix_m():
    from helpers.objectnet3d_toolbox import rotation_matrix

    for a, e, t in [(0, 0, 0), (30, 10, -5), (-170, 45, 20), (359, -10, 3)]:
        want = rotation_matrix(math.radians(a), math.radians(e), math.radians(t))
        assert np.allclose(toolbox_rotation(a, e, t), want)


def test_mean_over_classes():
    truth = {"a": [TruthObject("cup", (10, 10, 60, 60), (0, 0, 0)), TruthObject("can", (100, 100, 150, 150), None)]}
    det = {"cup": ClassDetections(["a"], np.array([[10, 10, 60, 60]]), np.array([0.9]), np.zeros((1, 3)))}
    out = toolbox_scores(truth, ["cup", "can"], det)
    assert out["per_class"]["can"]["AP"] == 0.0 and math.isnan(out["per_class"]["can"]["AVP"])
    assert out["mean"]["AP"] == pytest.approx(0.5) and math.isnan(out["mean"]["AVP"])
