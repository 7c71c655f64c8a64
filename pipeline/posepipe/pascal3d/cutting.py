"""The work items of ``crop``: images to decode and the boxes to cut from them, as the workers see them.

:func:`crop_tasks` groups the image jobs (:class:`ImageJob`, one an image) into work items
(:class:`CropTask`); :func:`crop_images`, in a worker thread or process, cuts a work item's
images (:func:`crop_image_objects` each) and hands their crops to the writer
(:mod:`posepipe.io.handover`): written in place into the output by the worker itself for an
uncompressed stack, else encoded and handed over. The rest of the stage (the selection, the
plan, the file) is :mod:`posepipe.pascal3d.crops`.

Kept apart from it so that a fresh worker process imports only numpy, OpenCV and the codecs
(unpickling a work item imports the module of its classes): no HDF5, no SciPy. A worker starts
sooner, which on a short run is a good part of the stage's time.

Convention: boxes 1-based (``bbox``), homographies from 0-based source pixels to 0-based crop
    pixels (:mod:`posepipe.geometry.crops`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posepipe.core.errors import InputError
from posepipe.io.handover import INLINE, Handed, Handover
from posepipe.io.image_codecs import encode_chunk


@dataclass(frozen=True)
class CropSettings:
    """How each box becomes a crop: side ``size``, ``mode`` (a crop mode of posepipe.names),
    ``border`` and ``fill`` of pixels outside the image, the stored images' ``codec``."""

    size: int
    mode: str
    border: str
    fill: int
    codec: str


@dataclass(frozen=True)
class ImageJob:
    """One image to decode and the objects to cut from it: ``jobs`` are ``(k, bbox_1based,
    focal_pixels)`` with ``k`` the object's position in the selected objects and the box a
    tuple of four floats (plain Python values: a work item pickles without numpy's reducers)."""

    path: str
    expected_size: tuple[int, int] | None
    quarter_turns: int
    size: tuple[int, int]
    settings: CropSettings
    jobs: tuple


@dataclass(frozen=True)
class CropTask:
    """Consecutive images that one call of :func:`crop_images` cuts (``index``: the task's
    place in the run), how their crops go to the writer (:mod:`posepipe.io.handover`) and, in
    place, the byte offset in the output of each crop's row (in the order of the crops)."""

    index: int
    images: tuple[ImageJob, ...]
    handover: Handover = INLINE
    offsets: tuple[int, ...] = ()

    def __len__(self) -> int:
        return len(self.images)


@dataclass
class CroppedImages:
    """What :func:`crop_images` returns: each crop's position ``k`` in the selected objects, in
    order (``rows``), their homographies and turns stacked in that order (``(m, 3, 3)`` each: two
    arrays a work item, not two a crop, to pickle back from a worker process), and their chunks,
    in that order, on their way to the writer (or already stored, in place)."""

    rows: tuple[int, ...]
    homographies: np.ndarray
    turns: np.ndarray
    chunks: Handed


TASK_BYTES = 2 << 20  # raw pixels of a work item's crops: items enough for the workers, a few images each
# written in place, a work item's result is a few numbers a crop, and each one costs the pool's
# process about a millisecond of its own (sending the item, receiving its result): fewer, larger
# items, still dozens a worker for an even end
IN_PLACE_TASK_BYTES = 8 << 20


def crop_tasks(jobs: list[ImageJob], handover: Handover = INLINE, task_bytes: int | None = None,
               offsets: np.ndarray | None = None) -> list[CropTask]:
    """The image jobs in order, grouped into tasks of consecutive images whose crops hold at
    least ``task_bytes`` raw pixels together (the last task may hold fewer; an image is never
    split), each handing its crops over by ``handover``; ``offsets``: in place, the byte offset
    of each object's row (by its position ``k``). ``task_bytes`` by default:
    :data:`IN_PLACE_TASK_BYTES` in place, else :data:`TASK_BYTES`."""
    if task_bytes is None:
        task_bytes = TASK_BYTES if offsets is None else IN_PLACE_TASK_BYTES
    task_bytes = int(task_bytes)
    groups: list[list[ImageJob]] = []
    held = task_bytes
    for job in jobs:
        if held >= task_bytes:
            groups.append([])
            held = 0
        groups[-1].append(job)
        held += len(job.jobs) * job.settings.size ** 2 * 3
    if offsets is None:
        return [CropTask(i, tuple(group), handover) for i, group in enumerate(groups)]
    rows = offsets.tolist()
    return [CropTask(i, tuple(group), handover, tuple(rows[k] for job in group for k, _, _ in job.jobs))
            for i, group in enumerate(groups)]


def crop_images(task: CropTask) -> CroppedImages:
    """Cut the images of ``task`` (:func:`crop_image_objects` each) and hand each image's crops
    over as soon as they are cut (:meth:`Handover.stream`: in place, written into the output at
    once), so that the worker holds one image's crops at a time, memory it uses again for the
    next, not the work item's. Module-level: runs in worker threads or processes."""
    raw = task.handover.mode == "in_place"
    rows, homographies, turns = [], [], []
    with task.handover.stream(f"{task.index:07d}", task.offsets) as chunks:
        for job in task.images:
            for k, chunk, homography, turn in crop_image_objects(job, raw=raw):
                chunks.add(chunk)
                rows.append(k)
                homographies.append(homography)
                turns.append(turn)
    return CroppedImages(tuple(rows), _stacked(homographies), _stacked(turns), chunks.handed)


def _stacked(matrices: list[np.ndarray]) -> np.ndarray:
    return np.stack(matrices) if matrices else np.zeros((0, 3, 3))


def crop_image_objects(job: ImageJob, raw: bool = False) -> list[tuple]:
    """Decode one image and cut its objects. Module-level: runs in worker threads or processes.

    Returns ``[(k, chunk, homography, turn), ...]``: the chunk is the encoded bytes under the
    job's codec, or with ``raw`` the RGB crop itself (an uncompressed row, written as it is).
    """
    import cv2

    from posepipe.geometry.crops import crop_homography, image_centre, letterbox, warp_to_crop
    from posepipe.io.images import read_image_rgb

    cv2.setNumThreads(1)  # one image per worker process; threads inside would oversubscribe
    settings, (width, height) = job.settings, job.size
    # decoded straight to RGB (posepipe.io.images), so neither the photo nor a crop is converted
    image = read_image_rgb(job.path, expected_size=job.expected_size, quarter_turns=job.quarter_turns)
    if image.shape[:2] != (height, width):
        from posepipe.io.contracts import rerun_hint  # HDF5's contracts: imported only for this message

        raise InputError(f"image is {image.shape[1]} x {image.shape[0]} pixels, annotations.h5 says "
                         f"{width} x {height}", path=job.path, hint=rerun_hint("annotations"))
    principal = image_centre(width, height)
    out = []
    for k, box, focal in job.jobs:
        homography, turn = crop_homography(box, settings.size, settings.mode, focal, principal)
        crop = warp_to_crop(image, homography, settings.size, settings.border, settings.fill)
        if settings.mode == "pad":
            letterbox(crop, box, settings.size, settings.fill)
        out.append((k, crop if raw else encode_chunk(crop, settings.codec), homography, turn))
    return out
