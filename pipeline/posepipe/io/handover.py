"""Encoded image chunks handed from the worker processes to the process that writes them.

The stages that store images compress them in their workers (:mod:`posepipe.io.image_stacks`)
and one process writes the HDF5 file, each chunk with ``write_direct_chunk`` in the order it
always did. Sent back in the results, every chunk (about 120 KiB a 224 px crop) is pickled in
the worker, sent through the pool's pipe, received and unpickled: the writer spent about as
much CPU receiving the chunks as storing them. A work item instead hands its chunks over
(:meth:`Handover.put`, in the worker) and returns a small :class:`Handed`; the writer takes the
chunks (:class:`Receiver`, views where it can: ``write_direct_chunk`` takes any buffer) and
stores them. The output is the same file, byte for byte, whichever way the chunks came.

Three ways (:func:`handover_for` picks one for a runner):

- ``inline``: the chunks travel in the result (one process, or threads: nothing is copied).
- ``ring`` (loky workers on this machine): each worker process writes into a ring file of its
  own (:data:`RING_BYTES`), mapped into memory by the worker and by the writer, and returns the
  chunks' position and lengths; the writer stores each chunk from a view of its mapping, then
  advances the ring's tail (the first 8 bytes of the file), which the worker waits for when the
  ring is full of chunks the writer has not stored yet. The same pages are used round after
  round: after the first round nothing is allocated, and the chunks are copied once in the
  worker and once by the kernel into the output. It cannot deadlock: a worker waits only for
  its own earlier work items' chunks, and the writer takes the results in item order, so the
  item it waits for next is one whose worker has nothing older left in its ring (a work item
  larger than the ring hands its chunks inline).
- ``shard`` (dask): each work item writes one file (a shard: the chunks one after the other)
  into the folder, in the work directory, which the workers share with the writing process as
  they share the dataset they read; the writer reads it at once and removes it. Nothing large
  goes through the scheduler.

The ring and shard files lie in a folder beside the stage's temporary output
(:func:`handover_for`: ``<output>-handover-<token>``), removed when the stage leaves it, whatever
happens; a killed run's folder is removed by the executor's clean-up of the output's leftovers
before the next run. Nothing in it looks like an output (no reader opens these files).
"""

from __future__ import annotations

import mmap
import os
import shutil
import struct
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from posepipe.core.errors import InputError

SUFFIX = "-handover"
RING_BYTES = 32 << 20  # each loky worker's ring: a few work items of chunks ahead of the writer
HEADER = mmap.PAGESIZE  # the ring file's header (the tail, 8 bytes), the chunks after it
WAIT_S = 0.0005  # a worker's poll of the tail while its ring is full
MODES = ("inline", "ring", "shard")


@dataclass(frozen=True)
class Handed:
    """A work item's chunks on their way to the writer: the ``chunks`` themselves (inline), or
    the ``path`` of the ring file (``start``: the position of the first chunk) or of the shard
    file (``start`` -1) that holds them, and each chunk's length in bytes."""

    chunks: tuple = ()
    path: str = ""
    start: int = -1
    lengths: tuple[int, ...] = ()

    def __len__(self) -> int:
        return len(self.lengths) if self.path else len(self.chunks)


