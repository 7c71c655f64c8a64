"""The per-object work of the jitter stage, run in worker processes by ``runner.map``.

Work items are small (a crop's row numbers, viewpoint and crop homography); each worker
process reads the CAD models it needs from ``annotations.h5`` itself and keeps them (at most
256), so nothing large is pickled per item and memory stays bounded however many crops there
are.

Convention: as :mod:`posepipe.jitter.homographies` (degrees, official camera, 0-based pixels).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.camera import Viewpoint
from posepipe.io import contracts as C
from posepipe.io.handover import INLINE, Handed, Handover
from posepipe.io.image_stacks import DEFAULT_CODEC, encode_chunk
from posepipe.jitter.dataset import read_source_image, sample_patch
from posepipe.jitter.homographies import CropFrame, Guard, SampleSet, flip_matrix, jitter_object, visible_cad_points


@dataclass(frozen=True)
class CadModel:
    """A CAD mesh from ``annotations.h5`` ``cad/{cls}/{index}``: vertices (V, 3), faces (F, 3)
    0-based, keypoints {name: (3,)} (only the finite ones)."""

    vertices: np.ndarray
    faces: np.ndarray
    keypoints: dict


@dataclass(frozen=True)
class JitterParams:
    """Settings shared by every work item (from the manifest)."""

    annotations: str
    offsets: np.ndarray
    flip: bool
    size: int
    visible: str
    nearest_fraction: float
    guard: Guard
    materialize: bool = False
    codec: str = DEFAULT_CODEC  # one of posepipe.io.image_stacks.CODECS
    single_thread: bool = False
    # how a work item's encoded patches reach the writer (posepipe.io.handover): in the result
    # (one process, threads), or a shard file of the work item's when the workers are processes
    handover: Handover = INLINE


@dataclass(frozen=True)
class WorkItem:
    """One crop to jitter: its rows, its object's viewpoint, its crop framing and where its
    pixels are (``expected_size`` and ``quarter_turns`` as :func:`posepipe.io.images.read_image_rgb`
    takes them, so the photo decodes exactly as the crop stage decoded it)."""

    crop: int
    object: int
    cls: str
    split: str
    cad_index: int
    viewpoint: Viewpoint
    image_size: tuple[int, int]
    crop_frame: CropFrame
    image_path: str | None = None
    expected_size: tuple[int, int] | None = None
    quarter_turns: int = 0


@dataclass
class ItemResult:
    """One crop's samples and, materialised, its stored images: ``patches`` holds one image a
    flip pair (the unflipped warp) or a sample without a pair; sample ``k``'s pixels are
    ``patches[patch_of[k]]``, mirrored (``x -> S - 1 - x``) where ``mirrored[k]``."""

    item: WorkItem
    samples: SampleSet
    # the encoded chunks on their way to the writer (posepipe.io.handover), or with encode=False
    # a list of uint8 arrays
    patches: Handed | list = field(default_factory=list)
    patch_of: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    mirrored: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __len__(self) -> int:
        return len(self.samples)

    def sample_patches(self) -> list[np.ndarray]:
        """Every sample's pixels, uint8 (S, S, 3) (the result of ``encode=False``)."""
        return [cv2.flip(self.patches[j], 1) if m else self.patches[j]
                for j, m in zip(self.patch_of.tolist(), self.mirrored.tolist())]


def cad_group_names(cad_index: int) -> tuple[str, ...]:
    """Names ``cad/{cls}/{index}`` may use for a record's (1-based) ``cad_index``: ``3``, ``03``."""
    return (str(int(cad_index)), f"{int(cad_index):02d}")


def find_cad_group(fh: h5py.File, cls: str, cad_index: int):
    """The h5py group of a CAD model, or None."""
    for name in cad_group_names(cad_index):
        node = fh.get(f"cad/{cls}/{name}")
        if isinstance(node, h5py.Group):
            return node
    return None


def file_identity(path) -> tuple:
    """(path, inode, size, mtime_ns): a rewritten file gets a new identity, so caches keyed by
    it never serve a previous file's content."""
    st = os.stat(path)
    return (str(path), st.st_ino, st.st_size, st.st_mtime_ns)


