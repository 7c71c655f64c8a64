"""posepipe.training.predict: the API the evaluate stage uses, and a model that overfits 20 samples."""

from pathlib import Path

import h5py
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.geometry import so3 as geo
from posepipe.testing.train_fixtures import write_fixture
from posepipe.training.predict import load_predictor

SMALL = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [64, 32],
         "network.bin_delta_width": 8, "epochs": 1, "data.steps_per_epoch": 2, "data.workers": 0,
         "device": "cpu", "loss.k": 4, "data.dictionary": "dictionary.h5"}


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def images_and_rotations(workdir: Path, name: str, column: str, rotation="rotation"):
    with h5py.File(workdir / name, "r") as fh:
        return fh[column][()], [c.decode() for c in fh["class"][()]], fh[rotation][()]


def test_re_overfits_20_fixture_samples(tmp_path):
    write_fixture(tmp_path, classes=("car",), rendered_per_class=10, real_per_class=10, size=32)
    v = {**SMALL, "model": "re", "data.per_category": 10, "data.steps_per_epoch": 100, "optim.lr": 3e-3,
         "optim.lr_decay": 1.0}
    run = Path(execute_stage("train", tmp_path, values=v).output)
    predictor = load_predictor(run / "trial-0")
    errors = []
    for name, column in (("rendered.h5", "images"), ("jitter.h5", "patches")):
        images, classes, rotations = images_and_rotations(tmp_path, name, column)
        out = predictor.predict(images, classes, batch_size=7)
        errors += list(np.degrees(geo.rotmat_geodesic_distance(out["rotation"], rotations)))
    assert len(errors) == 20
    assert np.median(errors) < 10.0, np.round(errors, 1)


@pytest.mark.parametrize("model", ["c", "mg+", "mr", "rg"])
def test_predictor_api(tmp_path, model):
    write_fixture(tmp_path)
    run = Path(execute_stage("train", tmp_path, values={**SMALL, "model": model, "convention": "camera"}).output)
    p = load_predictor(run / "trial-0", device="cpu")
    assert p.image_size == 16 and p.convention == "camera" and p.classes == ["aeroplane", "car"]
    images, classes, _ = images_and_rotations(tmp_path, "rendered.h5", "images")
    out = p.predict(images, classes, batch_size=5)
    r = out["rotation"]
    assert r.shape == (len(images), 3, 3) and r.dtype == np.float64
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    if model == "rg":
        assert out["probabilities"] is None
    else:
        assert out["probabilities"].shape == (len(images), 4)
        np.testing.assert_allclose(out["probabilities"].sum(1), 1.0, atol=1e-9)
    if model == "c":  # a classification model predicts one of its category's key poses
        centers = p.network.centers.double().numpy()
        best = out["probabilities"].argmax(1)
        cat = np.array([p.classes.index(c) for c in classes])
        np.testing.assert_allclose(r, geo.rotvec_to_rotmat(centers[cat, best]), atol=1e-6)
    # batch size and input size do not change the answer (resized as in training)
    again = p.predict(images[:3], classes[:3], batch_size=64)["rotation"]
    np.testing.assert_allclose(again, r[:3], atol=1e-6)


def test_predictor_bad_input(tmp_path):
    with pytest.raises(InputError, match="no model.pt"):
        load_predictor(tmp_path)
    write_fixture(tmp_path)
    run = Path(execute_stage("train", tmp_path, values={**SMALL, "model": "rg"}).output)
    p = load_predictor(run / "trial-0")
    images, classes, _ = images_and_rotations(tmp_path, "rendered.h5", "images")
    with pytest.raises(InputError, match="not trained on class 'sofa'"):
        p.predict(images[:1], ["sofa"])
    with pytest.raises(InputError, match="uint8"):
        p.predict(images[:2].astype(np.float32), classes[:2])
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "model.pt").write_bytes(b"junk")
    with pytest.raises(InputError, match="cannot read the model"):
        load_predictor(tmp_path / "junk")


def test_paper_convention_run_records_the_paper_convention(tmp_path):
    write_fixture(tmp_path, convention="paper")
    run = Path(execute_stage("train", tmp_path, values={**SMALL, "model": "mg", "convention": "paper"}).output)
    p = load_predictor(run / "trial-0")
    assert p.convention == "paper"


def test_a_run_of_another_width_loads_back_at_its_width_and_older_models_at_32(tmp_path):
    import torch
    from torch import nn

    from posepipe.models.network import PoseNetwork

    write_fixture(tmp_path)
    run = Path(execute_stage("train", tmp_path, values={**SMALL, "model": "mg+", "network.width": 16}).output)
    p = load_predictor(run / "trial-0", device="cpu")
    assert [m.out_channels for m in p.network.backbone if isinstance(m, nn.Conv2d)] == [16, 32, 64, 64]
    saved = torch.load(run / "trial-0" / "model.pt", weights_only=False)
    assert saved["config"]["width"] == 16
    older = {key: value for key, value in saved["config"].items() if key != "width"}  # saved before the key
    assert [m.out_channels for m in PoseNetwork(older).backbone if isinstance(m, nn.Conv2d)] == [32, 64, 128, 128]
