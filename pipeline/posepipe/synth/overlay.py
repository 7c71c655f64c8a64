"""Render-for-CNN's crop (``crop_gray.m``) and background overlay (``overlay_background.m``).

:func:`crop_box` cuts a render to its silhouette box stretched by a truncation
``(left, right, top, bottom)``; :func:`overlay` puts the crop over a background: with
probability ``cluttered_ratio`` (0.8) a random window of a random image of a background folder
(:func:`index_backgrounds`; images smaller than the crop and grey images are never drawn), else
one random grey; alpha compositing ``rgb * a + background * (1 - a)``, ``a = alpha / 255``,
rounded as MATLAB's ``uint8`` rounds.

Convention: images are uint8, (H, W, 4) RGBA renders with straight (not premultiplied) colour
    and (H, W, 3) RGB results; boxes are written as ``crop_gray.m`` computes them, 1-based and
    inclusive (``top, bottom, left, right``), and applied as the 0-based half-open slices
    ``[top - 1, bottom)``, ``[left - 1, right)``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from posepipe.core.errors import InputError
from posepipe.io.images import image_info, read_image_rgb

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")
# PIL modes MATLAB's imread returns as H x W x 3 (or more) arrays: the colour images
COLOUR_MODES = ("RGB", "RGBA", "RGBX", "CMYK", "YCbCr", "LAB", "HSV")


def matlab_round(x) -> np.ndarray:
    """MATLAB's ``round``: halves away from zero."""
    x = np.asarray(x, dtype=np.float64)
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def silhouette_box(alpha: np.ndarray) -> tuple[int, int, int, int] | None:
    """``(top, bottom, left, right)`` (1-based, inclusive) of the pixels with alpha > 0; None when
    there are none (``crop_gray.m`` then fails and Render-for-CNN writes no image)."""
    rows = np.flatnonzero(alpha.any(axis=1))
    cols = np.flatnonzero(alpha.any(axis=0))
    if not len(rows):
        return None
    return int(rows[0]) + 1, int(rows[-1]) + 1, int(cols[0]) + 1, int(cols[-1]) + 1


def crop_box(alpha: np.ndarray, truncation: tuple[float, float, float, float]) -> tuple[int, int, int, int] | None:
    """``crop_gray.m``: the silhouette box, each side moved by its fraction of the box's width
    (left, right) or height (top, bottom), clipped to the image; a side pair that crosses over
    keeps the silhouette's. Returns ``(top, bottom, left, right)``, 1-based inclusive."""
    box = silhouette_box(alpha)
    if box is None:
        return None
    top, bottom, left, right = box
    nr, nc = alpha.shape
    width, height = right - left + 1, bottom - top + 1
    dx1, dx2, dy1, dy2 = (width * truncation[0], width * truncation[1], height * truncation[2],
                          height * truncation[3])
    new_left = min(max(1.0, left + dx1), nc)
    new_right = min(max(1.0, right + dx2), nc)
    if new_left > new_right:
        new_left, new_right = left, right
    new_top = min(max(1.0, top + dy1), nr)
    new_bottom = min(max(1.0, bottom + dy2), nr)
    if new_top > new_bottom:
        new_top, new_bottom = top, bottom
    return (int(matlab_round(new_top)), int(matlab_round(new_bottom)), int(matlab_round(new_left)),
            int(matlab_round(new_right)))


