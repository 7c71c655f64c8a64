"""A Render-for-CNN image tree (``syn_images_cropped_bkg_overlaid``) indexed and resized into ``rendered.h5``.

Built for the paper's 2.4 million images with bounded memory: nothing holds a list of the images.

1. :func:`index_tree` walks the tree once (synset folders of the 12 classes, then every folder
   below them, sorted; the images of a folder sorted by name) and keeps per folder only its
   path and how many images in it have a Render-for-CNN name (:func:`parse_name`); badly named
   files are counted (the first few kept for the log).
2. :func:`plan_batches` draws the seeded ``--per-class`` sample as positions in each class's
   image order and cuts every folder into work items of at most :data:`BATCH` images
   (:class:`Batch`: the folder and the positions of its images to keep).
3. :func:`resize_batch` (in the worker processes) lists its folder again, the same way, and
   decodes, resizes and encodes its images, and hands the chunks to the writer
   (:mod:`posepipe.io.handover`): in the result, or from worker processes in a shard file of
   the batch's, so that no image passes through the pipes of a pool or a dask scheduler.
4. :class:`RenderedWriter` writes ``rendered.h5`` (docs/contracts.md) as the batches arrive:
   each image's chunk and its row of every column (class, model, path, angles, rotations),
   the disk writing it meanwhile (:func:`posepipe.core.files.flushed_while_written`).

Convention: degrees for angles; ``theta = wrap(-tilt)`` to (-180, 180]; rotations act on
    column vectors (object to camera), ``rotation`` camera and ``rotation_paper`` paper
    (posepipe.geometry).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.core.files import flushed_while_written
from posepipe.geometry.so3 import rotation_columns, viewpoint_to_rotmat, wrap_degrees
from posepipe.io.gathered_rows import BlockWriter, GatheredRows
from posepipe.io.h5 import STR
from posepipe.io.handover import INLINE, Handed, Handover, Receiver
from posepipe.io.image_stacks import create_image_stack, encode_chunk, write_chunk
from posepipe.names import ANGLE_KEYS, CONVENTIONS
from posepipe.pascal3d.layout import CLASS_OF_SYNSET, CLASSES

NAME = re.compile(r"^(?P<synset>\d{8})_(?P<model>[0-9A-Za-z]+)_a(?P<a>-?\d+)_e(?P<e>-?\d+)_t(?P<t>-?\d+)"
                  r"_d(?P<d>-?\d+)\.(?P<ext>png|jpg|jpeg|PNG|JPG|JPEG)$")
EXTENSIONS = {".png", ".jpg", ".jpeg"}
NUMBER_COLUMNS = ANGLE_KEYS + ("distance", "tilt")
BATCH = 256            # images a work item, at most (a folder of more is cut into several)
ROWS_A_CHUNK = 16384   # HDF5 chunk of the columns, in rows
SHOWN_BAD = 20         # badly named files kept for the log; the rest are counted


def parse_name(name: str) -> dict | None:
    """The fields of a Render-for-CNN file name, or None when it does not parse.

    Convention: degrees; ``theta = wrap(-tilt)`` to (-180, 180].
    """
    m = NAME.match(name)
    if not m:
        return None
    tilt = float(m.group("t"))
    return {"synset": m.group("synset"), "model": m.group("model"), "azimuth": float(m.group("a")),
            "elevation": float(m.group("e")), "tilt": tilt, "theta": float(wrap_degrees(-tilt)),
            "distance": float(m.group("d"))}


def _why_refused(rel: str, synset: str, cls: str | None, fields: dict | None) -> str | None:
    """Why an image file of the synset folder ``synset`` is left out, or None when it is kept."""
    parts = rel.split("/")
    if fields is None:
        return "name is not {synset}_{md5}_a{az}_e{el}_t{tilt}_d{dist}.{png|jpg}"
    if cls is None:
        return f"folder {synset} is not the synset of one of the 12 classes"
    if fields["synset"] != synset or (len(parts) == 3 and fields["model"] != parts[1]):
        return "synset or model id in the name disagrees with its folders"
    return None


@lru_cache(maxsize=4)
def folder_images(tree: str, folder: str, known: bool = True) -> tuple[tuple[tuple[str, dict], ...],
                                                                       tuple[tuple[str, str], ...]]:
    """The image files directly in ``tree/folder`` sorted by name: ``(kept (rel, fields), bad (rel, why))``.
    The same function lists a folder for the index and for the workers, so both see one order.
    ``known``: whether the folder's synset is one of a class (else every file is refused)."""
    top = folder.split("/")[0]
    cls = top if known else None
    kept, bad = [], []
    with os.scandir(os.path.join(tree, folder)) as entries:
        names = sorted(e.name for e in entries if e.is_file() and os.path.splitext(e.name)[1].lower() in EXTENSIONS)
    for name in names:
        rel = f"{folder}/{name}"
        fields = parse_name(name)
        why = _why_refused(rel, top, cls, fields)
        if why is None:
            kept.append((rel, fields))
        else:
            bad.append((rel, why))
    return tuple(kept), tuple(bad)


