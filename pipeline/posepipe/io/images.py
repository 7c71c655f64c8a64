"""Reading dataset images as RGB uint8, whatever their colour model and orientation.

Convention: arrays are ``(H, W, 3)`` uint8 in RGB order (decoded so by OpenCV itself, its
    ``IMREAD_COLOR_RGB``: the bytes of its BGR decode with the channels swapped).
Convention: grayscale, palette, grayscale+alpha, RGBA and CMYK/YCCK JPEGs are converted to
    RGB (never dropped); alpha is discarded.
Convention: orientation. The stored pixels are returned as they are, EXIF orientation tag
    ignored, because Pascal3D+ was annotated in MATLAB, whose ``imread`` ignores it (and so do
    the toolkit's boxes). Only when ``expected_size`` (the annotation's ``imgsize``,
    ``(width, height)``) disagrees with the stored size and equals the EXIF-oriented size is the
    EXIF orientation applied: the annotation was then made on the turned image.
    ``quarter_turns`` rotates the result clockwise by 90-degree steps after that (the manifest's
    list of known rotated images).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from posepipe.core.errors import InputError

_HINT = "replace the file with the dataset's original, or remove its record"


@dataclass(frozen=True)
class ImageInfo:
    """Header facts of an image file (no pixel decoding).

    ``width``/``height``: the stored pixel size; ``oriented_size``: ``(width, height)`` after
    the EXIF orientation; ``mode``: PIL's colour mode (``L``, ``RGB``, ``CMYK``, ...);
    ``orientation``: the EXIF tag value (1 = none).
    """

    width: int
    height: int
    mode: str
    orientation: int

    @property
    def transposed(self) -> bool:
        return self.orientation in (5, 6, 7, 8)

    @property
    def oriented_size(self) -> tuple[int, int]:
        return (self.height, self.width) if self.transposed else (self.width, self.height)

    def size_for(self, expected_size: tuple[int, int] | None = None, quarter_turns: int = 0) -> tuple[int, int]:
        """``(width, height)`` of what :func:`read_image_rgb` returns with these arguments."""
        size = (self.width, self.height)
        if expected_size is not None:
            want = (int(expected_size[0]), int(expected_size[1]))
            if size != want and size[::-1] == want and self.oriented_size == want:
                size = want
        return size[::-1] if int(quarter_turns) % 2 else size


def _check_file(path: Path) -> None:
    try:
        size = os.stat(path).st_size
    except FileNotFoundError:
        raise InputError("image not found", path=path, hint="check --root and the record's filename") from None
    except OSError as exc:
        raise InputError(f"cannot read image: {exc.strerror}", path=path) from None
    if size == 0:
        raise InputError("image file is empty (0 bytes)", path=path, hint=_HINT)


def image_info(path: Path | str) -> ImageInfo:
    """Size, colour mode and EXIF orientation from the file header (fast: no decoding)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    _check_file(path)
    try:
        with Image.open(path) as im:
            orientation = 1
            try:
                orientation = int(im.getexif().get(0x0112, 1) or 1)
            except Exception:  # a damaged EXIF block is not a damaged image
                orientation = 1
            return ImageInfo(int(im.width), int(im.height), str(im.mode), orientation if 1 <= orientation <= 8 else 1)
    except UnidentifiedImageError:
        raise InputError("not an image file (unknown format)", path=path, hint=_HINT) from None
    except OSError as exc:
        raise InputError(f"cannot read image header: {exc}", path=path, hint=_HINT) from None


# OpenCV 4.10 on: the decoder writes RGB itself (libjpeg-turbo's and libpng's own output order),
# the same bytes as its BGR with the channels swapped, without a pass over the whole photo after it
_IMREAD_COLOR_RGB: int | None = getattr(cv2, "IMREAD_COLOR_RGB", None)


def _decode(path: Path, flags: int) -> np.ndarray:
    """Decode ``path`` to RGB with OpenCV (``flags``: ``IMREAD_COLOR``, with or without
    ``IMREAD_IGNORE_ORIENTATION``); PIL where OpenCV cannot."""
    data = np.fromfile(path, dtype=np.uint8)
    if _IMREAD_COLOR_RGB is not None:
        flags = (flags & ~cv2.IMREAD_COLOR) | _IMREAD_COLOR_RGB
    image = cv2.imdecode(data, flags)
    if image is None:
        return _decode_with_pil(path, apply_exif=not (flags & cv2.IMREAD_IGNORE_ORIENTATION))
    if _IMREAD_COLOR_RGB is not None:
        return image
    # BGR to RGB; the same bytes as image[:, :, ::-1], without numpy's slow strided copy of it
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _decode_with_pil(path: Path, apply_exif: bool) -> np.ndarray:
    """Fallback for what OpenCV cannot decode (some GIF/palette files)."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            oriented = ImageOps.exif_transpose(im) if apply_exif else im
            return np.asarray(oriented.convert("RGB"))
    except UnidentifiedImageError:
        raise InputError("not an image file (unknown format)", path=path, hint=_HINT) from None
    except OSError as exc:
        raise InputError(f"cannot decode image: {exc}", path=path, hint=_HINT) from None


def read_image_rgb(path: Path | str, expected_size: tuple[int, int] | None = None,
                   quarter_turns: int = 0) -> np.ndarray:
    """Decode an image file to ``(H, W, 3)`` uint8 RGB.

    Convention: see the module docstring (colour models, EXIF orientation, ``expected_size`` as
    ``(width, height)``, ``quarter_turns`` clockwise). Raises :class:`InputError` naming the file
    for a missing, empty, truncated or non-image file.
    """
    path = Path(path)
    _check_file(path)
    # IMREAD_COLOR: grayscale, palette and CMYK are converted to 3 channels by the decoder.
    image = _decode(path, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if expected_size is not None:
        want = (int(expected_size[0]), int(expected_size[1]))
        got = (image.shape[1], image.shape[0])
        if got != want and (got[1], got[0]) == want:
            oriented = _decode(path, cv2.IMREAD_COLOR)  # the EXIF orientation applied
            if (oriented.shape[1], oriented.shape[0]) == want:
                image = oriented
    turns = int(quarter_turns) % 4
    if turns:
        image = np.rot90(image, k=-turns)
    return np.ascontiguousarray(image)


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """uint8 (N, S, S, 3) -> (N, size, size, 3) with OpenCV (area when shrinking, linear else)."""
    images = np.asarray(images)
    if images.shape[1] == size and images.shape[2] == size:
        return images
    shrink = images.shape[1] > size
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return np.stack([cv2.resize(im, (size, size), interpolation=interp) for im in images])


def mirror_where(images: np.ndarray, mirrored) -> np.ndarray:
    """``images`` (n, H, W, C) with those where ``mirrored`` (n,) mirrored horizontally
    (``x -> W - 1 - x``), in place; returns ``images``."""
    for k in np.flatnonzero(np.asarray(mirrored, dtype=bool)):
        cv2.flip(images[k], 1, dst=images[k])
    return images
