"""The evaluate stage on a small constructed work directory with a fake predictor
(helpers.evaluate_workdir: every error is known exactly)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.evaluation import sources as S
from posepipe.evaluation import test_sets as T
from posepipe.io.h5 import read_strings
from posepipe.stages import evaluate as evaluate_stage

from helpers.digests import file_digest
from helpers.evaluate_workdir import (
    CASES,
    FakePredictor,
    camera_rotation,
    make_workdir,
    metrics_of,
    paper_rotation,
    perturb,
)


@pytest.fixture
def fake_predictor(monkeypatch):
    """The evaluate stage loads helpers.evaluate_workdir.FakePredictor in place of a trained run."""
    monkeypatch.setattr(evaluate_stage, "PREDICTOR_LOADER", FakePredictor)
    return FakePredictor


# --------------------------------------------------------------------------- tests

def test_run_metrics_match_constructed_errors(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path)
    result = execute_stage("evaluate", workdir, {"run": "fake"})
    assert not result.skipped
    assert "MedErr" in result.summary
    m = metrics_of(workdir)
    assert m["objects"] == 5 and m["trials"] == 2 and m["source"] == "run"
    cam = m["metrics"]["camera"]
    t0, t1 = cam["trials"]
    assert t0["per_class"]["car"]["MedErr"] == pytest.approx(10.0, abs=1e-6)
    assert t0["per_class"]["car"]["Acc_pi/6"] == pytest.approx(2 / 3)
    assert t0["per_class"]["bus"]["MedErr"] == pytest.approx(26.0, abs=1e-6)  # median of 2 and 50
    assert t0["per_class"]["bus"]["Acc_pi/6"] == pytest.approx(0.5)
    assert t1["per_class"]["car"]["MedErr"] == pytest.approx(12.0, abs=1e-6)
    assert t1["per_class"]["car"]["Acc_pi/6"] == pytest.approx(1.0)
    # the mean over classes is the mean of the per-class values
    assert t0["mean"]["MedErr"] == pytest.approx((10.0 + 26.0) / 2, abs=1e-6)
    agg = cam["per_class"]["car"]["MedErr"]
    assert agg["mean"] == pytest.approx(11.0, abs=1e-6)
    assert agg["std"] == pytest.approx(np.std([10.0, 12.0], ddof=1), abs=1e-6)
    assert m["run_info"]["label"] == "M_G+" and m["run_info"]["factors"]["K"] == 16
    with h5py.File(workdir / "evaluations/fake/test/predictions.h5", "r") as fh:
        assert fh["object"][()].tolist() == [0, 1, 2, 3, 4]
        np.testing.assert_allclose(fh["trial-0/error"][()], [5, 10, 40, 2, 50], atol=1e-6)
        assert fh["trial-0/probabilities"].shape == (5, 4)
        assert "probabilities" not in fh["trial-1"]
        # angles agree with the stored camera rotation (independent oracle)
        np.testing.assert_allclose(camera_rotation(fh["trial-0/azimuth"][()], fh["trial-0/elevation"][()],
                                                   fh["trial-0/theta"][()]), fh["trial-0/rotation"][()], atol=1e-9)


def test_paper_convention_against_scipy_oracle(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=1)
    execute_stage("evaluate", workdir, {"run": "fake", "convention": "both"})
    m = metrics_of(workdir)
    assert set(m["metrics"]) == {"camera", "paper"}
    with h5py.File(workdir / "evaluations/fake/test/predictions.h5", "r") as fh:
        pred = fh["trial-0/rotation"][()]
        stored = fh["trial-0/error_paper"][()]
    with h5py.File(workdir / "crops.h5", "r") as fh:
        true_paper = fh["rotation_paper"][()][:5]
    # oracle: camera rotation -> angles by scipy's ZXZ Euler angles -> paper rotation
    zxz = Rotation.from_matrix(pred).as_euler("ZXZ", degrees=True)
    az, el, th = -zxz[:, 2], zxz[:, 1] - 90, -zxz[:, 0]
    pred_paper = paper_rotation(az, el, th)
    expected = np.rad2deg((Rotation.from_matrix(pred_paper).inv() * Rotation.from_matrix(true_paper)).magnitude())
    np.testing.assert_allclose(stored, expected, atol=1e-6)
    car = m["metrics"]["paper"]["trials"][0]["per_class"]["car"]["MedErr"]
    assert car == pytest.approx(np.median(expected[:3]), abs=1e-6)


def test_paper_convention_run_is_converted_to_camera(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=1, convention="paper")
    execute_stage("evaluate", workdir, {"run": "fake", "convention": "paper"})
    t0 = metrics_of(workdir)["metrics"]["paper"]["trials"][0]
    assert t0["per_class"]["car"]["MedErr"] == pytest.approx(10.0, abs=1e-6)


def test_rerun_does_nothing(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=1)
    assert not execute_stage("evaluate", workdir, {"run": "fake"}).skipped
    second = execute_stage("evaluate", workdir, {"run": "fake"})
    assert second.skipped
    assert evaluate_stage.STAGE.instances(workdir) == [{"run": "fake"}]


def test_same_inputs_same_bytes(tmp_path, fake_predictor):
    digests = []
    for sub in ("a", "b"):
        workdir = make_workdir(tmp_path / sub, trials=2)
        execute_stage("evaluate", workdir, {"run": "fake"})
        out = workdir / "evaluations/fake/test"
        digests.append((file_digest(out / "predictions.h5"), file_digest(out / "metrics.json")))
    assert digests[0] == digests[1]


def write_predictions(path: Path, objects, rotation=None, angles=None):
    with h5py.File(path, "w") as fh:
        fh["object"] = np.asarray(objects, dtype=np.int64)
        if rotation is not None:
            fh["rotation"] = rotation
        if angles is not None:
            fh["azimuth"], fh["elevation"], fh["theta"] = angles


def test_predictions_file_rotation_and_angles(tmp_path):
    workdir = make_workdir(tmp_path, trials=1)
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        rot = fh["objects/rotation"][()]
        az, el, th = (fh[f"objects/{k}"][()] for k in ("azimuth", "elevation", "theta"))
    errors = np.array([5.0, 10.0, 40.0, 2.0, 50.0, 1.0])
    write_predictions(tmp_path / "other.h5", np.arange(6), rotation=perturb(rot, errors, 3))
    execute_stage("evaluate", workdir, {"predictions": str(tmp_path / "other.h5")})
    m = metrics_of(workdir, "other")
    assert m["objects"] == 5  # the train object is left out
    assert m["metrics"]["camera"]["trials"][0]["per_class"]["car"]["MedErr"] == pytest.approx(10.0, abs=1e-6)
    # angles: azimuth off by 20 degrees only -> camera error 20 degrees
    write_predictions(tmp_path / "angles.h5", [0, 1, 2], angles=(az[:3] + 20, el[:3], th[:3]))
    execute_stage("evaluate", workdir, {"predictions": str(tmp_path / "angles.h5")})
    t0 = metrics_of(workdir, "angles")["metrics"]["camera"]["trials"][0]
    assert t0["per_class"]["car"]["MedErr"] == pytest.approx(20.0, abs=1e-6)
    assert list(t0["per_class"]) == ["car"]


def test_own_predictions_rescored(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=2)
    execute_stage("evaluate", workdir, {"run": "fake"})
    own = workdir / "evaluations/fake/test/predictions.h5"
    copy = tmp_path / "again.h5"
    copy.write_bytes(own.read_bytes())
    execute_stage("evaluate", workdir, {"predictions": str(copy)})
    a, b = metrics_of(workdir)["metrics"], metrics_of(workdir, "again")["metrics"]
    assert a["camera"] == b["camera"]
    # the paper convention of stored camera rotations goes through the angles: equal to round-off
    for cls, entry in a["paper"]["per_class"].items():
        assert b["paper"]["per_class"][cls]["MedErr"]["mean"] == pytest.approx(entry["MedErr"]["mean"], abs=1e-9)


@pytest.mark.parametrize("build, message", [
    (lambda fh: fh.create_dataset("rotation", data=np.eye(3)[None].repeat(2, 0)), "lacks the dataset 'object'"),
    (lambda fh: (fh.create_dataset("object", data=[0, 1]), fh.create_dataset("rotation", data=np.ones((2, 3, 3)))),
     "not a rotation matrix"),
    (lambda fh: (fh.create_dataset("object", data=[0, 99]),
                 fh.create_dataset("rotation", data=np.eye(3)[None].repeat(2, 0))),
     "outside annotations.h5"),
    (lambda fh: fh.create_dataset("object", data=[0, 1]), "needs a dataset 'rotation'"),
])
def test_bad_predictions_file(tmp_path, build, message):
    workdir = make_workdir(tmp_path, trials=1)
    path = tmp_path / "bad.h5"
    with h5py.File(path, "w") as fh:
        build(fh)
    with pytest.raises(InputError, match=message) as info:
        execute_stage("evaluate", workdir, {"predictions": str(path)})
    assert str(path) in str(info.value)
    assert not (workdir / "evaluations" / "bad" / "test").exists()


def test_bad_inputs_name_the_file(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=1)
    with pytest.raises(InputError, match="nothing to evaluate"):
        execute_stage("evaluate", workdir, {})
    with pytest.raises(InputError, match="no run 'no-such-run' under runs/") as err:
        execute_stage("evaluate", workdir, {"run": "no-such-run"})
    assert "runs here: fake" in err.value.line()
    (tmp_path / "garbage.h5").write_bytes(b"not hdf5")
    with pytest.raises(InputError, match="cannot read predictions"):
        execute_stage("evaluate", workdir, {"predictions": str(tmp_path / "garbage.h5")})
    with pytest.raises(InputError, match="which split 'val' does not hold") as err:
        execute_stage("evaluate", workdir, {"run": "fake", "split": "val"})  # the default test set is VOC val's
    assert "--test-set all-crops" in err.value.line()
    with pytest.raises(InputError, match="no crops of split"):
        execute_stage("evaluate", workdir, {"run": "fake", "split": "val", "test_set": "all-crops"})


def test_class_the_run_does_not_know_is_left_out(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=1, classes=("car",))
    execute_stage("evaluate", workdir, {"run": "fake"})
    m = metrics_of(workdir)
    assert m["skipped_classes"] == ["bus"] and list(m["metrics"]["camera"]["per_class"]) == ["car"]


# --------------------------------------------------------------------------- detections through the stage

def write_csv(path: Path, rows, pose=False):
    header = "image,class,x1,y1,x2,y2,score" + (",azimuth,elevation,theta" if pose else "")
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")


def test_detections_csv_with_poses(tmp_path):
    workdir = make_workdir(tmp_path, trials=1)
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        bbox = fh["objects/bbox"][()]
        az, el, th = (fh[f"objects/{k}"][()] for k in ("azimuth", "elevation", "theta"))
    rows = [
        # car 0 found with its exact pose; car 1 found with azimuth off by 100 degrees; car 2 missed
        ("img000", "car", *bbox[0], 0.9, az[0], el[0], th[0]),
        ("img001", "car", *bbox[1], 0.8, az[1] + 100, el[1], th[1]),
        ("img001", "car", *bbox[1], 0.7, az[1], el[1], th[1]),  # duplicate: false positive
        ("img004", "bus", *bbox[4], 0.5, az[4], el[4], th[4]),
    ]
    write_csv(tmp_path / "dets.csv", rows, pose=True)
    execute_stage("evaluate", workdir, {"detections.path": str(tmp_path / "dets.csv"), "detections.format": "csv"})
    m = metrics_of(workdir, "dets")
    car = m["detection"]["per_convention"]["camera"]["trials"][0]["per_class"]["car"]
    # ranks: TP, TP, FP over 3 ground truth: AP = 1/3 + 1/3 = 2/3
    assert car["AP"] == pytest.approx(2 / 3)
    # only the first is right in pose: "precision" 1, 1/2, 1/3 at recall 1/3, 2/3, 2/3 -> 1/3 + 1/6
    assert car["ARP_pi/6"] == pytest.approx(0.5)
    assert car["AVP_4"] == pytest.approx(0.5)
    assert car["%Detected"] == pytest.approx(2 / 3)
    assert car["%Correct"] == pytest.approx(0.5)
    bus = m["detection"]["per_convention"]["camera"]["trials"][0]["per_class"]["bus"]
    assert bus["AP"] == pytest.approx(0.5) and bus["%Detected"] == pytest.approx(0.5)
    # a class with ground truth but no CSV rows would be 0; classes without ground truth have no AP
    assert m["detection"]["per_convention"]["camera"]["trials"][0]["per_class"]["aeroplane"]["AP"] is None
    # the test set record counts the objects %Detected counts, with and without a test-set filter
    assert m["test_set"]["name"] == "voc12val-easy" and m["test_set"]["per_class"] == {"car": 3, "bus": 2}
    execute_stage("evaluate", workdir, {"detections.path": str(tmp_path / "dets.csv"), "detections.format": "csv",
                                        "test_set": "all-crops"})
    every = metrics_of(workdir, "dets", "test-all-crops")
    assert every["test_set"]["objects"] == 5 and every["test_set"]["per_class"] == {"car": 3, "bus": 2}


def test_detections_with_a_run_crop_and_predict(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=1)
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        bbox = fh["objects/bbox"][()]
    rows = [("img000", "car", *bbox[0], 0.9), ("img001", "car", *(bbox[1] + [1, 1, 1, 1]), 0.8),
            ("img002", "car", *bbox[2], 0.7), ("img003", "bus", *bbox[3], 0.6), ("img003", "bus", 1, 1, 5, 5, 0.95)]
    write_csv(tmp_path / "boxes.csv", rows)
    execute_stage("evaluate", workdir, {"run": "fake", "detections.path": str(tmp_path / "boxes.csv"),
                                        "detections.format": "csv"})
    m = metrics_of(workdir)
    det = m["detection"]["per_convention"]["camera"]["trials"][0]["per_class"]
    # car: 3 TPs with errors 5, 10, 40 (the fake predictor reads the painted code from each crop)
    assert det["car"]["AP"] == pytest.approx(1.0)
    # right, right, wrong at recall 1/3, 2/3, 1: 1/3 + 1/3 + (2/3) (1/3)
    assert det["car"]["ARP_pi/6"] == pytest.approx(8 / 9)
    assert det["car"]["MedErr"] == pytest.approx(10.0, abs=1e-6)
    # bus: FP ranked first, then a TP of error 2 over 2 ground truth: AP = 0.5 * 0.5
    assert det["bus"]["AP"] == pytest.approx(0.25)
    with h5py.File(workdir / "evaluations/fake/test/predictions.h5", "r") as fh:
        assert fh["detections/object"][()].tolist() == [0, 1, 2, 3, -1]
        assert np.isnan(fh["trial-0/detections/azimuth"][4])


@pytest.mark.slow
def test_a_real_trained_run_through_posepipe_predict(tmp_path):
    """The real train stage's predictor (small CNN, a few steps) through evaluate: the interface fits."""
    pytest.importorskip("posepipe.training.predict")
    from posepipe.testing.train_fixtures import write_fixture

    workdir = make_workdir(tmp_path, trials=1)
    write_fixture(workdir, classes=("aeroplane", "car"), size=32)
    trained = execute_stage("train", workdir, {"model": "rg", "network.backbone": "small", "epochs": 1,
                                               "data.workers": 0, "network.image_size": 32,
                                               "data.steps_per_epoch": 2, "data.per_category": 2})
    execute_stage("evaluate", workdir, {"run": trained.output.name, "convention": "both"})
    m = metrics_of(workdir, trained.output.name)
    assert m["skipped_classes"] == ["bus"] and m["objects"] == 3
    with h5py.File(workdir / "evaluations" / trained.output.name / "test/predictions.h5", "r") as fh:
        rot = fh["trial-0/rotation"][()]
        assert np.isfinite(fh["trial-0/error"][()]).all()
    np.testing.assert_allclose(np.swapaxes(rot, 1, 2) @ rot, np.tile(np.eye(3), (3, 1, 1)), atol=1e-6)


