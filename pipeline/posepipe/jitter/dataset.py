"""Jittered patches for training: one warp of the source photo per sample, made on the fly.

``warp_patch`` makes a patch from a source image and a homography (one warp);
``sample_patch`` is the one place where a ``jitter.h5`` sample's patch is made (a flipped
sample is the mirror of its unflipped warp); the ``jitter --materialize`` stage,
:class:`JitterSource` and the preview all call it, so lazy and materialised patches are the
same bytes.

Convention: homographies map 0-based source-image pixel centres to 0-based patch pixel
    centres (flip included), as ``cv2.warpPerspective`` expects; images are uint8 RGB.

:class:`JitterSource` is safe in ``torch.utils.data.DataLoader`` workers: HDF5 files are
opened lazily in each process (never shared across a fork) and each process keeps its own
small cache of decoded source images (most recently used first), so the 90 samples of one
object cost one JPEG decode when drawn together.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import cv2
import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings, recorded_root
from posepipe.io.images import mirror_where, read_image_rgb
from posepipe.jitter.homographies import flip_matrix
from posepipe.names import ANGLE_KEYS


def warp_patch(image, homography, size: int) -> np.ndarray:
    """The (size, size, 3) uint8 patch ``patch(x) = image(H^-1 x)``: one bilinear
    ``cv2.warpPerspective`` with replicated borders.

    Convention: ``homography`` maps 0-based source pixels to 0-based patch pixels.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"warp_patch needs an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}")
    matrix = np.asarray(homography, dtype=np.float64)
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
        raise InputError(f"warp_patch needs a finite 3 x 3 homography, got shape {matrix.shape}")
    size = int(size)
    if size <= 0:
        raise InputError(f"patch size must be positive, got {size}")
    return cv2.warpPerspective(image, matrix, (size, size), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)


def sample_patch(image, homography, flip: bool, size: int) -> np.ndarray:
    """The pixels of a jitter.h5 sample: ``warp_patch`` for an unflipped sample; for a flipped
    one the mirror of ``warp_patch(image, M @ H)`` with ``M`` the patch mirror
    (:func:`posepipe.jitter.homographies.flip_matrix`), which is the unflipped sample's homography
    bit for bit. The stage and :class:`JitterSource` both make patches here, so lazy and
    materialised patches are the same bytes, and the stage warps once per flip pair. It equals
    ``warp_patch(image, H, size)`` up to OpenCV's fixed-point rounding of source coordinates
    (identical in the tests)."""
    if not flip:
        return warp_patch(image, homography, size)
    unflipped = flip_matrix(size) @ np.asarray(homography, dtype=np.float64)
    return cv2.flip(warp_patch(image, unflipped, size), 1)  # the mirror, as [:, ::-1] but contiguous and fast


def read_source_image(path, expected_size=None, quarter_turns: int = 0) -> np.ndarray:
    """A source photo as uint8 RGB (H, W, 3), decoded exactly as the crop stage decodes it
    (:func:`posepipe.io.images.read_image_rgb`: stored pixels, EXIF orientation only where the
    annotation's ``imgsize`` needs it, then ``quarter_turns``)."""
    return read_image_rgb(path, expected_size=expected_size, quarter_turns=quarter_turns)


class ImageCache:
    """Decoded images by path, least recently used dropped first once over ``max_bytes``."""

    def __init__(self, max_bytes: int = 256 << 20):
        self.max_bytes = int(max_bytes)
        self._images: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._bytes = 0

    def get(self, path, expected_size=None, quarter_turns: int = 0) -> np.ndarray:
        key = (str(path), None if expected_size is None else tuple(expected_size), int(quarter_turns))
        image = self._images.get(key)
        if image is not None:
            self._images.move_to_end(key)
            return image
        image = read_source_image(path, expected_size, quarter_turns)
        image.setflags(write=False)  # shared by every patch of the image
        self._images[key] = image
        self._bytes += image.nbytes
        while self._bytes > self.max_bytes and len(self._images) > 1:
            _, old = self._images.popitem(last=False)
            self._bytes -= old.nbytes
        return image

    def __len__(self) -> int:
        return len(self._images)


