"""Image stacks compressed in the worker processes and stored as finished chunks.

Used for ``crops.h5`` ``images``, ``jitter.h5`` ``patches`` and ``rendered.h5`` ``images``:
uint8 ``(N, S, S, 3)``, one image a chunk (training, ``--preview`` and ``evaluate`` read one
image at a time, so a chunk is exactly what a reader asks for). Compression is the costliest
step of writing such a stack, so the workers encode each image themselves
(:func:`encode_chunk`) and the writing process only stores the bytes with
``write_direct_chunk``: compression runs on every core, and no image is copied in the writer.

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

import struct
import zlib

import h5py
import hdf5plugin
import lz4.block
import numpy as np
import zstandard

CODECS = ("lz4", "zstd", "gzip", "none")
DEFAULT_CODEC = "lz4"
LEVEL = 1  # gzip and zstd level: the contract's gzip-1, and zstd's fastest standard level

# one compressor per process (zstandard compressors are not thread-safe)
_ZSTD: dict[int, zstandard.ZstdCompressor] = {}


def codec_name(codec) -> str:
    """The codec name of ``codec``: one of :data:`CODECS`, or a legacy gzip level (int:
    0 means ``none``, 1-9 ``gzip`` -- only level 1 is still written as such)."""
    if isinstance(codec, (int, np.integer)) and not isinstance(codec, bool):
        return "none" if int(codec) == 0 else "gzip"
    if codec not in CODECS:
        raise ValueError(f"unknown image codec {codec!r} (one of {', '.join(CODECS)})")
    return codec


def _gzip_level(codec) -> int:
    return int(codec) if isinstance(codec, (int, np.integer)) and int(codec) > 0 else LEVEL


def _lz4_chunk(data: memoryview) -> bytes:
    block = lz4.block.compress(data, mode="default", store_size=False)
    if len(block) >= len(data):  # the filter stores a block LZ4 cannot shrink as it is
        block = data.tobytes()
    return struct.pack(">QII", len(data), len(data), len(block)) + block


def encode_chunk(image: np.ndarray, codec=DEFAULT_CODEC) -> bytes:
    """The stored bytes of one uint8 image chunk under ``codec`` (see the module docstring).

    ``codec`` is a name of :data:`CODECS` or, as before, a gzip level (0: uncompressed).
    Deterministic: the same image and codec give the same bytes in any process.
    """
    data = np.ascontiguousarray(image, dtype=np.uint8).data.cast("B")  # no copy
    name = codec_name(codec)
    if name == "lz4":
        return _lz4_chunk(data)
    if name == "zstd":
        compressor = _ZSTD.get(LEVEL)
        if compressor is None:
            compressor = _ZSTD[LEVEL] = zstandard.ZstdCompressor(level=LEVEL, write_content_size=True,
                                                                 write_checksum=False)
        return compressor.compress(data)
    if name == "gzip":
        return zlib.compress(data, _gzip_level(codec))
    return data.tobytes()


def dataset_filter(codec=DEFAULT_CODEC) -> dict:
    """The ``create_dataset`` keyword arguments of the HDF5 filter that stores ``codec`` chunks."""
    name = codec_name(codec)
    if name == "lz4":
        return dict(hdf5plugin.LZ4(nbytes=0))
    if name == "zstd":
        return dict(hdf5plugin.Zstd(clevel=LEVEL))
    if name == "gzip":
        return dict(compression="gzip", compression_opts=_gzip_level(codec))
    return {}


def create_image_stack(group: h5py.Group, name: str, count: int, size: int, codec=DEFAULT_CODEC,
                       resizable: bool = False) -> h5py.Dataset:
    """An uint8 ``(count, size, size, 3)`` dataset, one image a chunk, filtered for ``codec``
    (a name of :data:`CODECS`, or a legacy gzip level); ``resizable`` makes the first axis
    unlimited (rows appended as they come). The codec name is stored in its ``codec`` attr."""
    maxshape = (None, size, size, 3) if resizable else None
    ds = group.create_dataset(name, shape=(count, size, size, 3), maxshape=maxshape, dtype=np.uint8,
                              chunks=(1, size, size, 3), shuffle=False, **dataset_filter(codec))
    ds.attrs["codec"] = codec_name(codec)
    return ds


def write_chunk(dataset: h5py.Dataset, row: int, chunk: bytes) -> None:
    """Store one encoded image (from :func:`encode_chunk`) as row ``row`` of ``dataset``."""
    dataset.id.write_direct_chunk((int(row), 0, 0, 0), chunk, filter_mask=0)