def test_run_info_records_a_trials_training_steps(tmp_path):
    """``steps`` of run_info: (warm-up + model epochs) x data.steps_per_epoch; None for the
    "every real sample once" epoch (0) or without a manifest."""
    from posepipe.io.runs import run_info

    def info(manifest):
        (tmp_path / "run.json").write_text(json.dumps({"model": "mg+", "manifest": manifest}))
        return run_info(tmp_path)["steps"]

    assert info({"epochs": 2, "data": {"steps_per_epoch": 10}, "loss": {"warmup_epochs": 1}}) == 30
    assert info({"epochs": 1, "data": {"steps_per_epoch": 600}}) == 600
    assert info({"epochs": 2, "data": {"steps_per_epoch": 0}}) is None
    assert info({}) is None


def test_run_info_records_the_small_networks_width_and_zero_for_runs_before_the_setting(tmp_path):
    from posepipe.io.runs import run_info

    def width(manifest):
        (tmp_path / "run.json").write_text(json.dumps({"model": "mg+", "manifest": manifest}))
        return run_info(tmp_path)["factors"]["width"]

    network = {"backbone": "small_flat", "head_widths": [64, 32], "bin_delta_width": 8}
    assert width({"network": {**network, "width": 16}}) == 16
    assert width({"network": network}) == 0  # trained before network.width: the network's own