@dataclass
class TreeIndex:
    """What the walk keeps: per class its folders (relative) and their image counts, in walk
    order; the badly named files (first :data:`SHOWN_BAD`, and how many in all)."""

    tree: Path
    folders: dict[str, list[tuple[str, int]]]
    bad: list[tuple[str, str]] = field(default_factory=list)
    bad_count: int = 0

    def count(self, cls: str) -> int:
        return sum(n for _, n in self.folders[cls])


def _walk(tree: Path, synset: str):
    """Folders below ``tree/synset`` (itself included), relative, top-down, sorted."""
    for root, dirs, _ in os.walk(tree / synset):
        dirs.sort()
        yield Path(root).relative_to(tree).as_posix()


def index_tree(tree: Path, classes: list[str], class_of_synset: dict[str, str] = CLASS_OF_SYNSET) -> TreeIndex:
    """Walk the tree (see the module docstring, step 1); folders of synsets that are not one of the
    classes of ``class_of_synset`` (synset -> class; default Pascal3D+'s 12) count as badly named."""
    index = TreeIndex(Path(tree), {c: [] for c in classes})
    for synset_dir in sorted(p for p in Path(tree).iterdir() if p.is_dir()):
        cls = class_of_synset.get(synset_dir.name)
        if cls is not None and cls not in classes:
            continue
        for folder in _walk(Path(tree), synset_dir.name):
            kept, bad = folder_images(str(tree), folder, cls is not None)
            folder_images.cache_clear()  # the walk reads each folder once; keep no listing
            if bad:
                index.bad += list(bad[:max(0, SHOWN_BAD - len(index.bad))])
                index.bad_count += len(bad)
            if kept and cls is not None:
                index.folders[cls].append((folder, len(kept)))
    return index


@dataclass(frozen=True)
class Batch:
    """One work item: up to :data:`BATCH` images of one folder, by their positions in its sorted
    listing, with the class, the size to resize to and the codec; ``index``: its place in the
    run (its shard file's name), ``handover``: how its chunks reach the writer."""

    tree: str
    folder: str
    positions: tuple[int, ...]
    cls: str
    size: int
    codec: object
    index: int = 0
    handover: Handover = INLINE


def plan_batches(index: TreeIndex, per_class: int, seed: int, size: int, codec,
                 number: Callable[[str], int] = CLASSES.index) -> tuple[list[Batch], dict[str, int]]:
    """The work items in class, then folder, then name order, and the images kept a class.
    ``per_class > 0``: a seeded sample of that many images a class (its positions drawn with
    ``default_rng([seed, number(class)])`` among the class's images in index order; ``number``:
    the class's index in Pascal3D+'s 12 by default)."""
    batches, kept = [], {}
    for cls, folders in index.folders.items():
        total = sum(n for _, n in folders)
        chosen = None
        if per_class > 0 and total > per_class:
            rng = np.random.default_rng([int(seed), number(cls)])
            chosen = np.sort(rng.choice(total, size=per_class, replace=False))
        kept[cls] = total if chosen is None else len(chosen)
        start = 0
        for folder, count in folders:
            if chosen is None:
                positions = np.arange(count)
            else:
                lo, hi = np.searchsorted(chosen, [start, start + count])
                positions = chosen[lo:hi] - start
            start += count
            for k in range(0, len(positions), BATCH):
                batches.append(Batch(str(index.tree), folder, tuple(int(p) for p in positions[k:k + BATCH]), cls,
                                     size, codec, index=len(batches)))
    return batches, kept


@dataclass(frozen=True)
class BatchResult:
    """Per image of a batch: ``(relative path, fields, error line or None)`` (``rows``), and the
    chunks of the images read (those without an error, in order) on their way to the writer."""

    cls: str
    rows: tuple[tuple[str, dict, str | None], ...]
    chunks: Handed = Handed()
    changed: str | None = None


def resize_batch(batch: Batch) -> BatchResult:
    """Decode and resize the images of one batch (a worker process)."""
    import cv2

    from posepipe.geometry.crops import crop_image
    from posepipe.io.images import read_image_rgb

    cv2.setNumThreads(1)
    kept, _ = folder_images(batch.tree, batch.folder)
    if batch.positions and batch.positions[-1] >= len(kept):
        return BatchResult(batch.cls, (), changed=f"{os.path.join(batch.tree, batch.folder)}: the folder has fewer "
                                                  "images than when the tree was indexed")
    rows, chunks = [], []
    for position in batch.positions:
        rel, fields = kept[position]
        try:
            image = read_image_rgb(os.path.join(batch.tree, rel))
        except InputError as exc:
            rows.append((rel, fields, exc.line()))
            continue
        h, w = image.shape[:2]
        crop = crop_image(image, [1, 1, w, h], batch.size, "stretch")
        rows.append((rel, fields, None))
        chunks.append(encode_chunk(crop, batch.codec))
    return BatchResult(batch.cls, tuple(rows), batch.handover.put(chunks, f"{batch.index:07d}"))


