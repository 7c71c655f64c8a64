"""The stored bytes of one image chunk under each codec of the image stacks.

Kept apart from :mod:`posepipe.io.image_stacks` (HDF5) so that a worker process that only
encodes images imports numpy and the codecs, not HDF5: a fresh worker starts sooner. The
codecs and their framing: the docstring of :mod:`posepipe.io.image_stacks`.
"""

from __future__ import annotations

import struct
import zlib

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


def gzip_level(codec) -> int:
    """The zlib level of a ``gzip`` codec (a legacy gzip level as it is, else :data:`LEVEL`)."""
    return int(codec) if isinstance(codec, (int, np.integer)) and int(codec) > 0 else LEVEL


def _lz4_chunk(data: memoryview) -> bytes:
    block = lz4.block.compress(data, mode="default", store_size=False)
    if len(block) >= len(data):  # the filter stores a block LZ4 cannot shrink as it is
        block = data.tobytes()
    return struct.pack(">QII", len(data), len(data), len(block)) + block


def encode_chunk(image: np.ndarray, codec=DEFAULT_CODEC) -> bytes:
    """The stored bytes of one uint8 image chunk under ``codec`` (the docstring of
    :mod:`posepipe.io.image_stacks`).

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
        return zlib.compress(data, gzip_level(codec))
    return data.tobytes()