# --------------------------------------------------------------------------- test sets

def test_default_test_set_leaves_difficult_objects_out_and_says_how_many(tmp_path, fake_predictor):
    cases = [c if i != 2 else ("car", "test", 40.0, 20.0, True) for i, c in enumerate(CASES)]  # car 2 difficult
    workdir = make_workdir(tmp_path, cases=cases, trials=1)
    result = execute_stage("evaluate", workdir, {"run": "fake"})
    m = metrics_of(workdir)
    assert m["test_set"] == {"name": "voc12val-easy", "objects": 4, "per_class": {"car": 2, "bus": 2},
                             "definition": T.TEST_SETS["voc12val-easy"].definition}
    assert m["objects"] == 4 and m["error"] == "geodesic"
    assert m["metrics"]["camera"]["trials"][0]["per_class"]["car"]["MedErr"] == pytest.approx(7.5, abs=1e-6)
    assert "test set voc12val-easy: 4 objects" in result.summary.splitlines()[0]
    # the paper's released code keeps difficult objects: that set has all five
    execute_stage("evaluate", workdir, {"run": "fake", "test_set": "voc12val-easy-with-difficult"})
    kept = metrics_of(workdir, split="test-voc12val-easy-with-difficult")
    assert kept["test_set"]["objects"] == 5 and kept["test_set"]["per_class"] == {"car": 3, "bus": 2}


