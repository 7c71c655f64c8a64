"""Writing a file so that a reader never sees it half-written: into a temporary file beside it,
renamed into place (an atomic rename on POSIX file systems).

Stage outputs go through the executor's own install step (posepipe.core.executor), which also
keeps the replaced version until the rename; this is for the single files written beside them
(checkpoints, MAT records, the digest table). :func:`flushed_while_written` hands a large file
to the disk while it is being written, so that its final fsync is short, and
:func:`start_writeback` has the disk start on bytes just written, without waiting for them. :data:`TMP_PREFIX`
names the executor's temporary outputs, :func:`final_path` reads a path through them.
"""

from __future__ import annotations

import ctypes
import os
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TMP_PREFIX = ".posepipe-tmp-"  # a stage's temporary output: <TMP_PREFIX><output name>-<pid> (core.executor)
_TEMPORARY = re.compile(rf"^{re.escape(TMP_PREFIX)}(.+?)(?:-\d+)+$")


def final_path(path) -> str:
    """``path`` with each temporary output's name in it (``.posepipe-tmp-<name>-<pid>``) as its
    final one: the file a user knows."""
    parts = os.fspath(path).split(os.sep)
    return os.sep.join(m.group(1) if (m := _TEMPORARY.match(part)) else part for part in parts)


def write_bytes_atomically(path: Path | str, data: bytes, *, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` through ``.<name>.tmp-<pid>`` and one rename. ``fsync``: flush
    the bytes to the disk before the rename (a checkpoint that must survive a power cut)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


FLUSH_EVERY_S = 0.25  # how often flushed_while_written hands a growing file's new bytes to the disk


@contextmanager
def flushed_while_written(path: Path | str, every_s: float = FLUSH_EVERY_S) -> Iterator[None]:
    """While the block writes the file ``path`` (which exists), a thread hands what has been
    written so far to the disk every ``every_s`` seconds (``fdatasync`` of a descriptor of its
    own), so that the ``fsync`` that ends the writing finds little left to write: the disk writes
    while the processor works, instead of after it. The file's bytes are whatever the block
    writes; the thread has stopped when the block is left."""
    fd = os.open(path, os.O_RDONLY)
    stop = threading.Event()

    def flush() -> None:
        while not stop.wait(every_s):
            try:
                os.fdatasync(fd)
            except OSError:  # a file system that cannot: the final fsync does it all
                return

    thread = threading.Thread(target=flush, name=f"posepipe-flush-{Path(path).name}", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        os.close(fd)


_SYNC_FILE_RANGE_WRITE = 2  # Linux's <linux/fs.h>: start writing the range's dirty pages, do not wait
_sync_file_range: Any = None  # libc's, once looked up; False where there is none


def _libc_sync_file_range():
    global _sync_file_range
    if _sync_file_range is None:
        try:
            function = ctypes.CDLL(None, use_errno=True).sync_file_range
        except (AttributeError, OSError):  # not Linux (or no libc to ask): nothing to start
            _sync_file_range = False
        else:
            function.argtypes = (ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint)
            function.restype = ctypes.c_int
            _sync_file_range = function
    return _sync_file_range


def start_writeback(fd: int, offset: int, length: int) -> None:
    """Have the disk start writing the bytes ``[offset, offset + length)`` of the open file
    ``fd`` that are still only in memory, and return without waiting for it (Linux's
    ``sync_file_range`` with ``SYNC_FILE_RANGE_WRITE``). A writer that calls it on what it has
    just written keeps the disk busy alongside the processor, so that the ``fsync`` that ends
    the file has little left to wait for. It promises nothing about durability (that fsync
    does); elsewhere than Linux, and where the file system cannot, it does nothing."""
    function = _libc_sync_file_range()
    if function and length > 0:
        # a refusal (EINVAL: a file system that cannot; ESPIPE: a pipe) changes nothing
        function(int(fd), int(offset), int(length), _SYNC_FILE_RANGE_WRITE)
