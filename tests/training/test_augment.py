"""2D augmentation of training batches: shifts and colour jitter against OpenCV and torchvision,
the parameters' draws, and the train stage with augmentation on (determinism, bad values)."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchvision.transforms.v2 import functional as TF

from posepipe.core.errors import ManifestError
from posepipe.core.executor import execute_stage
from posepipe.testing.train_fixtures import write_fixture
from posepipe.training.augment import (
    AugmentConfig,
    AugmentParams,
    apply_augmentation,
    identity_params,
    rows_of_categories,
    sample_augmentation,
    shift_images,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def _images(n=4, size=12, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).random((n, 3, size, size), dtype=np.float32))


@settings(max_examples=40, deadline=None)
@given(dx=st.integers(-7, 7), dy=st.integers(-7, 7), seed=st.integers(0, 1000))
def test_shift_is_opencvs_translation_with_replicated_edges(dx, dy, seed):
    images = _images(2, 10, seed)
    out = shift_images(images, torch.tensor([[dx, dy], [0, 0]]))
    hwc = images[0].permute(1, 2, 0).numpy()
    oracle = cv2.warpAffine(hwc, np.float32([[1, 0, dx], [0, 1, dy]]), (10, 10), flags=cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_REPLICATE)
    np.testing.assert_array_equal(out[0].permute(1, 2, 0).numpy(), oracle)
    assert torch.equal(out[1], images[1])


def test_positive_shift_moves_the_content_right_and_down():
    image = torch.zeros(1, 3, 8, 8)
    image[0, :, 2, 3] = 1.0  # a bright pixel at row 2, column 3
    out = shift_images(image, torch.tensor([[2, 1]]))
    assert out[0, 0].nonzero().tolist() == [[3, 5]]


def test_colour_jitter_is_torchvisions_adjustments_in_order():
    images = _images(5, 9, seed=3)
    params = AugmentParams(torch.zeros(5, 2, dtype=torch.int64), torch.tensor([0.6, 1.0, 1.4, 0.9, 1.2]),
                           torch.tensor([1.3, 0.7, 1.0, 0.5, 1.1]), torch.tensor([0.8, 1.5, 1.2, 1.0, 0.6]))
    out = apply_augmentation(images, params)
    for i in range(5):
        expected = TF.adjust_brightness(images[i], float(params.brightness[i]))
        expected = TF.adjust_contrast(expected, float(params.contrast[i]))
        expected = TF.adjust_saturation(expected, float(params.saturation[i]))
        torch.testing.assert_close(out[i], expected, rtol=0, atol=2e-6)
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0


def test_identity_parameters_change_nothing():
    images = _images()
    assert apply_augmentation(images, identity_params(4)) is images
    zero = sample_augmentation(AugmentConfig(), 4, torch.Generator().manual_seed(0))
    assert apply_augmentation(images, zero) is images
    assert not AugmentConfig().active and AugmentConfig(shift=1).active


def test_draws_stay_in_their_ranges_and_cover_every_shift():
    config = AugmentConfig(shift=3, brightness=0.2, contrast=0.4, saturation=0.1)
    p = sample_augmentation(config, 5000, torch.Generator().manual_seed(1))
    assert set(p.shift.unique().tolist()) == set(range(-3, 4))
    for factors, b in ((p.brightness, 0.2), (p.contrast, 0.4), (p.saturation, 0.1)):
        assert float(factors.min()) >= 1 - b and float(factors.max()) <= 1 + b
        assert float(factors.min()) < 1 - 0.9 * b and float(factors.max()) > 1 + 0.9 * b


def test_same_seed_same_draws_and_one_range_does_not_move_the_others():
    a = sample_augmentation(AugmentConfig(shift=2, contrast=0.3), 50, torch.Generator().manual_seed(7))
    b = sample_augmentation(AugmentConfig(shift=2, contrast=0.3), 50, torch.Generator().manual_seed(7))
    c = sample_augmentation(AugmentConfig(shift=2, contrast=0.3, brightness=0.5), 50, torch.Generator().manual_seed(7))
    assert torch.equal(a.shift, b.shift) and torch.equal(a.contrast, b.contrast)
    assert torch.equal(a.shift, c.shift) and torch.equal(a.contrast, c.contrast)
    assert torch.all(a.brightness == 1) and not torch.all(c.brightness == 1)


def test_every_process_takes_its_categories_rows_of_the_whole_batch():
    whole = rows_of_categories(list(range(5)), 4)
    assert torch.equal(whole, torch.arange(20))
    rank0, rank1 = rows_of_categories([0, 2, 4], 4), rows_of_categories([1, 3], 4)
    assert rank0.tolist() == [0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19]
    assert sorted(rank0.tolist() + rank1.tolist()) == whole.tolist()


# --------------------------------------------------------------------------- the train stage

SMALL = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16],
         "network.bin_delta_width": 8, "epochs": 1, "data.steps_per_epoch": 2, "data.workers": 0,
         "device": "cpu", "loss.k": 4, "model": "mg"}
AUGMENTED = {"augment.shift": 3, "augment.brightness": 0.3, "augment.contrast": 0.3, "augment.saturation": 0.3}


def _model_bytes(work: Path, values: dict) -> bytes:
    write_fixture(work)
    return (Path(execute_stage("train", work, values=values).output) / "trial-0" / "model.pt").read_bytes()


def test_augmented_training_is_deterministic_and_differs_from_plain(tmp_path):
    plain = _model_bytes(tmp_path / "plain", SMALL)
    one = _model_bytes(tmp_path / "a", {**SMALL, **AUGMENTED})
    two = _model_bytes(tmp_path / "b", {**SMALL, **AUGMENTED})
    assert one == two
    assert one != plain
    # only the shift, or only colour: each one alone changes the model as well
    assert _model_bytes(tmp_path / "shift", {**SMALL, "augment.shift": 3}) not in (plain, one)


@pytest.mark.parametrize("key, value", [("augment.brightness", 1.5), ("augment.shift", -1),
                                        ("augment.saturation", -0.1)])
def test_bad_augmentation_ranges_are_manifest_errors(tmp_path, key, value):
    write_fixture(tmp_path)
    with pytest.raises(ManifestError, match=key.replace(".", r"\.")):
        execute_stage("train", tmp_path, values={**SMALL, key: value})
    assert not (tmp_path / "runs").exists()


def test_runs_made_before_the_augment_table_existed_stay_up_to_date():
    """The train stage's defaults of ``[augment]`` are its neutral values (``Stage.neutral``): the
    cache key of a default run is the key it had before the table existed."""
    from posepipe.core.manifest import effective_manifest, key_manifest
    from posepipe.core.registry import load

    stage = load("train")
    manifest = effective_manifest(stage, {"model": "mg+"})
    assert {f"augment.{k}": v for k, v in manifest["augment"].items()} == \
        {k: v for k, v in stage.neutral.items() if k.startswith("augment.")}
    assert "augment" not in key_manifest(manifest, stage.neutral)
    assert key_manifest({**manifest, "augment": {**manifest["augment"], "shift": 2}}, stage.neutral)["augment"] == \
        {"shift": 2}


def test_cli_flags_set_the_augment_table_and_bad_values_are_one_line(tmp_path):
    from click.testing import CliRunner

    from posepipe.cli.app import main

    write_fixture(tmp_path)
    args = ["train", "mg", "--workdir", str(tmp_path), "--backbone", "small", "--image-size", "16", "--epochs", "1",
            "--steps-per-epoch", "1", "--workers", "0", "--device", "cpu", "--k", "4", "--show-manifest"]
    shown = CliRunner().invoke(main, args + ["--shift", "3", "--brightness", "0.2", "--contrast", "0.1",
                                             "--saturation", "0.3"])
    assert shown.exit_code == 0, shown.output
    assert '"shift": 3' in shown.output and '"brightness": 0.2' in shown.output
    assert '"contrast": 0.1' in shown.output and '"saturation": 0.3' in shown.output
    bad = CliRunner().invoke(main, args + ["--brightness", "2"])
    assert bad.exit_code != 0 and "Traceback" not in bad.output
    assert bad.output.strip().splitlines()[-1] == \
        "posepipe: error: command line: key 'augment.brightness' must be <= 1, got 2.0"