def test_voc12val_all_cuts_the_objects_crops_h5_lacks_from_the_images(tmp_path, fake_predictor):
    """crops.h5 lacks the truncated car 1 (the crop stage's default); voc12val-all cuts it from its
    image as crops.h5 was cut, and the fake predictor reads its code from that crop."""
    workdir = make_workdir(tmp_path, trials=1, truncated=(1,), uncropped=(1,))
    execute_stage("evaluate", workdir, {"run": "fake"})
    assert metrics_of(workdir)["test_set"]["objects"] == 4  # voc12val-easy: not the truncated car
    result = execute_stage("evaluate", workdir, {"run": "fake", "test_set": "voc12val-all"})
    m = metrics_of(workdir, split="test-voc12val-all")
    assert m["test_set"]["objects"] == 5 and m["test_set"]["per_class"] == {"car": 3, "bus": 2}
    assert "test set voc12val-all: 5 objects" in result.summary
    with h5py.File(workdir / "evaluations/fake/test-voc12val-all/predictions.h5", "r") as fh:
        assert fh["object"][()].tolist() == [0, 1, 2, 3, 4] and fh.attrs["test_set"] == "voc12val-all"
        np.testing.assert_allclose(fh["trial-0/error"][()], [5, 10, 40, 2, 50], atol=1e-6)  # car 1: 10 degrees
    assert not list((workdir / "evaluations/fake/test-voc12val-all").glob(".*crops*"))  # the cut crops are gone


