"""posepipe.synth.overlay: crop_gray.m and overlay_background.m, against Render-for-CNN's own demo
outputs (../shared/renderforcnn) and by hand."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.synth.overlay import (
    background_window,
    composite,
    crop,
    crop_box,
    index_backgrounds,
    matlab_round,
    overlay,
    silhouette_box,
)
from posepipe.synth.scene import encode_jpeg

from helpers.paths import SHARED

DEMO = SHARED / "renderforcnn" / "demo_render"
REFERENCE = DEMO / "ref_output"


def read_rgba(path: Path) -> np.ndarray:
    bgra = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGBA)


@pytest.fixture
def reference() -> dict[str, np.ndarray]:
    if not (REFERENCE / "demo_images" / "chair001" / "demo_img.png").is_file():
        pytest.skip("../shared/renderforcnn is absent")
    return {"render": read_rgba(REFERENCE / "demo_images" / "chair001" / "demo_img.png"),
            "crop": read_rgba(REFERENCE / "demo_images_cropped" / "chair001" / "demo_img.png")}


def truncation_lines() -> list[tuple[float, ...]]:
    return [tuple(float(v) for v in line.split()) for line in (DEMO / "sample_truncations.txt").read_text().splitlines()
            if line.strip()]


def test_crop_of_the_reference_render_is_render_for_cnns_crop_exactly(reference):
    """crop_gray.m with the demo's fourth truncation line (top + 20 %) gives its 253 x 280 crop
    pixel for pixel; the other lines give other sizes."""
    shapes = []
    for line in truncation_lines():
        cut = crop(reference["render"], crop_box(reference["render"][:, :, 3], line))
        shapes.append(cut.shape)
        if line == (0.0, 0.0, 0.2, 0.0):
            assert np.array_equal(cut, reference["crop"])
    assert shapes.count(reference["crop"].shape) == 1


def test_overlay_of_the_reference_crop_is_render_for_cnns_jpeg_byte_for_byte(reference):
    """overlay_background.m put the crop over a window of one of the 20 SUN2012 images: found by
    template matching on the background pixels, the same window composited and written at JPEG
    quality 75 gives the reference file's bytes."""
    expected = (REFERENCE / "demo_images_cropped_bkg_overlaid" / "chair001" / "demo_img.jpg").read_bytes()
    target = cv2.cvtColor(cv2.imdecode(np.frombuffer(expected, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    rgba = reference["crop"]
    mask = np.repeat((rgba[:, :, 3] == 0).astype(np.float32)[:, :, None], 3, axis=2)
    best = None
    for path in sorted((DEMO / "sample_bkg_images").glob("*.jpg")):
        image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        if image.shape[0] < rgba.shape[0] or image.shape[1] < rgba.shape[1]:
            continue
        scores = cv2.matchTemplate(image.astype(np.float32), target.astype(np.float32), cv2.TM_SQDIFF, mask=mask)
        score, _, (x, y), _ = cv2.minMaxLoc(scores)
        if best is None or score < best[0]:
            best = (score, image[y:y + rgba.shape[0], x:x + rgba.shape[1]])
    assert best is not None
    assert encode_jpeg(composite(rgba, best[1]), 75) == expected


def test_crop_box_by_hand():
    alpha = np.zeros((20, 30), np.uint8)
    alpha[5:15, 10:20] = 255  # rows 6..15, columns 11..20 (1-based)
    assert silhouette_box(alpha) == (6, 15, 11, 20)
    assert crop_box(alpha, (0, 0, 0, 0)) == (6, 15, 11, 20)
    # left cut in by 25 % of the width 10 (2.5, rounded away from zero: 13.5 -> 14), bottom out by 50 %
    assert crop_box(alpha, (0.25, 0, 0, 0.5)) == (6, 20, 14, 20)
    # clipped to the image; a pair that crosses over keeps the silhouette's sides
    assert crop_box(alpha, (-5.0, 5.0, 0, 0)) == (6, 15, 1, 30)
    assert crop_box(alpha, (0.9, -0.9, 0, 0)) == (6, 15, 11, 20)
    assert crop_box(np.zeros((4, 4), np.uint8), (0, 0, 0, 0)) is None
    assert matlab_round([0.5, 1.5, 2.5, -0.5]).tolist() == [1, 2, 3, -1]


def test_composite_rounds_like_matlab_uint8_and_uses_straight_alpha():
    rgba = np.array([[[200, 100, 0, 255], [200, 100, 0, 0], [201, 101, 1, 128]]], np.uint8)
    out = composite(rgba, 50.0)
    a = 128 / 255
    assert out[0, 0].tolist() == [200, 100, 0] and out[0, 1].tolist() == [50, 50, 50]
    assert out[0, 2].tolist() == [int(np.floor(c * a + 50 * (1 - a) + 0.5)) for c in (201, 101, 1)]


def write_image(path: Path, width: int, height: int, grey: bool = False, value: int = 90) -> None:
    image = np.full((height, width) if grey else (height, width, 3), value, np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)


def test_background_index_keeps_colour_images_and_refuses_a_folder_without_any(tmp_path):
    write_image(tmp_path / "bg" / "a.jpg", 40, 30)
    write_image(tmp_path / "bg" / "sub" / "b.png", 20, 50)
    write_image(tmp_path / "bg" / "grey.jpg", 90, 90, grey=True)
    (tmp_path / "bg" / "notes.txt").write_text("not an image")
    index = index_backgrounds(str(tmp_path / "bg"))
    assert index.names == ("a.jpg", "sub/b.png") and index.grey == 1
    assert index.widths.tolist() == [40, 20] and index.heights.tolist() == [30, 50]
    write_image(tmp_path / "grey-only" / "g.jpg", 9, 9, grey=True)
    for folder, why in (("grey-only", r"only grey images \(1\)"), ("empty", "no JPEG or PNG")):
        (tmp_path / folder).mkdir(exist_ok=True)
        with pytest.raises(InputError, match=why) as info:
            index_backgrounds(str(tmp_path / folder))
        assert str(tmp_path / folder) in info.value.line() and "\n" not in info.value.line()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "x.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="x.jpg"):
        index_backgrounds(str(tmp_path / "broken"))


def test_background_windows_come_from_images_large_enough_or_are_scaled_up(tmp_path):
    write_image(tmp_path / "bg" / "big.jpg", 60, 50, value=200)
    write_image(tmp_path / "bg" / "small.jpg", 10, 10, value=20)
    index = index_backgrounds(str(tmp_path / "bg"))
    for i in range(20):
        window, scaled = background_window(index, np.random.default_rng(i), 30, 40)
        assert window.shape == (40, 30, 3) and not scaled and abs(int(window.mean()) - 200) <= 2
    window, scaled = background_window(index, np.random.default_rng(0), 100, 80)
    assert window.shape == (80, 100, 3) and scaled


def test_the_cluttered_share_is_the_ratio(tmp_path):
    write_image(tmp_path / "bg" / "big.jpg", 60, 50, value=200)
    index = index_backgrounds(str(tmp_path / "bg"))
    rgba = np.zeros((8, 8, 4), np.uint8)  # all background
    greys = 0
    for i in range(2000):
        out, _ = overlay(rgba, np.random.default_rng([5, i]), 0.8, index)
        greys += int(abs(int(out.mean()) - 200) > 3)
    assert abs(greys / 2000 - 0.2) < 0.03
    out, _ = overlay(rgba, np.random.default_rng(0), 1.0, None, procedural=lambda rng, w, h: np.full((h, w, 3), 0.5))
    assert out.tolist() == np.full((8, 8, 3), 128).tolist()