class RenderedWriter(BlockWriter):
    """``rendered.h5`` written as the batches arrive (see the module docstring): ``count`` rows
    at most, shrunk to the rows written by :meth:`close`. Each image's chunk is stored as it
    arrives; the rows of the columns are gathered and written :attr:`block` rows at a time (a
    rotation column's chunk), one HDF5 write a column and block instead of one a batch."""

    def __init__(self, path: Path, count: int, size: int, codec, root: str):
        self.file = h5py.File(path, "w", track_order=True)
        self.images = create_image_stack(self.file, "images", count, size, codec)
        rows = max(1, min(count, ROWS_A_CHUNK))
        self.strings = {name: self.file.create_dataset(name, shape=(count,), dtype=STR, chunks=(rows,))
                        for name in ("class", "model", "path")}
        self.numbers = {name: self.file.create_dataset(name, shape=(count,), dtype=np.float64, chunks=(rows,))
                        for name in NUMBER_COLUMNS}
        self.rotations: dict[str, h5py.Dataset] = {}
        self.file.attrs["root"] = root
        self.file.attrs["size"] = size
        self.block = max(1, min(count, ROWS_A_CHUNK // 8))
        self._capacity = count
        self.rows = GatheredRows((*self.strings, *self.numbers))  # the column rows not yet written

    def add(self, cls: str, rows: list[tuple[str, dict, bytes]]) -> None:
        """Append the rows of one batch: ``(relative path, fields, chunk)``."""
        if not rows:
            return
        for k, (_, _, chunk) in enumerate(rows):
            write_chunk(self.images, self.count + k, chunk)
        values = {"class": np.array([cls] * len(rows), dtype=object),
                  "model": np.array([f["model"] for _, f, _ in rows], dtype=object),
                  "path": np.array([rel for rel, _, _ in rows], dtype=object)}
        for name in NUMBER_COLUMNS:
            values[name] = np.array([f[name] for _, f, _ in rows], dtype=np.float64)
        self._gather(values, len(rows))

    def _write_rows(self, end: int) -> None:
        """Write the gathered rows of every column up to row ``end``; the rest waits."""
        a = self.written
        columns = self.rows.take(end)
        for name in self.strings:
            self.strings[name][a:end] = columns[name]
        for name in NUMBER_COLUMNS:
            self.numbers[name][a:end] = columns[name]
        angles = [columns[k] for k in ANGLE_KEYS]
        camera, paper = (viewpoint_to_rotmat(*angles, c).reshape(-1, 3, 3) for c in CONVENTIONS)
        for name, values in rotation_columns(camera, paper).items():
            if name not in self.rotations:
                self.rotations[name] = self.file.create_dataset(
                    name, shape=(self._capacity,) + values.shape[1:], dtype=values.dtype,
                    chunks=(self.block,) + values.shape[1:])
            self.rotations[name][a:end] = values

    def close(self) -> int:
        """Write the gathered rows, shrink every dataset to the rows written, close; returns the
        row count."""
        try:
            self._write_gathered()
            for ds in [self.images, *self.strings.values(), *self.numbers.values(), *self.rotations.values()]:
                if ds.shape[0] != self.count:
                    ds.resize(self.count, axis=0)
        finally:
            self.file.close()
        return self.count

    def __enter__(self) -> RenderedWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_rendered(writer: RenderedWriter, results, unreadable: Callable[[str], None]) -> dict[str, int]:
    """Write the images and rows of ``results`` (:func:`resize_batch` of the batches, in order)
    with ``writer``; ``unreadable(error line)`` is told of each image that could not be read (it
    may raise). Returns the images written a class. The caller closes ``writer``, after the
    workers' shard files are gone (on a full disk, their space is what closing the file needs)."""
    written: dict[str, int] = {}
    with Receiver() as receiver, flushed_while_written(writer.file.filename):  # the disk writes meanwhile
        for result in results:
            if result.changed:
                raise InputError(f"{result.changed}; nothing was written",
                                 hint="do not change the tree while it is being prepared")
            read = []
            for rel, fields, error in result.rows:
                if error is None:
                    read.append((rel, fields))
                else:
                    unreadable(error)
            if len(read) != len(result.chunks):
                raise ValueError(f"{len(result.chunks)} chunks for the {len(read)} images read of a batch")
            with receiver.take(result.chunks) as chunks:
                writer.add(result.cls, [(rel, fields, chunk) for (rel, fields), chunk in zip(read, chunks)])
            written[result.cls] = written.get(result.cls, 0) + len(read)
    return written