def stored_rows(fh: h5py.File) -> tuple[np.ndarray, np.ndarray]:
    """Where each sample's pixels are in a materialised ``jitter.h5``: ``(patch, mirrored)``,
    (N,) rows of ``patches`` and (N,) bool (the sample is that image mirrored, ``x -> S - 1 -
    x``). A file with one stored image a sample (no ``patch`` column: stage version 2, the
    test fixtures) has sample ``i`` in row ``i``, unmirrored."""
    if "patch" not in fh:
        n = int(fh["patches"].shape[0])
        return np.arange(n, dtype=np.int64), np.zeros(n, dtype=bool)
    return np.asarray(fh["patch"][()], dtype=np.int64), np.asarray(fh["patch_mirrored"][()], dtype=bool)


# Per-sample columns of jitter.h5 returned in each row dict (all that exist in the file).
ROW_COLUMNS = ("object", "crop", "class", "split", "offset", "flip") + ANGLE_KEYS + C.ROTATIONS + ("homography",)


class JitterSource:
    """Random access to the samples of ``jitter.h5``: ``source[i] -> (patch, row)``.

    ``patch``: (size, size, 3) uint8 RGB, read from ``patches`` when the file was
    materialised (and ``use_stored``; one image a flip pair, the flipped sample its mirror:
    :func:`stored_rows`), else warped from the source image named by
    ``annotations.h5`` (attr ``root`` + ``objects/image``). Both give the same pixels.
    ``row``: the sample's columns (see :data:`ROW_COLUMNS`; ``class`` and ``split`` as str,
    ``flip`` as bool, numbers as numpy values), plus ``index`` (the row in jitter.h5).
    ``columns`` limits the row to some columns (faster). ``cache_bytes``: decoded-image
    cache of each process.
    """

    def __init__(self, jitter_h5, annotations_h5=None, *, columns=None, use_stored: bool = True,
                 cache_bytes: int = 256 << 20):
        self.jitter_h5 = Path(jitter_h5)
        self.annotations_h5 = None if annotations_h5 is None else Path(annotations_h5)
        self.cache_bytes = int(cache_bytes)
        self._pid = None
        self._jitter = None
        self._cache = None
        self._where = None
        self._patches = None
        with C.open_input(self.jitter_h5, "jitter") as fh:
            for name in ("homography", "object"):
                if name not in fh:
                    raise InputError(f"not a jitter.h5: no {name!r} dataset", path=self.jitter_h5,
                                     hint=C.rerun_hint("jitter"))
            if "size" not in fh.attrs:
                raise InputError("jitter.h5 has no 'size' attribute", path=self.jitter_h5)
            self._length = int(fh["homography"].shape[0])
            self.size = int(fh.attrs["size"])
            self.stored = bool(use_stored and "patches" in fh)
            available = [c for c in ROW_COLUMNS if c in fh]
            # what a warp needs of each sample, in memory (81 bytes a sample), not read from the
            # file a row at a time in every DataLoader worker
            self._warp = None if self.stored else (
                np.asarray(fh["homography"][()], dtype=np.float64), np.asarray(fh["object"][()], dtype=np.int64),
                np.asarray(fh["flip"][()], dtype=bool) if "flip" in fh else np.zeros(self._length, dtype=bool))
        if columns is None:
            self.columns = tuple(available)
        else:
            unknown = [c for c in columns if c not in available]
            if unknown:
                raise InputError(f"jitter.h5 has no column {unknown[0]!r}", path=self.jitter_h5,
                                 hint=f"columns: {', '.join(available)}")
            self.columns = tuple(columns)
        self._sources = None
        if not self.stored:
            if self.annotations_h5 is None:
                raise InputError("jitter.h5 has no stored patches, so annotations.h5 is needed to find the "
                                 "source images", path=self.jitter_h5, hint="pass annotations_h5")
            self._sources = _SourceImages.read(self.annotations_h5)

    def __len__(self) -> int:
        return self._length

    def __getstate__(self):
        # open HDF5 handles never cross a process boundary (spawned DataLoader workers)
        state = dict(self.__dict__)
        state.update(_pid=None, _jitter=None, _cache=None, _where=None, _patches=None)
        return state

    def _ensure_open(self) -> None:
        pid = os.getpid()
        if self._pid == pid:
            return
        # a forked worker inherits the parent's handle; HDF5 handles are not fork-safe, so open
        # a fresh one (and leave the parent's alone)
        self._jitter = h5py.File(self.jitter_h5, "r")
        self._cache = ImageCache(self.cache_bytes)
        self._where = stored_rows(self._jitter) if self.stored else None
        self._patches = self._jitter["patches"] if self.stored else None
        self._pid = pid

    def close(self) -> None:
        if self._jitter is not None and self._pid == os.getpid():
            self._jitter.close()
        self._jitter = self._patches = None
        self._pid = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def row(self, index: int) -> dict:
        """The columns of sample ``index`` (no pixels)."""
        self._ensure_open()
        out = {"index": int(index)}
        for name in self.columns:
            value = self._jitter[name][index]
            if isinstance(value, bytes):
                value = value.decode()
            elif name == "flip":
                value = bool(value)
            out[name] = value
        return out

    def patch(self, index: int, homography=None, obj=None, flip=None) -> np.ndarray:
        """The pixels of sample ``index`` ((size, size, 3) uint8 RGB)."""
        self._ensure_open()
        if self.stored:
            image = self._patches[int(self._where[0][index])]
            # in place: the array is this call's own, so the mirror needs no second allocation
            return cv2.flip(image, 1, dst=image) if self._where[1][index] else image
        assert self._warp is not None
        homography = self._warp[0][index] if homography is None else homography
        obj = int(self._warp[1][index]) if obj is None else int(obj)
        flip = bool(self._warp[2][index]) if flip is None else bool(flip)
        image = self._cache.get(*self._sources.of(obj))
        return sample_patch(image, homography, flip, self.size)

    def stored_rows(self, indices) -> tuple[np.ndarray, np.ndarray]:
        """Rows of ``patches`` that hold samples ``indices`` and whether each is mirrored
        (:func:`stored_rows`); only for a file with stored patches."""
        self._ensure_open()
        indices = np.asarray(indices, dtype=np.int64)
        return self._where[0][indices], self._where[1][indices]

    def __getitem__(self, index):
        index = int(index)
        if index < 0:
            index += self._length
        if not 0 <= index < self._length:
            raise IndexError(f"sample {index} out of range 0..{self._length - 1}")
        row = self.row(index)
        patch = self.patch(index, homography=row.get("homography"), obj=row.get("object"), flip=row.get("flip"))
        return patch, row


