"""The ground-truth boxes of ``annotations.h5`` objects cut into ``crops.h5``.

:func:`read_crop_objects` selects the objects (:class:`CropSelection`, the ``[select]`` table
of the crop manifest) and reads what cutting them needs; :func:`image_jobs` groups them by
image and :func:`crop_tasks` the images into work items; :func:`crop_image_objects` decodes
one image and cuts its objects, :func:`crop_images` the images of a work item (in threads of
the stage's process on one machine; on a dask cluster in worker processes, whose encoded crops
are handed over to the writer by :mod:`posepipe.io.handover`);
:func:`write_crops` writes the file of docs/contracts.md ("crops.h5").

Convention: units, axis-angle, quaternion order, column vectors (posepipe.geometry); rotations
    object to camera; boxes 1-based (``bbox``), homographies from 0-based source pixels to
    0-based crop pixels (:mod:`posepipe.geometry.crops`).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.core.files import flushed_while_written
from posepipe.geometry.so3 import rotation_columns, rotmat_to_viewpoint, viewpoint_to_rotmat
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings, write_strings
from posepipe.io.handover import INLINE, Handed, Handover, Receiver, handover_for
from posepipe.io.image_stacks import create_image_stack, encode_chunk, write_chunk
from posepipe.names import ANGLE_KEYS
from posepipe.pascal3d.layout import CLASSES, carried_attrs, check_classes, dataset_classes


@dataclass(frozen=True)
class CropSelection:
    """Which objects are cut (the crop manifest's ``[select]`` table): a fine viewpoint required
    (else, with ``require_angles``, some angles), truncated / occluded / difficult ones included
    or not, the splits (``"none"``: objects in no split list) and classes (empty: all)."""

    require_viewpoint: bool
    require_angles: bool
    include_truncated: bool
    include_occluded: bool
    include_difficult: bool
    splits: tuple[str, ...]
    classes: tuple[str, ...] = ()


@dataclass(frozen=True)
class CropSettings:
    """How each box becomes a crop: side ``size``, ``mode`` (a crop mode of posepipe.names),
    ``border`` and ``fill`` of pixels outside the image, the stored images' ``codec``."""

    size: int
    mode: str
    border: str
    fill: int
    codec: str


@dataclass
class CropObjects:
    """The selected rows of annotations.h5 ``objects`` (ascending) and their columns."""

    rows: np.ndarray
    image: np.ndarray  # object array of paths relative to the dataset root
    classes: np.ndarray
    splits: np.ndarray
    boxes: np.ndarray  # (n, 4) 1-based
    focal: np.ndarray  # focal length in pixels (NaN or 0 where the record has none)
    size: np.ndarray  # (n, 2) width, height of the decoded image
    expected: np.ndarray  # (n, 2) the record's imgsize (0: none)
    turns: np.ndarray  # quarter turns clockwise
    angles: tuple[np.ndarray, np.ndarray, np.ndarray]
    rotation: np.ndarray  # (n, 3, 3) camera
    dataset_classes: tuple[str, ...] = CLASSES  # the data set's class list (annotations.h5's, layout.dataset_classes)
    carried: dict = field(default_factory=dict)  # the attrs naming the data set, for crops.h5 (layout.carried_attrs)

    def __len__(self) -> int:
        return len(self.rows)


@dataclass(frozen=True)
class ImageJob:
    """One image to decode and the objects to cut from it: ``jobs`` are ``(k, bbox_1based,
    focal_pixels)`` with ``k`` the object's position in :class:`CropObjects`."""

    path: str
    expected_size: tuple[int, int] | None
    quarter_turns: int
    size: tuple[int, int]
    settings: CropSettings
    jobs: tuple


def select_rows(objects: h5py.Group, select: CropSelection) -> np.ndarray:
    """Rows of ``annotations.h5`` ``objects`` chosen by ``select``, ascending."""
    n = objects["class"].shape[0]
    keep = np.ones(n, dtype=bool)
    if select.require_viewpoint:
        keep &= objects["has_viewpoint"][()]
    elif select.require_angles:
        keep &= np.isfinite(objects["azimuth"][()])
    for flag, include in (("truncated", select.include_truncated), ("occluded", select.include_occluded),
                          ("difficult", select.include_difficult)):
        if not include:
            keep &= ~objects[flag][()]
    splits = [("" if s == "none" else s) for s in select.splits]
    split_of = np.array(read_strings(objects["split"]), dtype=object)
    keep &= np.isin(split_of, splits)
    if select.classes:
        keep &= np.isin(np.array(read_strings(objects["class"]), dtype=object), list(select.classes))
    return np.flatnonzero(keep)


def read_crop_objects(path: Path, select: CropSelection | np.ndarray, clip_boxes: bool) -> CropObjects:
    """The objects of ``annotations.h5`` to cut and their columns; an :class:`InputError` naming
    the file when none matches. ``select``: a :class:`CropSelection`, or the rows themselves
    (ascending; ``posepipe evaluate`` cuts the objects of a test set that crops.h5 lacks).
    ``clip_boxes``: the boxes clipped to the image (``bbox_clipped``)."""
    with C.open_input(path, "annotations", require=("objects/",)) as fh:
        known = dataset_classes(fh.attrs)
        if isinstance(select, CropSelection):
            check_classes(select.classes, known, path)
        o = fh["objects"]
        rows = select_rows(o, select) if isinstance(select, CropSelection) else np.asarray(select, dtype=np.int64)
        if len(rows) == 0:
            raise InputError("no object matches the crop selection", path=path,
                             hint="check the manifest's [select] table (splits, classes, include_*)")
        return CropObjects(
            rows=rows, image=np.array(read_strings(o["image"]), dtype=object)[rows],
            classes=np.array(read_strings(o["class"]), dtype=object)[rows],
            splits=np.array(read_strings(o["split"]), dtype=object)[rows],
            boxes=o["bbox_clipped" if clip_boxes else "bbox"][()][rows],
            focal=(o["focal"][()] * o["viewport"][()])[rows],
            size=np.stack([o["width"][()][rows], o["height"][()][rows]], -1),
            expected=np.stack([o["record_width"][()], o["record_height"][()]], -1)[rows],
            turns=o["quarter_turns"][()][rows], angles=tuple(o[k][()][rows] for k in ANGLE_KEYS),
            rotation=o["rotation"][()][rows], dataset_classes=known,
            carried=carried_attrs(fh.attrs))


def fill_focal(objects: CropObjects, focal_pixels: float) -> None:
    """Give the objects whose record has no usable focal length ``focal_pixels`` (perspective crops)."""
    bad = ~(np.isfinite(objects.focal) & (objects.focal > 0))
    objects.focal = np.where(bad, float(focal_pixels), objects.focal)


def image_jobs(objects: CropObjects, root: Path, settings: CropSettings) -> list[ImageJob]:
    """One job per image, in order of first appearance, its objects in row order (the objects
    of one image are consecutive rows)."""
    root_text = os.fspath(root)
    boxes = np.asarray(objects.boxes, dtype=np.float64)
    focal = np.asarray(objects.focal, dtype=np.float64).tolist()
    expected, size, turns = objects.expected.tolist(), objects.size.tolist(), objects.turns.tolist()
    jobs: dict[str, dict] = {}
    for k, path in enumerate(objects.image.tolist()):
        job = jobs.get(path)
        if job is None:
            job = jobs[path] = {"path": os.path.join(root_text, path),
                                "expected_size": (int(expected[k][0]), int(expected[k][1])) if min(expected[k]) > 0
                                else None,
                                "quarter_turns": int(turns[k]), "size": (int(size[k][0]), int(size[k][1])), "jobs": []}
        job["jobs"].append((k, boxes[k].copy(), float(focal[k])))
    return [ImageJob(**{**job, "jobs": tuple(job["jobs"])}, settings=settings) for job in jobs.values()]


@dataclass(frozen=True)
class CropTask:
    """Consecutive images that one call of :func:`crop_images` cuts (``index``: the task's
    place in the run), and how their encoded crops go to the writer (:mod:`posepipe.io.handover`)."""

    index: int
    images: tuple[ImageJob, ...]
    handover: Handover = INLINE

    def __len__(self) -> int:
        return len(self.images)


@dataclass
class CroppedImages:
    """What :func:`crop_images` returns: each crop's ``(k, homography, turn)`` in order, and
    their encoded chunks, in that order, on their way to the writer."""

    crops: list[tuple[int, np.ndarray, np.ndarray]]
    chunks: Handed


TASK_BYTES = 2 << 20  # raw pixels of a work item's crops: items enough for the workers, a few images each


def crop_tasks(jobs: list[ImageJob], handover: Handover = INLINE, task_bytes: int | None = None) -> list[CropTask]:
    """The image jobs in order, grouped into tasks of consecutive images whose crops hold at
    least ``task_bytes`` (default :data:`TASK_BYTES`) raw pixels together (the last task may
    hold fewer; an image is never split), each handing its crops over by ``handover``."""
    task_bytes = TASK_BYTES if task_bytes is None else int(task_bytes)
    groups: list[list[ImageJob]] = []
    held = task_bytes
    for job in jobs:
        if held >= task_bytes:
            groups.append([])
            held = 0
        groups[-1].append(job)
        held += len(job.jobs) * job.settings.size ** 2 * 3
    return [CropTask(i, tuple(group), handover) for i, group in enumerate(groups)]


def crop_images(task: CropTask) -> CroppedImages:
    """Cut the images of ``task`` (:func:`crop_image_objects` each) and hand their encoded crops
    over. Module-level: runs in worker threads or processes."""
    crops, chunks = [], []
    for job in task.images:
        for k, chunk, homography, turn in crop_image_objects(job):
            crops.append((k, homography, turn))
            chunks.append(chunk)
    return CroppedImages(crops, task.handover.put(chunks, f"{task.index:07d}"))


def crop_image_objects(job: ImageJob) -> list[tuple]:
    """Decode one image and cut its objects. Module-level: runs in worker threads or processes.

    Returns ``[(k, encoded chunk bytes, homography, turn), ...]``.
    """
    import cv2

    from posepipe.geometry.crops import crop_homography, image_centre, letterbox, warp_to_crop
    from posepipe.io.images import read_image

    cv2.setNumThreads(1)  # one image per worker process; threads inside would oversubscribe
    settings, (width, height) = job.settings, job.size
    # decoded in BGR, each crop converted to RGB: a bilinear warp treats the channels alike and the
    # fill is grey, so the crop's bytes are those of the RGB image's, without converting the photo
    image = read_image(job.path, expected_size=job.expected_size, quarter_turns=job.quarter_turns, bgr=True)
    if image.shape[:2] != (height, width):
        raise InputError(f"image is {image.shape[1]} x {image.shape[0]} pixels, annotations.h5 says "
                         f"{width} x {height}", path=job.path, hint=C.rerun_hint("annotations"))
    principal = image_centre(width, height)
    out = []
    for k, box, focal in job.jobs:
        homography, turn = crop_homography(box, settings.size, settings.mode, focal, principal)
        crop = warp_to_crop(image, homography, settings.size, settings.border, settings.fill)
        if settings.mode == "pad":
            letterbox(crop, box, settings.size, settings.fill)
        out.append((k, encode_chunk(cv2.cvtColor(crop, cv2.COLOR_BGR2RGB), settings.codec), homography, turn))
    return out


def cut_crops(objects: CropObjects, root: Path, settings: CropSettings, runner, output: Path, attrs: dict,
              desc: str = "cropping") -> int:
    """Cut ``objects`` from their images under ``root`` into the crops-format file ``output``
    (root attributes ``attrs``) on ``runner`` (:class:`posepipe.core.parallel.Runner`), and
    return the number of images read: on one machine ``runner``'s worker processes give way to
    as many threads of this process (:meth:`Runner.in_threads`); workers in other processes (dask)
    hand their encoded crops over in shard files (:mod:`posepipe.io.handover`), not in the
    results; the file's bytes do not depend on the runner."""
    jobs = image_jobs(objects, root, settings)
    runner = runner.in_threads()  # decoding, warping and compressing release the GIL
    with handover_for(output, runner) as handover:
        tasks = crop_tasks(jobs, handover)
        results = runner.map(crop_images, tasks, desc=desc, unit="image", sizes=[len(t) for t in tasks],
                             pre_dispatch="all")
        try:
            write_crops(output, objects, results, settings, attrs)
        finally:  # a failed write (a full disk) stops the cutting threads before the error goes on
            results.close()
    return len(jobs)


def _write_targets(group: h5py.Group, rotation: np.ndarray, angles: tuple[np.ndarray, np.ndarray, np.ndarray],
                   exact_paper: bool) -> None:
    """The angles and the rotation columns of both conventions (in :data:`contracts.ROTATIONS`
    order); without ``exact_paper`` (turned labels) the angles come from the rotation."""
    az, el, th = angles
    if not exact_paper:  # the turned label: its angles from the rotation (camera convention)
        az, el, th = rotmat_to_viewpoint(rotation, "camera")
    for name, values in zip(ANGLE_KEYS, (az, el, th)):
        group.create_dataset(name, data=np.asarray(values, dtype=np.float64))
    columns = rotation_columns(rotation, viewpoint_to_rotmat(az, el, th, "paper"))
    for name in C.ROTATIONS:
        group.create_dataset(name, data=columns[name])


def write_crops(path: Path, objects: CropObjects, results: Iterable[CroppedImages], settings: CropSettings,
                attrs: dict) -> None:
    """Write ``crops.h5``: the crops as they arrive (``results`` of :func:`crop_images`, each
    chunk stored as it was encoded, in the order of the results),
    then each crop's object row, class, split, targets (turned with the crop for ``perspective``),
    homography, box and turn; ``attrs``: further root attributes (after ``size`` and ``mode``)."""
    n = len(objects)
    homography = np.zeros((n, 3, 3))
    turn = np.zeros((n, 3, 3))
    with h5py.File(path, "w", track_order=True) as out, Receiver() as receiver:
        images = create_image_stack(out, "images", n, settings.size, settings.codec)
        with flushed_while_written(path):
            for result in results:
                with receiver.take(result.chunks) as chunks:
                    for (k, h, r), chunk in zip(result.crops, chunks, strict=True):
                        write_chunk(images, k, chunk)
                        homography[k], turn[k] = h, r
        out.create_dataset("object", data=objects.rows.astype(np.int64))
        write_strings(out, "class", list(objects.classes))
        write_strings(out, "split", list(objects.splits))
        perspective = settings.mode == "perspective"
        label = turn @ objects.rotation if perspective else objects.rotation
        _write_targets(out, label, objects.angles, exact_paper=not perspective)
        out.create_dataset("homography", data=homography)
        out.create_dataset("bbox", data=objects.boxes.astype(np.float64))
        out.create_dataset("turn", data=turn)
        out.attrs["size"] = settings.size
        out.attrs["mode"] = settings.mode
        for key, value in attrs.items():
            out.attrs[key] = value