def test_a_test_set_the_split_does_not_hold_is_one_line_with_the_fix(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=1)
    with pytest.raises(InputError, match="imagenet-val is drawn from imagenet:val, which split 'test' does not hold"
                       ) as err:
        execute_stage("evaluate", workdir, {"run": "fake", "test_set": "imagenet-val"})
    assert "splits.test = [\"imagenet:val\"]" in err.value.line() and "trains on them" in err.value.line()
    with pytest.raises(InputError, match="lack 'has_keypoints'") as err:
        execute_stage("evaluate", workdir, {"run": "fake", "test_set": "posecontrast"})
    assert "rerun `posepipe prepare pascal3d" in err.value.line()


def test_spectral_norm_evaluator_is_the_geodesic_over_sqrt2_and_says_so(tmp_path, fake_predictor):
    workdir = make_workdir(tmp_path, trials=1)
    execute_stage("evaluate", workdir, {"run": "fake"})
    result = execute_stage("evaluate", workdir, {"run": "fake", "error": "spectral-norm"})
    geodesic, spectral = metrics_of(workdir), metrics_of(workdir, split="test-spectral-norm")
    assert spectral["error"] == "spectral-norm" and "spectral-norm evaluator" in result.summary
    for cls in ("car", "bus"):
        g = geodesic["metrics"]["camera"]["trials"][0]["per_class"][cls]["MedErr"]
        assert spectral["metrics"]["camera"]["trials"][0]["per_class"][cls]["MedErr"] == pytest.approx(g / np.sqrt(2))
    # bus errors 2 and 50 degrees: 50 / sqrt(2) = 35.4 still fails Acc_pi/6; car 40 / sqrt(2) = 28.3 passes
    assert spectral["metrics"]["camera"]["trials"][0]["per_class"]["car"]["Acc_pi/6"] == pytest.approx(1.0)
    assert geodesic["metrics"]["camera"]["trials"][0]["per_class"]["car"]["Acc_pi/6"] == pytest.approx(2 / 3)


