"""Writing a file so that a reader never sees it half-written: into a temporary file beside it,
renamed into place (an atomic rename on POSIX file systems).

Stage outputs go through the executor's own install step (posepipe.core.executor), which also
keeps the replaced version until the rename; this is for the single files written beside them
(checkpoints, MAT records, the digest table). :func:`flushed_while_written` hands a large file
to the disk while it is being written, so that its final fsync is short. :data:`TMP_PREFIX`
names the executor's temporary outputs, :func:`final_path` reads a path through them.
"""

from __future__ import annotations

import os
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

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
