"""The train stage's held-out monitor: MedErr on sampled crops at the planned steps, equal to an
independent computation from the saved model, and no change to what is trained."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.testing.train_fixtures import write_crops, write_fixture
from posepipe.training.monitor import monitor_steps
from posepipe.training.predict import load_predictor

SMALL = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16],
         "network.bin_delta_width": 8, "epochs": 2, "data.steps_per_epoch": 3, "data.workers": 0,
         "device": "cpu", "loss.k": 4, "data.dictionary": "dictionary.h5", "model": "mg", "loss.warmup_epochs": 0}

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def test_monitor_steps_are_step_zero_every_n_and_the_last():
    assert monitor_steps(2, 3, 2) == {0, 2, 4, 6}
    assert monitor_steps(4, 3, 2) == {0, 4, 6}
    assert monitor_steps(0, 3, 2) == set()


def test_monitor_records_held_out_errors_and_trains_the_same_model(tmp_path):
    outputs = {}
    for every in (0, 2):
        work = tmp_path / str(every)
        write_fixture(work)
        write_crops(work)
        outputs[every] = Path(execute_stage("train", work, values={**SMALL, "monitor.every": every}).output)
    plain, monitored = outputs[0], outputs[2]
    assert (plain / "trial-0/model.pt").read_bytes() == (monitored / "trial-0/model.pt").read_bytes()
    epochs = json.loads((monitored / "trial-0/history.json").read_text())["epochs"]
    assert "monitor" not in json.loads((plain / "trial-0/history.json").read_text())["epochs"][0]
    points = [p for e in epochs for p in e["monitor"]]
    assert [p["step"] for p in points] == [0, 2, 4, 6]
    assert all(0.0 <= p[s] <= 180.0 for p in points for s in ("val", "test"))
    # the last point: the finished model, recomputed here from model.pt and crops.h5 by scipy
    predictor = load_predictor(monitored / "trial-0")
    with h5py.File(tmp_path / "2" / "crops.h5", "r") as fh:
        images, true = fh["images"][()], fh["rotation"][()]
        classes = [c.decode() if isinstance(c, bytes) else c for c in fh["class"][()]]
        splits = np.array([s.decode() if isinstance(s, bytes) else s for s in fh["split"][()]])
    pred = predictor.predict(images, classes)["rotation"]
    angles = np.degrees((Rotation.from_matrix(pred).inv() * Rotation.from_matrix(true)).magnitude())
    for split in ("val", "test"):
        mask = splits == split
        per_class = [np.median(angles[mask & (np.array(classes) == c)]) for c in ("aeroplane", "car")]
        assert points[-1][split] == pytest.approx(np.mean(per_class), abs=1e-3)
    assert points[0]["val"] != points[-1]["val"]  # measured on the network of that step


def test_monitor_samples_objects_per_split_with_the_seed(tmp_path):
    from posepipe.training.monitor import Monitor

    write_crops(tmp_path, per_split={"val": 20, "test": 3})
    a = Monitor(tmp_path / "crops.h5", ["aeroplane", "car"], "camera", 16, ["val", "test"], 7, seed=0)
    b = Monitor(tmp_path / "crops.h5", ["aeroplane", "car"], "camera", 16, ["val", "test"], 7, seed=0)
    c = Monitor(tmp_path / "crops.h5", ["aeroplane", "car"], "camera", 16, ["val", "test"], 7, seed=1)
    every = Monitor(tmp_path / "crops.h5", ["aeroplane", "car"], "camera", 16, ["val", "test"], 0, seed=0)
    assert len(a.samples["val"][0]) == 14 and len(a.samples["test"][0]) == 6  # 7 a class, or all 3
    assert np.bincount(a.samples["val"][1]).tolist() == [7, 7]
    assert len(every.samples["val"][0]) == 40
    assert np.array_equal(a.samples["val"][2], b.samples["val"][2])
    assert not np.array_equal(a.samples["val"][2], c.samples["val"][2])


def test_monitor_without_crops_or_split_is_one_input_error(tmp_path):
    write_fixture(tmp_path)
    with pytest.raises(InputError, match="crops"):
        execute_stage("train", tmp_path, values={**SMALL, "monitor.every": 2})
    write_crops(tmp_path, per_split={"val": 2})
    with pytest.raises(InputError, match="no test crops"):
        execute_stage("train", tmp_path, values={**SMALL, "monitor.every": 2})
    with pytest.raises(InputError, match="unknown split"):
        execute_stage("train", tmp_path, values={**SMALL, "monitor.every": 2, "monitor.splits": ["dev"]})
