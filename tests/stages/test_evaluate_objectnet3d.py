"""The evaluate stage on ObjectNet3D: the toolbox's AP / AP_view / AVP / AVS of detections in its
own result files, its test set by default, against the transcription of VOCevaldetview_validation.m
(tests/helpers/objectnet3d_toolbox.py) and against a fake predictor whose errors are known."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.io.h5 import read_strings
from posepipe.stages import evaluate as evaluate_stage

from helpers.evaluate_workdir import FakePredictor, make_workdir, metrics_of
from helpers.objectnet3d_toolbox import evaluate_class

METRICS = ("AP", "AP_view", "AVP", "AVS")


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """A small synthetic release (its detections folder too), prepared; more objects with a distance
    of 0 than the default (angles, no 3D annotation: the toolbox scores their viewpoints)."""
    workdir = tmp_path_factory.mktemp("objectnet3d-evaluate")
    execute_stage("synth-objectnet3d", workdir, {"images": 50, "zero_distance_fraction": 0.3})
    execute_stage("prepare-objectnet3d", workdir, {})
    return workdir


def _records_from_annotations(path: Path) -> dict[str, dict]:
    """The test split's records as the transcription takes them, straight from annotations.h5's
    columns (every object; a viewpoint where the record has one)."""
    with h5py.File(path, "r") as fh:
        g = fh["objects"]
        split = read_strings(g["split"])
        image, cls = read_strings(g["image"]), read_strings(g["class"])
        bbox, annotated = g["bbox"][()], g["viewpoint_annotated"][()]
        angles = np.stack([g[k][()] for k in ("azimuth", "elevation", "theta")], 1)
    recs: dict[str, dict] = {}
    for i in range(len(split)):
        if split[i] != "test":
            continue
        view = dict(zip(("azimuth", "elevation", "theta"), angles[i].tolist())) if annotated[i] else None
        recs.setdefault(Path(image[i]).stem, {"objects": []})["objects"].append(
            {"class": cls[i], "bbox": bbox[i].tolist(), "viewpoint": view})
    return recs


def _rows_of(path: Path) -> list[tuple]:
    rows = []
    for line in path.read_text().splitlines():
        f = line.split()
        rows.append((f[0], *(float(v) for v in f[1:])))
    return rows


def test_synth_detections_scored_as_the_toolbox_does(release):
    folder = release / "data" / "objectnet3d" / "detections"
    execute_stage("evaluate", release, {"detections.path": str(folder)})
    m = metrics_of(release, "detections")
    det = m["detection"]
    assert det["format"] == "objectnet3d" and det["poses"] == "file"
    assert list(det["per_convention"]) == ["camera"]
    recs = _records_from_annotations(release / "annotations.h5")
    with h5py.File(release / "annotations.h5", "r") as fh:
        test = np.asarray(read_strings(fh["objects/split"])) == "test"
        annotated, fine = fh["objects/viewpoint_annotated"][()], fh["objects/has_viewpoint"][()]
    # the quirks the toolbox reads its own way are there: no viewpoint (ignored), distance 0 (scored)
    assert (test & ~annotated).any() and (test & annotated & ~fine).any()
    per_class = det["per_convention"]["camera"]["per_class"]
    assert sorted(per_class) == sorted(p.name[len("detections_"):-4] for p in folder.glob("detections_*.txt"))
    checked = 0
    for cls, entry in per_class.items():
        want = evaluate_class(recs, cls, _rows_of(folder / f"detections_{cls}.txt"))
        for metric in METRICS:
            got = entry[metric]["mean"]
            if math.isnan(want[metric]):
                assert got is None, (cls, metric)
            else:
                assert got == pytest.approx(want[metric], abs=1e-9), (cls, metric)
                checked += 1
    assert checked >= 4 * 3  # most classes have objects with viewpoints in val
    # the synthetic detector is neither perfect nor useless
    assert 0.2 < det["per_convention"]["camera"]["mean"]["AP"]["mean"] < 1.0


def test_the_data_sets_own_test_set_by_default(release):
    execute_stage("evaluate", release, {"detections.path": str(release / "data/objectnet3d/detections")})
    m = metrics_of(release, "detections")
    with h5py.File(release / "annotations.h5", "r") as fh:
        split = np.asarray(read_strings(fh["objects/split"]))
        fine = fh["objects/has_viewpoint"][()]
    assert m["test_set"]["name"] == "objectnet3d-val"
    assert m["test_set"]["objects"] == int(((split == "test") & fine).sum()) > 0
    with pytest.raises(InputError, match="one of Pascal3D\\+'s; annotations.h5 holds objectnet3d"):
        execute_stage("evaluate", release, {"detections.path": str(release / "data/objectnet3d/detections"),
                                            "test_set": "voc12val-all"})


def test_a_detection_of_an_image_outside_the_split_is_one_line(release, tmp_path):
    (tmp_path / "detections_car.txt").write_text("n09999999_1 1 1 20 20 0.5 0 0 0\n")
    with pytest.raises(InputError) as info:
        execute_stage("evaluate", release, {"detections.path": str(tmp_path), "name": "outside"})
    line = info.value.line()
    assert "'n09999999_1'" in line and "detections_car.txt" in line and "\n" not in line


def _objectnet3d_workdir(tmp_path: Path) -> Path:
    """helpers.evaluate_workdir's constructed work directory (cars with known predictor errors
    5, 10, 40 degrees, buses 2, 50) recorded as an ObjectNet3D one."""
    workdir = make_workdir(tmp_path, trials=1)
    with h5py.File(workdir / "annotations.h5", "a") as fh:
        fh.attrs["dataset"] = "objectnet3d"
        fh.attrs["dataset_classes"] = json.dumps(["bus", "car"])
        fh.attrs["splits"] = json.dumps({"train": "Image_sets/train.txt less the validation share",
                                         "test": "Image_sets/val.txt"})
        fh["objects/viewpoint_annotated"] = np.ones(len(fh["objects/class"]), bool)
    return workdir


def _write_toolbox_rows(folder: Path, rows: dict[str, list[tuple]]) -> None:
    folder.mkdir(exist_ok=True)
    for cls, items in rows.items():
        (folder / f"detections_{cls}.txt").write_text("".join(" ".join(str(v) for v in r) + "\n" for r in items))


def test_a_runs_predictions_on_the_detected_boxes_or_the_files_own_viewpoints(tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate_stage, "PREDICTOR_LOADER", FakePredictor)
    workdir = _objectnet3d_workdir(tmp_path)
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        bbox = fh["objects/bbox"][()]
        truth = np.radians(np.stack([fh[f"objects/{k}"][()] for k in ("azimuth", "elevation", "theta")], 1))
    # the file's viewpoints: the truth exactly (radians)
    rows = {"car": [(f"img00{i}", *bbox[i], s, *truth[i]) for i, s in ((0, 0.9), (1, 0.8), (2, 0.7))],
            "bus": [("img003", *bbox[3], 0.6, *truth[3]), ("img003", 1, 1, 5, 5, 0.95, 0, 0, 0)]}
    _write_toolbox_rows(tmp_path / "dets", rows)
    execute_stage("evaluate", workdir, {"detections.path": str(tmp_path / "dets"), "name": "own"})
    own = metrics_of(workdir, "own")["detection"]["per_convention"]["camera"]["per_class"]
    assert own["car"]["AVP"]["mean"] == pytest.approx(1.0) and own["car"]["AVS"]["mean"] == pytest.approx(1.0)
    # with the run: the fake predictor's poses on the crops of the boxes, errors 5, 10, 40 degrees
    execute_stage("evaluate", workdir, {"run": "fake", "detections.path": str(tmp_path / "dets")})
    m = metrics_of(workdir)
    assert m["test_set"]["name"] == "objectnet3d-val" and m["test_set"]["objects"] == 5
    det = m["detection"]
    assert det["poses"] == "run"
    car = det["per_convention"]["camera"]["per_class"]["car"]
    assert car["AP"]["mean"] == pytest.approx(1.0)
    # right, right, wrong at recall 1/3, 2/3, 1: 1/3 + 1/3 + (2/3) (1/3)
    assert car["AVP"]["mean"] == pytest.approx(8 / 9)
    similarity = [(1 + math.cos(math.radians(e))) / 2 for e in (5.0, 10.0, 40.0)]
    want = (similarity[0] + (similarity[0] + similarity[1]) / 2 + sum(similarity) / 3) / 3
    assert car["AVS"]["mean"] == pytest.approx(want, abs=1e-9)
    bus = det["per_convention"]["camera"]["per_class"]["bus"]
    # the false positive ranks first, then a TP of error 2 over 2 objects: AP = 0.5 * 0.5
    assert bus["AP"]["mean"] == pytest.approx(0.25) and bus["AVP"]["mean"] == pytest.approx(0.25)
    assert bus["objects"] == 2 and car["objects"] == 3 and car["n_detections"] == 3


def test_the_toolbox_format_on_pascal3d_is_one_line(tmp_path):
    workdir = make_workdir(tmp_path, trials=1)
    _write_toolbox_rows(tmp_path / "dets", {"car": [("img000", 1, 1, 9, 9, 0.5, 0, 0, 0)]})
    with pytest.raises(InputError, match="the objectnet3d detections format is the ObjectNet3D toolbox's"):
        execute_stage("evaluate", workdir, {"detections.path": str(tmp_path / "dets"),
                                            "detections.format": "objectnet3d"})
