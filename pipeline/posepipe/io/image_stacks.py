"""Image stacks compressed in the worker processes and stored as finished chunks.

Used for ``crops.h5`` ``images``, ``jitter.h5`` ``patches`` and ``rendered.h5`` ``images``:
uint8 ``(N, S, S, 3)``, one image a chunk (training, ``--preview`` and ``evaluate`` read one
image at a time, so a chunk is exactly what a reader asks for). Compression is the costliest
step of writing such a stack, so the workers encode each image themselves
(:func:`encode_chunk`) and the writing process only stores the bytes with
``write_direct_chunk``: compression runs on every core, and no image is copied in the writer.
The encoding itself lives in :mod:`posepipe.io.image_codecs` (no HDF5 there: a worker that
only encodes imports less).

Stored in place: an uncompressed (``none``) stack can also be made with every chunk allocated
at once (:func:`create_image_stack` with ``in_place``, no fill written, in a file opened with
:func:`in_place_file_options`: each row on pages of its own); each row's chunk then
has its byte offset in the file from the start (:func:`row_offsets`), and the workers write the
raw pixels there themselves (:meth:`posepipe.io.handover.Handover.stream`), so that no image
passes through the writing process at all. The file's bytes are the same whoever writes a row.

Codecs (:data:`CODECS`), all lossless; the bytes a worker makes are the bytes the HDF5 filter
stores, so a file reads back with the ordinary filter pipeline:

- ``lz4`` (the default): LZ4 block compression in the framing of the HDF5 LZ4 filter (id
  32004, ``hdf5plugin.LZ4``): an 8-byte big-endian original size, a 4-byte big-endian block
  size, then per block a 4-byte big-endian compressed size and the LZ4 block (the raw bytes
  when LZ4 does not make the block smaller). One block per image.
- ``zstd``: one Zstandard frame at level 1, content size in the header (HDF5 filter id 32015,
  ``hdf5plugin.Zstd``).
- ``gzip``: a zlib stream at level 1, no shuffle: exactly what HDF5's own deflate filter
  stores, readable by any HDF5 reader without plugins.
- ``none``: the raw bytes, no filter.

Reading ``lz4`` or ``zstd`` stacks needs the filters registered: importing ``hdf5plugin``
does it, and :mod:`posepipe.io.h5` (which every reader of these files imports) imports it.
Speed and bytes per 224 px patch of each codec: the records of bench/jitter.py and
bench/prepare_crop.py (bench/results/README.md).
"""

from __future__ import annotations

import errno
import os

import h5py
import hdf5plugin
import numpy as np

from posepipe.io.image_codecs import CODECS, DEFAULT_CODEC, LEVEL, codec_name, encode_chunk, gzip_level

__all__ = ["CODECS", "DEFAULT_CODEC", "LEVEL", "PAGE_BYTES", "codec_name", "create_image_stack", "dataset_filter",
           "encode_chunk", "in_place_file_options", "reserve_rows", "row_bytes", "row_offsets", "write_chunk"]


def dataset_filter(codec=DEFAULT_CODEC) -> dict:
    """The ``create_dataset`` keyword arguments of the HDF5 filter that stores ``codec`` chunks."""
    name = codec_name(codec)
    if name == "lz4":
        return dict(hdf5plugin.LZ4(nbytes=0))
    if name == "zstd":
        return dict(hdf5plugin.Zstd(clevel=LEVEL))
    if name == "gzip":
        return dict(compression="gzip", compression_opts=gzip_level(codec))
    return {}


def create_image_stack(group: h5py.Group, name: str, count: int, size: int, codec=DEFAULT_CODEC,
                       resizable: bool = False, in_place: bool = False) -> h5py.Dataset:
    """An uint8 ``(count, size, size, 3)`` dataset, one image a chunk, filtered for ``codec``
    (a name of :data:`CODECS`, or a legacy gzip level); ``resizable`` makes the first axis
    unlimited (rows appended as they come). The codec name is stored in its ``codec`` attr.

    ``in_place`` (``none`` only, not resizable): every chunk allocated when the dataset is made
    and no fill value ever written, so that each row has its place in the file from the start
    (:func:`row_offsets`) and is written there once, by whoever cuts it."""
    maxshape = (None, size, size, 3) if resizable else None
    placed = {}
    if in_place:
        if resizable or codec_name(codec) != "none":
            raise ValueError("an image stack stored in place is uncompressed (codec none) and of a fixed size")
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
        placed = {"dcpl": dcpl, "fill_time": "never"}
    ds = group.create_dataset(name, shape=(count, size, size, 3), maxshape=maxshape, dtype=np.uint8,
                              chunks=(1, size, size, 3), shuffle=False, **dataset_filter(codec), **placed)
    ds.attrs["codec"] = codec_name(codec)
    return ds


def write_chunk(dataset: h5py.Dataset, row: int, chunk: bytes) -> None:
    """Store one encoded image (from :func:`encode_chunk`) as row ``row`` of ``dataset``."""
    dataset.id.write_direct_chunk((int(row), 0, 0, 0), chunk, filter_mask=0)


PAGE_BYTES = 4096  # each row stored in place starts on a page of its own


def in_place_file_options(size: int) -> dict:
    """The ``h5py.File`` keyword arguments of a file that will hold an image stack of side ``size``
    stored in place: every allocation of at least a row's bytes starts on a 4 KiB boundary, so that
    no page of the file holds bytes of two rows (two workers, on one machine or on several
    sharing a file system, never write into the same page), at the cost of padding each row up
    to its last page (0.7% at 224 px)."""
    return {"alignment_threshold": int(size) * int(size) * 3, "alignment_interval": PAGE_BYTES}


def row_offsets(dataset: h5py.Dataset) -> np.ndarray:
    """The byte offset in its file of each row's chunk of an image stack made ``in_place``
    (int64, one a row; every chunk allocated, so every row has one)."""
    offsets = np.full(dataset.shape[0], -1, dtype=np.int64)

    def note(chunk) -> None:
        offsets[chunk.chunk_offset[0]] = chunk.byte_offset

    dataset.id.chunk_iter(note)
    if (offsets < 0).any():
        raise ValueError(f"{dataset.name}: {int((offsets < 0).sum())} rows have no chunk allocated")
    return offsets


def row_bytes(dataset: h5py.Dataset) -> int:
    """The bytes of one uncompressed row (chunk) of an image stack."""
    return int(np.prod(dataset.shape[1:])) * dataset.dtype.itemsize


def reserve_rows(path, offsets: np.ndarray, nbytes: int) -> None:
    """Reserve the disk blocks of the rows at ``offsets`` (``nbytes`` each) of the file ``path``
    (``posix_fallocate`` over their span), so that a disk too small fails here, as
    ``OSError(ENOSPC)``, before any work, and never in a worker's write. Where the file system
    cannot reserve (``EOPNOTSUPP``, ``EINVAL``) nothing is done: the writes find out."""
    if len(offsets) == 0:
        return
    start, end = int(offsets.min()), int(offsets.max()) + int(nbytes)
    fd = os.open(path, os.O_WRONLY)
    try:
        os.posix_fallocate(fd, start, end - start)
    except OSError as exc:
        if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            raise OSError(exc.errno, exc.strerror, os.fspath(path)) from None  # named: one clear line
    finally:
        os.close(fd)
