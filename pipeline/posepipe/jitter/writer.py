"""Writing ``jitter.h5`` incrementally: per-sample columns and, materialised, the patches.

Materialised, ``patches`` holds one image a flip pair (the unflipped warp; a flipped sample
is its exact mirror) and the per-sample columns ``patch`` (its row of ``patches``) and
``patch_mirrored`` say where each sample's pixels are: half the bytes and half the
compression of one image a sample (readers: :class:`posepipe.jitter.dataset.JitterSource`).

Rows are appended one object at a time as the workers' results arrive (in item order), so
memory is bounded by a few objects' samples. Patches arrive already encoded by the workers
(the bytes the HDF5 filter of the dataset's codec stores, see :mod:`posepipe.io.image_stacks`),
in the result or, from worker processes, in a shard file each work item wrote
(:mod:`posepipe.io.handover`), and are written as finished chunks: compression runs in parallel,
the writer copies nothing more, the disk writes them while the workers warp
(:func:`posepipe.core.files.flushed_while_written`), and the file reads back through the
ordinary filter (``lz4``/``zstd`` with ``hdf5plugin`` imported). The small per-sample
columns (homographies, rotations) are chunked many rows a chunk and stored uncompressed,
always whole chunks (the rows of a started chunk wait), so that no chunk stays in a cache: the
file is opened without HDF5's chunk cache, which HDF5 2.0 sizes at 8 MiB for each open
dataset, about 140 MiB for a lazy ``jitter.h5``'s columns on a long run.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path

import h5py
import numpy as np

from posepipe.core.files import flushed_while_written
from posepipe.io.gathered_rows import BlockWriter, GatheredRows
from posepipe.io.h5 import STR
from posepipe.io.handover import Receiver
from posepipe.io.image_stacks import DEFAULT_CODEC, create_image_stack, write_chunk
from posepipe.jitter.worker import ItemResult

ROW_CHUNK = 4096

# name: (dtype, row shape); all per sample, in order of jitter.h5's rows
COLUMNS = {
    "homography": (np.float64, (3, 3)),
    "object": (np.int64, ()),
    "crop": (np.int64, ()),
    "offset": (np.float64, (3,)),
    "flip": (np.bool_, ()),
    "class": (STR, ()),
    "split": (STR, ()),
    "azimuth": (np.float64, ()),
    "elevation": (np.float64, ()),
    "theta": (np.float64, ()),
    "rotation": (np.float64, (3, 3)),
    "rotation_paper": (np.float64, (3, 3)),
    "rotvec": (np.float64, (3,)),
    "rotvec_paper": (np.float64, (3,)),
    "quat": (np.float64, (4,)),
    "quat_paper": (np.float64, (4,)),
}

# materialised only: where each sample's pixels are in ``patches``
PATCH_COLUMNS = {
    "patch": (np.int64, ()),
    "patch_mirrored": (np.bool_, ()),
}


class JitterWriter(BlockWriter):
    """Append each object's samples (and patches) to an open ``jitter.h5``.

    Patches are stored as they arrive (each an encoded chunk, no copy); the small per-sample
    columns are gathered and written :data:`ROW_CHUNK` rows at a time, one HDF5 write per
    column and chunk instead of one per object. Call :meth:`flush` (or :meth:`close`) after the
    last :meth:`add`: it writes the gathered rows and sets the final number of rows.
    """

    def __init__(self, fh: h5py.File, size: int, materialize: bool, codec: str = DEFAULT_CODEC):
        self.fh = fh
        self.size = int(size)
        self.stored = 0  # images in ``patches``
        self.codec = codec
        self.columns = {**COLUMNS, **(PATCH_COLUMNS if materialize else {})}
        self.datasets = {
            name: fh.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                    chunks=(ROW_CHUNK,) + shape)
            for name, (dtype, shape) in self.columns.items()}
        self.rows = GatheredRows(self.columns)  # the column rows not yet written
        self.block = ROW_CHUNK
        self.patches = None
        self.receiver = Receiver()
        if materialize:
            self.patches = create_image_stack(fh, "patches", 0, self.size, codec, resizable=True)

    def add(self, result: ItemResult) -> None:
        samples, item = result.samples, result.item
        n = len(samples)
        if n == 0:
            return
        values = {"homography": samples.homography, "object": np.full(n, item.object), "crop": np.full(n, item.crop),
                  "offset": samples.offset, "flip": samples.flip, "class": np.array([item.cls] * n, dtype=object),
                  "split": np.array([item.split] * n, dtype=object)}
        values.update({name: samples.targets[name] for name in COLUMNS if name in samples.targets})
        if self.patches is not None:
            m = len(result.patches)
            if len(result.patch_of) != n or m == 0 or result.patch_of.max() >= m:
                raise ValueError(f"object {item.object}: {m} patches do not cover its {n} samples")
            start = self.stored
            if self.patches.shape[0] < start + m:  # grow in steps; flush() sets the final size
                self.patches.resize(max(start + m, self.patches.shape[0] + ROW_CHUNK), axis=0)
            with self.receiver.take(result.patches) as chunks:
                for k, chunk in enumerate(chunks):
                    write_chunk(self.patches, start + k, chunk)
            values.update(patch=start + result.patch_of, patch_mirrored=result.mirrored)
            self.stored += m
        self._gather(values, n)

    def _write_rows(self, end: int) -> None:
        """Write the gathered rows up to row ``end`` (a chunk boundary, or :attr:`count`); the rest waits."""
        start = self.written
        for name, rows in self.rows.take(end).items():
            ds = self.datasets[name]
            ds.resize(end, axis=0)
            ds[start:end] = rows

    def flush(self) -> None:
        """Write the gathered column rows; every dataset then has exactly :attr:`count` rows."""
        self._write_gathered()
        if self.patches is not None and self.patches.shape[0] != self.stored:
            self.patches.resize(self.stored, axis=0)

    close = flush

    def set_attrs(self, attrs: dict) -> None:
        """Set root attributes of the file (in the order given)."""
        self.fh.attrs.update(attrs)

    @classmethod
    @contextmanager
    def create(cls, path: Path | str, size: int, materialize: bool,
               codec: str = DEFAULT_CODEC) -> Iterator[JitterWriter]:
        """A writer of a new ``jitter.h5`` at ``path`` (replaced if there), closed on leaving."""
        with h5py.File(path, "w", rdcc_nbytes=0) as fh, \
                flushed_while_written(path) if materialize else nullcontext():  # patches: to the disk meanwhile
            yield cls(fh, size, materialize, codec)  # (no chunk cache: whole chunks only, module doc)