def read_sample_patches(path, rows=None) -> np.ndarray:
    """The pixels of samples ``rows`` (all by default) of a materialised ``jitter.h5``, uint8
    (n, S, S, 3) RGB in the order given: what :class:`JitterSource` gives for each, each stored
    image read once (for an export, or a check)."""
    with JitterSource(path) as source:
        if not source.stored:
            raise InputError("jitter.h5 has no stored patches", path=path,
                             hint="`posepipe jitter --materialize` stores them")
        rows = np.arange(len(source)) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        file_rows, mirrored = source.stored_rows(rows)
        unique, inverse = np.unique(file_rows, return_inverse=True)
        images = np.asarray(source._patches[unique] if len(unique) else source._patches[:0])[inverse.reshape(-1)]
    return mirror_where(images, mirrored)


class _SourceImages:
    """Where each object's photo is and how to decode it, from annotations.h5 (read once)."""

    def __init__(self, path: Path, root: Path, images: list[str], expected: np.ndarray | None,
                 turns: np.ndarray | None):
        self.path, self.root, self.images, self.expected, self.turns = path, root, images, expected, turns

    @classmethod
    def read(cls, path: Path) -> _SourceImages:
        with C.open_input(path, "annotations") as fh:
            if "root" not in fh.attrs:
                raise InputError("annotations.h5 has no 'root' attribute (the dataset folder)", path=path,
                                 hint=C.rerun_hint("annotations"))
            if "objects/image" not in fh:
                raise InputError("annotations.h5 has no objects/image", path=path)
            root = recorded_root(path, fh)
            g = fh["objects"]
            expected = (np.stack([g["record_width"][()], g["record_height"][()]], -1)
                        if "record_width" in g and "record_height" in g else None)
            turns = np.asarray(g["quarter_turns"][()]) if "quarter_turns" in g else None
            return cls(path, root, read_strings(g["image"]), expected, turns)

    def of(self, obj: int) -> tuple[Path, tuple[int, int] | None, int]:
        """(path, expected_size, quarter_turns) of object ``obj``'s photo."""
        if not 0 <= obj < len(self.images):
            raise InputError(f"jitter.h5 names object {obj}, but annotations.h5 has {len(self.images)}",
                             path=self.path,
                             hint=C.rerun_hint("jitter", suffix=f" after `{C.producer_command('annotations')}`"))
        expected = None
        if self.expected is not None and self.expected[obj].min() > 0:
            expected = (int(self.expected[obj][0]), int(self.expected[obj][1]))
        turns = int(self.turns[obj]) if self.turns is not None else 0
        return self.root / self.images[obj], expected, turns