# A release whose objects cover every condition of the named test sets (all cars but one bus):
# (image, list, object, flags). Expected members below, by the letters.
RELEASE_OBJECTS = {
    # Pascal VOC 2012 val (the test split)
    "A": ("2008_000010", "val", dict(anchors=True)),
    "B": ("2008_000010", "val", dict(truncated=1, anchors=True)),
    "C": ("2008_000010", "val", dict(occluded=1, anchors=True)),
    "D": ("2008_000010", "val", dict(difficult=1, anchors=True)),
    "E": ("2008_000011", "val", dict()),  # no keypoints
    "F": ("2008_000011", "val", dict(anchors=True, elevation=90.0)),
    "G": ("2008_000011", "val", dict(anchors=True, coarse=True)),  # coarse angles only: never scored
    "H": ("2008_000012", "val", dict(anchors=True, cls="bus")),
    # Pascal VOC 2012 train (the val split), ImageNet train and val (the train split)
    "I": ("2008_000020", "train", dict(anchors=True)),
    "J": ("n02958343_1", "imagenet-train", dict(anchors=True)),
    "K": ("n02958343_2", "imagenet-val", dict(anchors=True)),
    "L": ("n02958343_2", "imagenet-val", dict(occluded=1, anchors=True)),
}
EXPECTED = {"voc12val-easy": "AEFH", "voc12val-easy-with-difficult": "ADEFH", "voc12val-all": "ABCDEFH",
            "posecontrast": "AH", "all-crops": "ABCDEFH"}


def _release(root: Path) -> None:
    from helpers.pascal3d_release import obj, viewpoint, write_image, write_lists, write_record

    kp = {"left_front_wheel": {"location": np.array([[12.0, 12.0]]), "status": 1.0}}
    images: dict[tuple[str, str, str], list] = {}
    for k, (image, part, flags) in enumerate(RELEASE_OBJECTS.values()):
        cls = flags.get("cls", "car")
        source = "imagenet" if part.startswith("imagenet") else "pascal"
        vp = viewpoint(10.0 * k, flags.get("elevation", 5.0), 0.0, distance=0 if flags.get("coarse") else 5.0)
        extra = {"anchors": kp if flags.get("anchors") else np.zeros((0, 0))}
        o = obj(cls, [2 + 3 * (k % 4), 2, 10 + 3 * (k % 4), 20], vp, truncated=flags.get("truncated", 0),
                occluded=flags.get("occluded", 0), difficult=flags.get("difficult", 0), **extra)
        images.setdefault((cls, source, image), []).append(o)
    for (cls, source, image), objects in images.items():
        ext = ".JPEG" if source == "imagenet" else ".jpg"
        write_record(root / "Annotations" / f"{cls}_{source}" / f"{image}.mat", image + ext, [40, 30, 3], objects)
        write_image(root / "Images" / f"{cls}_{source}" / f"{image}{ext}", 40, 30)
    write_lists(root, "car", imagenet_train=["n02958343_1"], imagenet_val=["n02958343_2"],
                pascal_flags={"train": {"2008_000020": 1}, "val": {"2008_000010": 1, "2008_000011": 1}})
    write_lists(root, "bus", pascal_flags={"val": {"2008_000012": 1}})


def _perfect_predictions(workdir: Path, path: Path) -> dict[int, str]:
    """Every object with a fine viewpoint predicted exactly; returns {annotation row: letter}."""
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        o = fh["objects"]
        rows = np.flatnonzero(o["has_viewpoint"][()])
        write_predictions(path, rows, rotation=o["rotation"][()][rows])
        boxes = o["bbox"][()]
    # the letters by box (each object's x offset and image are unique within its record)
    letters = {}
    for k, letter in enumerate(RELEASE_OBJECTS):
        x1 = 2 + 3 * (k % 4)
        letters[(RELEASE_OBJECTS[letter][0], x1)] = letter
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        images = [Path(p).stem for p in read_strings(fh["objects/image"])]
    return {int(r): letters[(images[r], int(boxes[r][0]))] for r in range(len(images))}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_test_set_selects_its_objects_on_a_prepared_release(tmp_path, name):
    """The real prepare stage reads a release that has one object of each condition; scoring
    exact predictions of every object through each test set keeps exactly its letters."""
    _release(tmp_path / "release")
    workdir = tmp_path / "work"
    execute_stage("prepare-pascal3d", workdir, {"root": str(tmp_path / "release")})
    letter_of = _perfect_predictions(workdir, tmp_path / "every.h5")
    execute_stage("evaluate", workdir, {"predictions": str(tmp_path / "every.h5"), "test_set": name})
    folder = "test" if name == "voc12val-easy" else f"test-{name}"
    m = metrics_of(workdir, "every", folder)
    with h5py.File(workdir / "evaluations/every" / folder / "predictions.h5", "r") as fh:
        scored = sorted(letter_of[int(r)] for r in fh["object"][()])
    assert "".join(scored) == EXPECTED[name]
    assert m["test_set"]["objects"] == len(EXPECTED[name])
    assert "unpredicted" not in m["test_set"]  # G (coarse angles only) is in no set: it has no prediction
    assert m["test_set"]["per_class"] == {"bus": 1, **({"car": len(EXPECTED[name]) - 1} if len(EXPECTED[name]) > 1
                                                        else {})}
    assert m["metrics"]["camera"]["mean"]["MedErr"]["mean"] == pytest.approx(0.0, abs=1e-6)


