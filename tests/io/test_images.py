"""read_image_rgb: colour models converted to RGB, EXIF orientation, clear errors for bad files."""

import cv2
import numpy as np
import pytest
from PIL import Image

from posepipe.core.errors import InputError
from posepipe.io.images import image_info, read_image_rgb


def _rgb(h=30, w=40, seed=0):
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


def test_png_rgb_round_trip_in_rgb_order(tmp_path):
    a = _rgb()
    cv2.imwrite(str(tmp_path / "a.png"), a[:, :, ::-1])  # OpenCV writes BGR
    assert np.array_equal(read_image_rgb(tmp_path / "a.png"), a)


def test_grayscale_becomes_three_equal_channels(tmp_path):
    g = _rgb()[:, :, 0]
    Image.fromarray(g).save(tmp_path / "g.jpg", quality=100)
    assert image_info(tmp_path / "g.jpg").mode == "L"
    out = read_image_rgb(tmp_path / "g.jpg")
    assert out.shape == (30, 40, 3) and out.dtype == np.uint8
    assert np.array_equal(out[:, :, 0], out[:, :, 1]) and np.array_equal(out[:, :, 1], out[:, :, 2])
    assert np.abs(out[:, :, 0].astype(int) - g).mean() < 3


def test_cmyk_jpeg_is_converted_like_pillow(tmp_path):
    a = _rgb()
    Image.fromarray(a).convert("CMYK").save(tmp_path / "c.jpg", quality=95)
    assert image_info(tmp_path / "c.jpg").mode == "CMYK"
    out = read_image_rgb(tmp_path / "c.jpg")
    ref = np.asarray(Image.open(tmp_path / "c.jpg").convert("RGB"))
    assert out.shape == (30, 40, 3)
    assert np.abs(out.astype(int) - ref).mean() < 3


def test_rgba_and_palette_drop_alpha(tmp_path):
    a = _rgb()
    Image.fromarray(np.dstack([a, np.full(a.shape[:2], 128, np.uint8)])).save(tmp_path / "a.png")
    assert np.array_equal(read_image_rgb(tmp_path / "a.png"), a)
    Image.fromarray(a).convert("P").save(tmp_path / "p.gif")
    out = read_image_rgb(tmp_path / "p.gif")
    assert out.shape == (30, 40, 3)


def _exif_rotated(tmp_path, orientation=6):
    a = _rgb(30, 40)
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[0x0112] = orientation
    im.save(tmp_path / "r.jpg", quality=100, exif=exif)
    return a


def test_exif_orientation_is_ignored_like_matlab_imread(tmp_path):
    _exif_rotated(tmp_path, 6)  # 6: a viewer turns it 90 degrees clockwise
    info = image_info(tmp_path / "r.jpg")
    assert info.orientation == 6 and info.oriented_size == (30, 40)
    raw = np.asarray(Image.open(tmp_path / "r.jpg").convert("RGB"))  # PIL ignores EXIF too
    out = read_image_rgb(tmp_path / "r.jpg")
    assert np.array_equal(out, raw)
    assert np.array_equal(read_image_rgb(tmp_path / "r.jpg", expected_size=(40, 30)), raw)
    assert info.size_for(None) == info.size_for((40, 30)) == (40, 30)


def test_exif_orientation_is_applied_when_only_it_matches_the_record(tmp_path):
    _exif_rotated(tmp_path, 6)
    raw = np.asarray(Image.open(tmp_path / "r.jpg").convert("RGB"))
    out = read_image_rgb(tmp_path / "r.jpg", expected_size=(30, 40))  # the record's imgsize (w, h)
    assert np.array_equal(out, np.rot90(raw, k=-1))
    assert image_info(tmp_path / "r.jpg").size_for((30, 40)) == (30, 40)
    assert image_info(tmp_path / "r.jpg").size_for((30, 40), quarter_turns=1) == (40, 30)


def test_quarter_turns_rotate_clockwise(tmp_path):
    a = _rgb()
    cv2.imwrite(str(tmp_path / "a.png"), a[:, :, ::-1])
    out = read_image_rgb(tmp_path / "a.png", quarter_turns=1)
    assert np.array_equal(out, cv2.rotate(a, cv2.ROTATE_90_CLOCKWISE))


@pytest.mark.parametrize("content,message", [(b"", "empty"), (b"not an image at all", "not an image"),
                                             (b"\xff\xd8\xff\xe0garbage", "image")])
def test_bad_files_raise_input_error_naming_the_file(tmp_path, content, message):
    path = tmp_path / "bad.jpg"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message) as info:
        read_image_rgb(path)
    assert str(path) in str(info.value)


def test_missing_file_raises_input_error(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_image_rgb(tmp_path / "nope.jpg")
    with pytest.raises(InputError, match="not found"):
        image_info(tmp_path / "nope.jpg")


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_rgb_comes_straight_from_the_decoder_the_same_bytes(tmp_path, suffix, monkeypatch):
    """OpenCV decodes straight to RGB (no conversion of the whole photo after it): the bytes of
    its BGR decode (cv2.imread) with the channels swapped, with cv2.cvtColor out of reach."""
    import cv2

    from posepipe.io import images

    if images._IMREAD_COLOR_RGB is None:
        pytest.skip("this OpenCV has no IMREAD_COLOR_RGB (before 4.10)")
    rng = np.random.default_rng(7)
    smooth = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (64, 48), interpolation=cv2.INTER_CUBIC)
    path = tmp_path / f"photo{suffix}"
    assert cv2.imwrite(str(path), smooth)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)

    def no_conversion(*args, **kwargs):
        raise AssertionError("the photo was converted after decoding")

    monkeypatch.setattr(images.cv2, "cvtColor", no_conversion)
    rgb = read_image_rgb(path)
    np.testing.assert_array_equal(rgb, bgr[:, :, ::-1])
