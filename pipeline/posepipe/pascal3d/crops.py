"""The ground-truth boxes of ``annotations.h5`` objects cut into ``crops.h5``.

:func:`read_crop_objects` selects the objects (:class:`CropSelection`, the ``[select]`` table
of the crop manifest) and reads what cutting them needs; :func:`image_jobs` groups them by
image; :func:`cut_crops` runs the work items of :mod:`posepipe.pascal3d.cutting` (the workers'
side: :func:`crop_tasks`, :func:`crop_images`) and :func:`write_crops` writes the file of
docs/contracts.md ("crops.h5"). How the crops reach the file: :func:`cut_crops`.

Convention: units, axis-angle, quaternion order, column vectors (posepipe.geometry); rotations
    object to camera; boxes 1-based (``bbox``), homographies from 0-based source pixels to
    0-based crop pixels (:mod:`posepipe.geometry.crops`).
"""

from __future__ import annotations

import contextlib
import gc
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.core.files import flushed_while_written
from posepipe.geometry.so3 import rotation_columns, rotmat_to_viewpoint, viewpoint_to_rotmat
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings, write_strings
from posepipe.io.handover import Receiver, handover_for, in_place
from posepipe.io.image_codecs import codec_name
from posepipe.io.image_stacks import (
    create_image_stack,
    in_place_file_options,
    reserve_rows,
    row_bytes,
    row_offsets,
    write_chunk,
)
from posepipe.names import ANGLE_KEYS
from posepipe.pascal3d.cutting import (  # the workers' side, re-exported (its TASK_BYTES: in cutting)
    CroppedImages,
    CropSettings,
    CropTask,
    ImageJob,
    crop_image_objects,
    crop_images,
    crop_tasks,
)
from posepipe.pascal3d.layout import CLASSES, carried_attrs, check_classes, dataset_classes

__all__ = ["CropObjects", "CropSelection", "CropSettings", "CropTask", "CroppedImages", "ImageJob",
           "crop_image_objects", "crop_images", "crop_tasks", "cut_crops", "fill_focal", "image_jobs",
           "read_crop_objects", "select_rows", "write_crops"]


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


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """Python's cycle collector off for the block (as it was after it): a block that makes tens
    of thousands of small tuples, lists and dataclasses, none of them in a cycle, would start it
    every 700 of them, and now and then it scans the whole heap of the stage's process (a
    tenth of a second on 17,685 objects, in the time the workers wait for their first item)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def image_jobs(objects: CropObjects, root: Path, settings: CropSettings) -> list[ImageJob]:
    """One job per image, in order of first appearance, its objects in row order (the objects
    of one image are consecutive rows); each box a tuple of Python floats, the same float64
    values (a work item pickles without numpy's reducers). Made with the cycle collector paused
    (:func:`collector_paused`)."""
    with collector_paused():
        return _image_jobs(objects, root, settings)


def _image_jobs(objects: CropObjects, root: Path, settings: CropSettings) -> list[ImageJob]:
    rows_of: dict[str, list[int]] = {}
    for k, path in enumerate(objects.image.tolist()):
        rows = rows_of.get(path)
        if rows is None:
            rows_of[path] = [k]
        else:
            rows.append(k)
    root_text = os.fspath(root)
    boxes = list(map(tuple, np.asarray(objects.boxes, dtype=np.float64).tolist()))
    focal = np.asarray(objects.focal, dtype=np.float64).tolist()
    expected, size = objects.expected.astype(int).tolist(), objects.size.astype(int).tolist()
    turns = objects.turns.astype(int).tolist()
    jobs = []
    for path, rows in rows_of.items():
        first = rows[0]
        (want_width, want_height), (width, height) = expected[first], size[first]
        jobs.append(ImageJob(path=os.path.join(root_text, path),
                             expected_size=(want_width, want_height) if min(want_width, want_height) > 0 else None,
                             quarter_turns=turns[first], size=(width, height), settings=settings,
                             jobs=tuple([(k, boxes[k], focal[k]) for k in rows])))
    return jobs


def cut_crops(objects: CropObjects, root: Path, settings: CropSettings, runner, output: Path, attrs: dict,
              desc: str = "cropping") -> int:
    """Cut ``objects`` from their images under ``root`` into the crops-format file ``output``
    (root attributes ``attrs``) on ``runner`` (:class:`posepipe.core.parallel.Runner`), and
    return the number of images read; the file's bytes do not depend on the runner.

    Uncompressed (codec ``none``): the image stack is made in place (every row's chunk allocated
    on pages of its own, its disk blocks reserved: a disk too small fails before any work) and each worker, thread or
    process, writes its raw crops at their rows' offsets itself; this process receives only the
    small per-crop columns (:meth:`posepipe.io.handover.Handover.stream`). Compressed: on one
    machine ``runner``'s worker processes give way to as many threads of this process
    (:meth:`Runner.in_threads`), whose encoded chunks come back in the results and are stored
    here; workers in other processes (dask) hand them over in shard files (:mod:`posepipe.io.handover`)."""
    jobs = image_jobs(objects, root, settings)
    placed = codec_name(settings.codec) == "none"
    if not placed:
        runner = runner.in_threads()  # decoding, warping and compressing release the GIL
    options = in_place_file_options(settings.size) if placed else {}
    with h5py.File(output, "w", track_order=True, **options) as out, contextlib.ExitStack() as stack:
        images = create_image_stack(out, "images", len(objects), settings.size, settings.codec, in_place=placed)
        if placed:
            offsets = row_offsets(images)
            reserve_rows(output, offsets, row_bytes(images))
            handover = in_place(output)
        else:
            offsets, handover = None, stack.enter_context(handover_for(output, runner))
        with collector_paused():
            tasks = crop_tasks(jobs, handover, offsets=offsets)
        results = runner.map(crop_images, tasks, desc=desc, unit="image", sizes=[len(t) for t in tasks],
                             pre_dispatch="all")
        try:
            write_crops(out, images, objects, results, settings, attrs)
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


def write_crops(out: h5py.File, images: h5py.Dataset, objects: CropObjects, results: Iterable[CroppedImages],
                settings: CropSettings, attrs: dict) -> None:
    """Write ``crops.h5`` (open as ``out``, its stack ``images`` made): the crops as they arrive
    (``results`` of :func:`crop_images`, each chunk stored as it was encoded, in the order of the
    results; nothing to store for the rows written in place), then each crop's object row, class,
    split, targets (turned with the crop for ``perspective``), homography, box and turn;
    ``attrs``: further root attributes (after ``size`` and ``mode``)."""
    n = len(objects)
    homography = np.zeros((n, 3, 3))
    turn = np.zeros((n, 3, 3))
    with Receiver() as receiver, flushed_while_written(out.filename):
        for result in results:
            with receiver.take(result.chunks) as chunks:
                for k, chunk in zip(result.rows, chunks, strict=True):
                    if chunk is not None:
                        write_chunk(images, k, chunk)
            rows = list(result.rows)
            homography[rows], turn[rows] = result.homographies, result.turns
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