def test_imagenet_val_is_the_test_split_of_the_imagenet_protocol(tmp_path):
    _release(tmp_path / "release")
    workdir = tmp_path / "work"
    protocol = {"train": ["imagenet:train"], "val": ["pascal:train"], "test": ["imagenet:val"]}
    execute_stage("prepare-pascal3d", workdir, {"root": str(tmp_path / "release"), "splits": protocol})
    letter_of = _perfect_predictions(workdir, tmp_path / "every.h5")
    execute_stage("evaluate", workdir, {"predictions": str(tmp_path / "every.h5"), "test_set": "imagenet-val"})
    with h5py.File(workdir / "evaluations/every/test-imagenet-val/predictions.h5", "r") as fh:
        assert [letter_of[int(r)] for r in fh["object"][()]] == ["K"]  # L is occluded
    assert metrics_of(workdir, "every", "test-imagenet-val")["test_set"]["per_class"] == {"car": 1}


def test_objects_cut_for_a_test_set_are_the_crops_the_crop_stage_cuts(tmp_path):
    """evaluate's cutter on objects crops.h5 has gives crops.h5's own pixels and targets."""
    from posepipe.core.parallel import Runner

    _release(tmp_path / "release")
    workdir = tmp_path / "work"
    execute_stage("prepare-pascal3d", workdir, {"root": str(tmp_path / "release")})
    execute_stage("crop", workdir, {"size": 16})
    with h5py.File(workdir / "crops.h5", "r") as fh:
        rows, images, rotation = fh["object"][()], fh["images"][()], fh["rotation"][()]
    settings, clip_boxes, focal = evaluate_stage._crops_recipe(workdir / "crops.h5")
    assert (settings.size, settings.mode, clip_boxes) == (16, "stretch", True)
    objects = S.read_objects(workdir / "annotations.h5")
    out = S.cut_crops(workdir / "annotations.h5", rows, tmp_path / "cut.h5", objects["root"], settings, clip_boxes,
                      focal, Runner(jobs=1, show_progress=False))
    with h5py.File(out, "r") as fh:
        assert fh["object"][()].tolist() == rows.tolist()
        np.testing.assert_array_equal(fh["images"][()], images)
        np.testing.assert_array_equal(fh["rotation"][()], rotation)


def test_evaluate_help_lists_every_test_set_and_error_measure():
    from click.testing import CliRunner

    from posepipe.cli.app import main

    result = CliRunner().invoke(main, ["evaluate", "--help"], terminal_width=400)
    assert result.exit_code == 0, result.output
    listed = re.search(r"--test-set \[([^\]]+)\]", result.output)
    assert listed and listed.group(1).split("|") == list(T.NAMES)
    assert "--error [geodesic|spectral-norm]" in result.output and "--test-set posecontrast" in result.output


def test_the_predictor_device_is_what_torch_sees_cuda_mocked(tmp_path, monkeypatch):
    """The trained runs' predictors (posepipe.training.predict.load_predictor, the real loader) on
    a machine with one GPU (torch.cuda mocked): ``--device cuda:1`` is one error line, not a silent
    CPU; the default (``auto``) puts the network on the GPU."""
    import torch

    from posepipe.models.network import PoseNetwork
    from posepipe.training import predict
    from posepipe.training.loop import model_file

    workdir = make_workdir(tmp_path)
    config = {"model": "rg", "repr": "axis-angle", "convention": "camera", "family": "regression", "per_bin": False,
              "classes": ["car", "bus"], "k": 0, "backbone": "small", "image_size": 16, "head_widths": [8, 8],
              "bin_delta_width": 0}
    network = PoseNetwork(config)
    for trial in sorted((workdir / "runs" / "fake").glob("trial-*")):
        torch.save(model_file(network.config, network.state_dict()), trial / "model.pt")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(InputError, match=r"device cuda:1: no GPU 1, torch sees 1 GPU"):
        execute_stage("evaluate", workdir, {"run": "fake", "device": "cuda:1"})
    placed = []

    class Placed(Exception):
        pass

    def record(self, network, device):
        placed.append(device)
        raise Placed

    monkeypatch.setattr(PoseNetwork, "to", lambda self, *args, **kwargs: self)  # no GPU here to move it to
    monkeypatch.setattr(predict.Predictor, "__init__", record)
    with pytest.raises(Placed):
        execute_stage("evaluate", workdir, {"run": "fake"})
    assert placed == [torch.device("cuda", 0)]