@lru_cache(maxsize=256)
def _load_cad_cached(identity: tuple, cls: str, cad_index: int) -> CadModel:
    path = identity[0]
    # opened per cache miss and closed at once: a handle kept open would stop other stages
    # (and other processes, through HDF5 file locking) from rewriting annotations.h5
    with h5py.File(path, "r") as fh:
        group = find_cad_group(fh, cls, cad_index)
        if group is None:
            raise InputError(f"no CAD model cad/{cls}/{cad_index}", path=path,
                             hint=C.rerun_hint("annotations"))
        keypoints = {}
        if "keypoints" in group:
            for name, node in group["keypoints"].items():
                value = np.asarray(node[()], dtype=np.float64).reshape(-1)
                if value.shape == (3,) and np.all(np.isfinite(value)):
                    keypoints[name] = value
        return CadModel(vertices=np.asarray(group["vertices"][()], dtype=np.float64),
                        faces=np.asarray(group["faces"][()], dtype=np.int64), keypoints=keypoints)


def load_cad(path, cls: str, cad_index: int) -> CadModel:
    """The CAD model ``cad/{cls}/{cad_index}`` of an annotations.h5, cached per process."""
    return _load_cad_cached(file_identity(path), cls, int(cad_index))


_CV_THREADS_SET = False


def _single_thread() -> None:
    # one worker process a core: OpenCV's own threads would only oversubscribe the cores
    global _CV_THREADS_SET
    if not _CV_THREADS_SET:
        cv2.setNumThreads(1)
        _CV_THREADS_SET = True


def samples_of(params: JitterParams, item: WorkItem) -> SampleSet:
    """The jittered samples (homographies and targets) of one crop."""
    cad = load_cad(params.annotations, item.cls, item.cad_index)
    points = visible_cad_points(cad.vertices, cad.faces, item.viewpoint, params.visible, params.nearest_fraction)
    return jitter_object(points, item.viewpoint, item.image_size, item.crop_frame, params.offsets, params.flip,
                         params.size, params.guard)


def jitter_item(job: tuple[JitterParams, WorkItem], encode: bool = True) -> ItemResult:
    """Work function of the stage (module level, picklable): samples, and patches when materialising.

    Patches are encoded here, in the worker, with ``params.codec``
    (:func:`posepipe.io.image_stacks.encode_chunk`), so that compression runs in parallel, and
    handed to the writer by ``params.handover`` (the result holds the :class:`Handed`): in the
    result itself, or written by the worker into a shard file of its own (worker processes), so
    that no image passes through the pipes of a pool; the writer stores the chunks as they are.
    With ``encode=False`` the patches stay uint8 arrays (``--preview``).
    """
    params, item = job
    if params.single_thread:
        _single_thread()
    samples = samples_of(params, item)
    if not (params.materialize and len(samples)):
        return ItemResult(item=item, samples=samples)
    image = read_source_image(item.image_path, item.expected_size, item.quarter_turns)
    check_image_size(image, item)
    patches, patch_of, mirrored = make_patches(image, samples, params.size)
    if encode:
        patches = params.handover.put([encode_chunk(p, params.codec) for p in patches], f"{item.crop:09d}")
    return ItemResult(item=item, samples=samples, patches=patches, patch_of=patch_of, mirrored=mirrored)


def make_patches(image: np.ndarray, samples: SampleSet, size: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The images to store for ``samples`` and where each sample's pixels are: ``(patches,
    patch_of, mirrored)``, sample ``k`` being ``patches[patch_of[k]]``, mirrored where
    ``mirrored[k]``; each pixel for pixel :func:`posepipe.jitter.dataset.sample_patch` of its
    homography. One warp and one stored image a flip pair: a flipped sample right after its
    unflipped one whose homography is ``M @ H`` bit for bit is the mirror of that patch."""
    mirror = flip_matrix(size)
    patches: list[np.ndarray] = []
    patch_of = np.zeros(len(samples), dtype=np.int64)
    mirrored = np.zeros(len(samples), dtype=bool)
    for k, (homography, flipped) in enumerate(zip(samples.homography, samples.flip)):
        if flipped and k > 0 and not samples.flip[k - 1] and np.array_equal(mirror @ homography,
                                                                             samples.homography[k - 1]):
            mirrored[k] = True
        else:
            patches.append(sample_patch(image, homography, bool(flipped), size))
        patch_of[k] = len(patches) - 1
    return patches, patch_of, mirrored


def check_image_size(image: np.ndarray, item: WorkItem) -> None:
    height, width = image.shape[:2]
    if (width, height) != tuple(item.image_size):
        raise InputError(f"image is {width} x {height} but annotations.h5 says {item.image_size[0]} x "
                         f"{item.image_size[1]} (object {item.object})", path=item.image_path,
                         hint="the annotations and the images are from different releases")
