"""posepipe.evaluation.sources without the stage executor, and the batched prediction helpers."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepipe.core.manifest import effective_manifest
from posepipe.core.registry import load
from posepipe.evaluation import sources as S
from posepipe.evaluation.config import EvaluateConfig
from posepipe.training.predict import TrialPredictions, predict_all


def config(**values) -> EvaluateConfig:
    return EvaluateConfig.from_manifest(effective_manifest(load("evaluate"), values))


def camera_rotation(az, el, th):
    """Independent oracle of Rz(-th) Rx(90 + el) Rz(-az) (intrinsic ZXZ in scipy)."""
    return Rotation.from_euler("ZXZ", np.stack([-np.asarray(th), 90 + np.asarray(el), -np.asarray(az)], -1),
                               degrees=True).as_matrix()


def objects_table(n, rng):
    az, el, th = rng.uniform(0, 360, n), rng.uniform(-20, 40, n), rng.uniform(-15, 15, n)
    return {"class": np.array(["car", "bus"] * (n // 2), dtype=object),
            "split": np.array(["test"] * (n - 1) + ["train"], dtype=object),
            "azimuth": az, "elevation": el, "theta": th, "rotation": camera_rotation(az, el, th),
            "has_viewpoint": np.ones(n, bool), "count": n}


def test_evaluate_predictions_returns_a_record_with_the_known_errors(tmp_path):
    rng = np.random.default_rng(3)
    n = 6
    objects = objects_table(n, rng)
    errors = np.array([4.0, 8.0, 35.0, 1.0, 50.0, 9.0])
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    predicted = objects["rotation"] @ Rotation.from_rotvec(axes * np.deg2rad(errors)[:, None]).as_matrix()
    path = tmp_path / "p.h5"
    with h5py.File(path, "w") as fh:
        fh["object"] = np.arange(n)
        fh["rotation"] = predicted
    logged = []
    every = config(predictions=str(path), test_set="all-crops")  # every predicted object of the split
    pose = S.evaluate_predictions(every, {"predictions": path}, objects, logged.append)
    assert isinstance(pose, S.PoseEvaluation) and pose.source == "predictions"
    np.testing.assert_array_equal(pose.rows, np.arange(5))  # the train object is left out ...
    assert logged == ["1 predicted objects are not in split 'test': left out"]  # ... and counted
    np.testing.assert_allclose(pose.trials[0]["error"], errors[:5], atol=1e-6)
    # paper errors through an independent oracle: the angles back from scipy's ZXZ Euler angles
    ang = Rotation.from_matrix(predicted[:5]).as_euler("ZXZ", degrees=True)  # (-th, 90 + el, -az)
    paper_pred = Rotation.from_euler("ZXZ", np.stack([-ang[:, 0], ang[:, 1] - 90, -ang[:, 2]], -1), degrees=True)
    paper_true = Rotation.from_euler("ZXZ", np.stack([objects["theta"], objects["elevation"], objects["azimuth"]],
                                                     -1)[:5], degrees=True)
    np.testing.assert_allclose(pose.trials[0]["error_paper"], np.rad2deg((paper_pred.inv() * paper_true).magnitude()),
                               atol=1e-6)
    car = pose.metrics["camera"]["per_class"]["car"]  # rows 0, 2, 4: 4, 35, 50 degrees
    assert car["MedErr"]["mean"] == pytest.approx(35.0, abs=1e-6)
    assert car["Acc_pi/6"]["mean"] == pytest.approx(1 / 3)
    record = S.metrics_record("p", every, pose, None)
    assert record["source"] == "predictions" and record["objects"] == 5 and record["trials"] == 1
    assert record["conventions"] == ["camera", "paper"] and record["detection"] is None
    assert record["test_set"]["name"] == "all-crops" and record["test_set"]["objects"] == 5
    assert record["test_set"]["per_class"] == {"bus": 2, "car": 3} and record["error"] == "geodesic"


class Constant:
    """A predictor giving one rotation per class, in the paper convention, with probabilities."""

    image_size = 4
    convention = "paper"
    classes = ["car", "bus"]

    def __init__(self):
        self.sizes = []

    def predict(self, images, classes, batch_size=64):
        self.sizes.append(images.shape[1:3])
        rot = np.stack([np.eye(3) if c == "car" else Rotation.from_euler("z", 90, degrees=True).as_matrix()
                        for c in classes])
        return {"rotation": rot, "probabilities": np.full((len(images), 2), 0.5)}


def test_predict_all_fills_the_rows_it_is_given_and_leaves_nan_elsewhere():
    predictor = Constant()
    images = np.zeros((2, 9, 9, 3), np.uint8)
    batches = [(np.array([0, 3]), images, ["car", "bus"])]
    (out,) = predict_all([predictor], batches, batch_size=8, n=5)
    assert isinstance(out, TrialPredictions)
    assert predictor.sizes == [(4, 4)]  # resized to the predictor's size
    np.testing.assert_allclose(out.data["rotation_paper"][0], np.eye(3), atol=1e-12)
    assert np.isnan(out.data["rotation"][[1, 2, 4]]).all() and np.isnan(out.probabilities[[1, 2, 4]]).all()
    assert out.probabilities.dtype == np.float32 and np.allclose(out.probabilities[[0, 3]], 0.5)
    # paper identity = azimuth, elevation, theta 0 = camera Rz(0) Rx(90) Rz(0)
    np.testing.assert_allclose(out.data["rotation"][0], camera_rotation(0.0, 0.0, 0.0), atol=1e-9)


def test_an_evaluations_predictions_read_back_as_written_with_trials_in_index_order(tmp_path):
    rng = np.random.default_rng(5)
    n, trials_written = 4, 12  # trial-10 and trial-11 sort before trial-2 as text
    truth = {k: rng.uniform(0, 90, n) for k in S.ANGLE_KEYS}
    trials = []
    for t in range(trials_written):
        trial = {k: rng.uniform(0, 90, n) for k in S.ANGLE_KEYS}
        trial["rotation"] = camera_rotation(trial["azimuth"], trial["elevation"], trial["theta"])
        trial["rotation_paper"] = trial["rotation"].transpose(0, 2, 1)
        trial["error"], trial["error_paper"] = np.full(n, float(t)), np.full(n, 100.0 + t)
        trial["probabilities"] = rng.uniform(size=(n, 5)).astype(np.float32)
        trials.append(trial)
    path = tmp_path / "predictions.h5"
    S.write_predictions(path, "run", "test", [7, 3, 9, 1], ["car", "bus", "car", "chair"], truth, trials, None,
                        "voc12val-easy", "geodesic")

    read = S.read_evaluated_predictions(path)
    assert read.object.dtype == np.int64 and read.object.tolist() == [7, 3, 9, 1]
    assert read.classes.tolist() == ["car", "bus", "car", "chair"]
    assert sorted(read.truth) == ["true_azimuth", "true_elevation", "true_theta"]
    for k in S.ANGLE_KEYS:
        np.testing.assert_array_equal(read.truth[f"true_{k}"], truth[k])
    assert [float(e[0]) for e in read.per_trial("error")] == [float(t) for t in range(trials_written)]
    assert [float(e[0]) for e in read.per_trial("error_paper")] == [100.0 + t for t in range(trials_written)]
    for t, trial in enumerate(read.trials):
        assert "probabilities" not in trial  # the report needs none of them
        for k in S.POSE_KEYS:
            np.testing.assert_array_equal(trial[k], trials[t][k])

    with h5py.File(path, "a") as fh:  # a trial without a dataset: left out of that key's list only
        del fh["trial-3/error_paper"]
    read = S.read_evaluated_predictions(path)
    assert len(read.trials) == trials_written and len(read.per_trial("error_paper")) == trials_written - 1
    assert "error_paper" not in read.trials[3] and "error" in read.trials[3]


def test_reading_an_evaluations_predictions_raises_the_errors_the_report_catches(tmp_path):
    with pytest.raises(OSError):
        S.read_evaluated_predictions(tmp_path / "missing.h5")
    path = tmp_path / "no-class.h5"
    with h5py.File(path, "w") as fh:
        fh["object"] = np.arange(3)
    with pytest.raises(KeyError):
        S.read_evaluated_predictions(path)