def test_symmetric_classes_are_scored_by_the_symmetry_aware_error_as_well(tmp_path):
    """A bottle turned about its up axis and a diningtable by the half turn are right by the
    symmetry-aware error and wrong by the plain one, which metrics.json keeps as it was; a car is
    scored alike by both (no symmetry), and an evaluation without a symmetric class has no
    ``symmetric`` section."""
    cases = [("bottle", "test", 0, 0, False), ("bottle", "test", 0, 0, False), ("diningtable", "test", 0, 0, False),
             ("car", "test", 0, 0, False)]
    workdir = make_workdir(tmp_path, cases=cases, trials=1, classes=("bottle", "diningtable", "car"))
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        truth = fh["objects/rotation"][()]
    turns = Rotation.from_euler("z", [[100.0], [-60.0], [180.0], [0.0]], degrees=True).as_matrix()
    tilt = Rotation.from_euler("x", [[0.0], [8.0], [0.0], [12.0]], degrees=True).as_matrix()
    write_predictions(tmp_path / "sym.h5", np.arange(4), rotation=truth @ tilt @ turns)
    result = execute_stage("evaluate", workdir, {"predictions": str(tmp_path / "sym.h5")})
    m = metrics_of(workdir, "sym")
    plain = m["metrics"]["camera"]["trials"][0]["per_class"]
    assert plain["bottle"]["MedErr"] > 60.0 and plain["diningtable"]["MedErr"] == pytest.approx(180.0, abs=1e-6)
    sym = m["symmetric"]
    assert sym["table"] == "pipeline/posepipe/data/class_symmetries.csv"
    assert sym["classes"]["bottle"]["symmetry"] == "continuous" and "peers" in sym["classes"]["bottle"]["source"]
    assert sym["classes"]["diningtable"] == {**sym["classes"]["diningtable"], "symmetry": "discrete", "order": 2}
    assert list(sym["classes"]) == ["bottle", "diningtable"]
    block = sym["metrics"]["camera"]
    per_class = block["trials"][0]["per_class"]
    assert per_class["bottle"]["MedErr"] == pytest.approx(4.0, abs=1e-6)  # errors 0 and 8: the tilt only
    assert per_class["diningtable"]["MedErr"] == pytest.approx(0.0, abs=1e-5)
    assert per_class["bottle"]["Acc_pi/6"] == 1.0 and "car" not in per_class
    # the mean is over every class, the car by its plain error (12 degrees)
    assert block["mean"]["MedErr"]["mean"] == pytest.approx((4.0 + 0.0 + 12.0) / 3, abs=1e-5)
    assert block["per_class"]["bottle"]["MedErr"]["mean"] == pytest.approx(4.0, abs=1e-6)
    # the paper's rotations turn about their own z by the azimuth too: a pure turn costs nothing there
    paper = sym["metrics"]["paper"]["trials"][0]["per_class"]
    assert paper["diningtable"]["MedErr"] == pytest.approx(0.0, abs=1e-5)
    assert paper["bottle"]["MedErr"] < m["metrics"]["paper"]["trials"][0]["per_class"]["bottle"]["MedErr"] / 4
    assert "symmetry-aware error (bottle continuous, diningtable discrete 2-fold" in result.summary
    execute_stage("evaluate", workdir, {"predictions": str(tmp_path / "sym.h5"), "error": "spectral-norm"})
    spectral = metrics_of(workdir, "sym", split="test-spectral-norm")["symmetric"]["metrics"]["camera"]
    assert spectral["trials"][0]["per_class"]["bottle"]["MedErr"] == pytest.approx(4.0 / np.sqrt(2), abs=1e-6)
    plain_only = make_workdir(tmp_path / "plain", trials=1)
    with h5py.File(plain_only / "annotations.h5", "r") as fh:
        rot = fh["objects/rotation"][()]
    write_predictions(tmp_path / "plain.h5", np.arange(5), rotation=rot[:5])
    execute_stage("evaluate", plain_only, {"predictions": str(tmp_path / "plain.h5")})
    assert "symmetric" not in metrics_of(plain_only, "plain")
