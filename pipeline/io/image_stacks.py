"""Image stacks written chunk by chunk from worker processes (``crops.h5``, ``rendered.h5``).

Compression is the costliest step of cropping (gzip of a 224 x 224 x 3 crop takes longer than
decoding its JPEG), so the workers compress each crop themselves and the writing process only
stores the finished chunk with ``write_direct_chunk``. With the default level 1 the bytes are
exactly those h5py's own gzip filter writes (zlib level 1, no shuffle), so readers see an
ordinary gzip-1 dataset, one image a chunk (the contract of ``docs/contracts.md``). Level 0
stores chunks uncompressed (faster, larger; readers need nothing different).
"""

from __future__ import annotations

import zlib

import h5py
import numpy as np


def encode_chunk(image: np.ndarray, level: int) -> bytes:
    """The stored bytes of one ``(S, S, 3)`` uint8 chunk: zlib at ``level``, or raw at 0."""
    data = np.ascontiguousarray(image, dtype=np.uint8).tobytes()
    return zlib.compress(data, int(level)) if level > 0 else data


def create_image_stack(group: h5py.Group, name: str, count: int, size: int, level: int) -> h5py.Dataset:
    """An uint8 ``(count, size, size, 3)`` dataset, one image a chunk, gzip ``level`` (0: none)."""
    kwargs = dict(compression="gzip", compression_opts=int(level)) if level > 0 else {}
    return group.create_dataset(name, shape=(count, size, size, 3), dtype=np.uint8, chunks=(1, size, size, 3),
                                shuffle=False, **kwargs)