def crop(rgba: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """The pixels of a 1-based inclusive ``(top, bottom, left, right)`` box."""
    top, bottom, left, right = box
    return np.ascontiguousarray(rgba[top - 1:bottom, left - 1:right])


def composite(rgba: np.ndarray, background: np.ndarray | float) -> np.ndarray:
    """``uint8(rgb .* a + background .* (1 - a))``, ``a = alpha / 255``; ``background`` (H, W, 3)
    or a scalar grey (float)."""
    alpha = rgba[:, :, 3]
    back = np.broadcast_to(np.asarray(background, dtype=np.float64), rgba.shape[:2] + (3,))
    out = np.clip(np.floor(back + 0.5), 0, 255).astype(np.uint8)  # alpha 0: the background, rounded
    solid = alpha == 255
    out[solid] = rgba[:, :, :3][solid]
    edge = (alpha > 0) & ~solid  # only these need the blend (values >= 0: rounding is floor(x + 0.5))
    if edge.any():
        a = alpha[edge].astype(np.float64)[:, None] / 255.0
        mixed = rgba[:, :, :3][edge].astype(np.float64) * a + back[edge] * (1.0 - a)
        out[edge] = np.clip(np.floor(mixed + 0.5), 0, 255).astype(np.uint8)
    return out


# --------------------------------------------------------------------------- the background folder

@dataclass(frozen=True)
class BackgroundIndex:
    """The colour images of a background folder, sorted by relative path, with their sizes;
    ``grey``: how many images were left out as grey (one channel, palette, ...)."""

    folder: str
    names: tuple[str, ...]
    widths: np.ndarray
    heights: np.ndarray
    grey: int
    digest: str

    def __len__(self) -> int:
        return len(self.names)


def _image_files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())


@lru_cache(maxsize=4)
def index_backgrounds(folder: str) -> BackgroundIndex:
    """Every JPEG / PNG below ``folder`` (recursively) read by its header once a process.
    Raises one :class:`InputError` line naming the folder when it holds no colour image, or
    naming the file whose header cannot be read."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError("background folder not found", path=root, hint="--backgrounds takes a folder of JPEG/PNG")
    names, widths, heights, grey = [], [], [], 0
    for rel in _image_files(root):
        info = image_info(root / rel)
        if info.mode not in COLOUR_MODES:
            grey += 1
            continue
        names.append(rel)
        widths.append(info.width)
        heights.append(info.height)
    if not names:
        found = f"only grey images ({grey})" if grey else "no JPEG or PNG image"
        raise InputError(f"background folder has {found}", path=root,
                         hint="--backgrounds takes a folder of colour JPEG/PNG images, e.g. SUN2012's JPEGImages")
    h = hashlib.sha256()
    for rel, w, ht in zip(names, widths, heights):
        h.update(f"{rel}\0{w}\0{ht}\n".encode())
    return BackgroundIndex(str(root), tuple(names), np.array(widths), np.array(heights), grey, h.hexdigest())


def background_window(index: BackgroundIndex, rng: np.random.Generator, width: int,
                      height: int) -> tuple[np.ndarray, bool]:
    """A ``height x width`` window of a random image at least that large, at a random place
    (``overlay_background.m`` draws images until one is large enough and in colour: the same
    as a uniform draw among those). Returns ``(RGB window, scaled)``; ``scaled`` is True when no
    image is large enough (Render-for-CNN never finishes then): a random image is scaled up
    to cover the window instead."""
    fits = np.flatnonzero((index.widths >= width) & (index.heights >= height))
    scaled = not len(fits)
    pick = int(rng.integers(len(index))) if scaled else int(fits[rng.integers(len(fits))])
    image = read_image_rgb(Path(index.folder) / index.names[pick])
    if scaled:
        factor = max(width / image.shape[1], height / image.shape[0])
        size = (max(width, int(np.ceil(image.shape[1] * factor))), max(height, int(np.ceil(image.shape[0] * factor))))
        image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
    bh, bw = image.shape[:2]
    y = int(rng.integers(bh - height + 1))
    x = int(rng.integers(bw - width + 1))
    return image[y:y + height, x:x + width], scaled


def overlay(rgba: np.ndarray, rng: np.random.Generator, cluttered_ratio: float, index: BackgroundIndex | None,
            procedural=None) -> tuple[np.ndarray, bool]:
    """``overlay_background.m`` on one crop: ``(RGB uint8, scaled background)``.

    Plain (probability ``1 - cluttered_ratio``): one grey ``U(0, 1) * 255``. Cluttered: a window
    of a background image (:func:`background_window`), or, without a background folder,
    ``procedural(rng, width, height)`` (float RGB in [0, 1], posepipe's cluttered images).
    """
    height, width = rgba.shape[:2]
    if rng.uniform() > cluttered_ratio:
        return composite(rgba, rng.uniform() * 255.0), False
    if index is None:
        return composite(rgba, procedural(rng, width, height) * 255.0), False
    window, scaled = background_window(index, rng, width, height)
    return composite(rgba, window), scaled