def placements(start: int, lengths: Sequence[int], size: int) -> tuple[list[int], int]:
    """Positions in a ring of ``size`` bytes of chunks of ``lengths`` written from position
    ``start`` on (positions count every byte ever written; a chunk that would cross the ring's
    end starts at the next multiple of ``size``, so each chunk is contiguous), and the position
    after the last."""
    positions, position = [], int(start)
    for length in lengths:
        if position % size + length > size:
            position = (position // size + 1) * size
        positions.append(position)
        position += int(length)
    return positions, position


@dataclass(frozen=True)
class Handover:
    """How work items hand their chunks to the writer (picklable: it travels with the items):
    ``mode`` (one of :data:`MODES`) and the ``folder`` of the ring and shard files."""

    mode: str = "inline"
    folder: str = ""
    ring_bytes: int = RING_BYTES

    def put(self, chunks: Sequence[bytes], name: str) -> Handed:
        """Hand ``chunks`` over (in the worker); ``name``: the work item's, unique in the run
        (its shard file's name)."""
        if self.mode == "ring":
            return _worker_ring(self.folder, self.ring_bytes).put(chunks)
        if self.mode == "shard":
            return write_shard(os.path.join(self.folder, f"{name}.chunks"), chunks)
        return Handed(chunks=tuple(chunks))


INLINE = Handover()


@contextmanager
def handover_for(output: Path | str, runner) -> Iterator[Handover]:
    """The handover of a stage writing ``output`` (its temporary output) with ``runner``
    (:class:`posepipe.core.parallel.Runner`): ``ring`` for loky workers, ``shard`` for dask,
    else ``inline``; the folder of its files (``<output>-handover-<token>``, a token of its own
    for each run) is made and removed on leaving."""
    if not runner.in_other_processes:
        yield INLINE
        return
    # a name of its own for each run: a pool's workers outlive a run and keep their ring until the next
    folder = Path(f"{os.fspath(output)}{SUFFIX}-{os.urandom(6).hex()}")
    folder.mkdir(parents=True)
    try:
        yield Handover("shard" if runner.backend == "dask" else "ring", str(folder), RING_BYTES)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# --------------------------------------------------------------------------- shards (dask)

def write_shard(path: Path | str, chunks: Sequence[bytes]) -> Handed:
    """Write ``chunks`` one after the other into the file ``path`` (replaced if it is there: a
    work item run again writes its shard again)."""
    with open(path, "wb") as fh:
        for chunk in chunks:
            fh.write(chunk)
    return Handed(path=os.fspath(path), lengths=tuple(len(chunk) for chunk in chunks))


def read_shard(handed: Handed) -> list[memoryview]:
    """The chunks of a shard file (views of its bytes, read at once); the file is removed.

    A shard that is not there (a dask worker on another machine wrote it into a work directory
    this process does not see) or not as long as its chunks is an :class:`InputError` naming it.
    """
    try:
        data = Path(handed.path).read_bytes()
    except FileNotFoundError:
        raise InputError("a worker's chunk file is not here", path=handed.path,
                         hint="with --backend dask the work directory must be on a file system that the "
                              "dask workers share with this machine") from None
    if len(data) != sum(handed.lengths):
        raise InputError(f"a worker's chunk file holds {len(data)} bytes, its {len(handed)} chunks "
                         f"{sum(handed.lengths)}", path=handed.path)
    os.unlink(handed.path)
    view, start, out = memoryview(data), 0, []
    for length in handed.lengths:
        out.append(view[start:start + length])
        start += length
    return out


# --------------------------------------------------------------------------- rings (loky)

class _Ring:
    """A ring file mapped into memory: ``size`` bytes of chunks after a header whose first 8
    bytes are the tail (the position up to which the writer has stored the chunks)."""

    def __init__(self, path: str, size: int, create: bool):
        self.path, self.size = path, int(size)
        flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
        self.fd = os.open(path, flags, 0o600)
        try:
            if create:
                os.ftruncate(self.fd, HEADER + self.size)  # sparse: pages are allocated as first written
            self.map = mmap.mmap(self.fd, HEADER + self.size)
        except BaseException:
            os.close(self.fd)
            raise

    def tail(self) -> int:
        return struct.unpack_from("<Q", self.map, 0)[0]

    def close(self) -> None:
        self.map.close()
        os.close(self.fd)


class _WorkerRing(_Ring):
    """A worker process's end of its ring: writes chunks at the head."""

    def __init__(self, folder: str, size: int):
        for attempt in range(100):  # a name of its own (a later process may get a pid again)
            try:
                super().__init__(os.path.join(folder, f"ring-{os.getpid()}-{attempt}"), size, create=True)
                break
            except FileExistsError:
                continue
        else:
            raise RuntimeError(f"no free ring file name in {folder}")
        self.folder, self.head = folder, 0

    def put(self, chunks: Sequence[bytes]) -> Handed:
        lengths = tuple(len(chunk) for chunk in chunks)
        positions, end = placements(self.head, lengths, self.size)
        if end - self.head > self.size:  # this item alone is larger than the ring
            return Handed(chunks=tuple(chunks))
        while self.tail() < end - self.size:  # full of earlier items' chunks the writer has not stored
            if os.fstat(self.fd).st_nlink == 0:
                raise RuntimeError(f"the writer of {self.path} has gone (its folder was removed)")
            time.sleep(WAIT_S)
        for position, chunk in zip(positions, chunks):
            at = HEADER + position % self.size
            self.map[at:at + len(chunk)] = chunk
        start, self.head = self.head, end
        return Handed(path=self.path, start=start, lengths=lengths)


_RING: _WorkerRing | None = None  # this worker process's ring (of the run whose folder it is in)


def _worker_ring(folder: str, size: int) -> _WorkerRing:
    global _RING
    if _RING is None or _RING.folder != folder or _RING.size != size or os.fstat(_RING.fd).st_nlink == 0:
        if _RING is not None:
            _RING.close()  # a previous run's: its file is gone with its folder
            _RING = None
        _RING = _WorkerRing(folder, size)
    return _RING


class Receiver:
    """The writer's side: ``with receiver.take(handed) as chunks`` gives a work item's chunks
    (views of a ring's mapping or of a shard's bytes, or the chunks themselves), valid inside
    the block; leaving it frees their place in the ring. Items must be taken in item order."""

    def __init__(self):
        self._rings: dict[str, _Ring] = {}

    @contextmanager
    def take(self, handed: Handed) -> Iterator[Sequence]:
        if not handed.path:
            yield handed.chunks
            return
        if handed.start < 0:
            yield read_shard(handed)
            return
        ring = self._rings.get(handed.path)
        if ring is None:
            size = os.stat(handed.path).st_size - HEADER
            ring = self._rings[handed.path] = _Ring(handed.path, size, create=False)
        positions, end = placements(handed.start, handed.lengths, ring.size)
        whole = memoryview(ring.map)
        views = [whole[HEADER + p % ring.size:HEADER + p % ring.size + n] for p, n in zip(positions, handed.lengths)]
        try:
            yield views
        finally:
            for view in views:
                view.release()
            whole.release()
        struct.pack_into("<Q", ring.map, 0, end)  # stored: the worker may write there again

    def close(self) -> None:
        for ring in self._rings.values():
            ring.close()
        self._rings.clear()

    def __enter__(self) -> Receiver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
