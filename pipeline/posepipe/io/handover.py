"""Encoded image chunks handed from worker processes to the process that writes them.

The stages that store images compress them in their workers (:mod:`posepipe.io.image_stacks`)
and one process writes the HDF5 file, each chunk with ``write_direct_chunk`` in the order it
always did. On one machine ``crop`` runs its workers as threads of its own process
(:meth:`posepipe.core.parallel.Runner.in_threads`), and the chunks travel in the results as
they are. Workers in other processes (a dask cluster) do not send the chunks back through the
scheduler: a work item hands them over (:meth:`Handover.put`, in the worker, or one at a time
as it makes them, :meth:`Handover.stream`) and returns a small
:class:`Handed`; the writer takes the chunks (:class:`Receiver`, views of the bytes:
``write_direct_chunk`` takes any buffer) and stores them. The output is the same file, byte for
byte, whichever way the chunks came.

Three ways (:func:`handover_for` picks between the first two for a runner):

- ``inline``: the chunks travel in the result (one process, or threads: nothing is copied).
- ``shard`` (workers in other processes: dask, or loky): each work item writes one file (a
  shard: the chunks one after the other) into the folder, in the work directory, which the
  workers share with the writing process as they share the dataset they read; the writer reads
  it at once and removes it. Nothing large goes through the scheduler.
- ``in_place`` (:func:`in_place`; an uncompressed stack whose chunks were allocated when it was
  made, :func:`posepipe.io.image_stacks.row_offsets`): the worker writes each raw image at its
  row's offset in the output file itself (:meth:`Handover.stream`), and the writer stores nothing
  at all. Any runner: the thread or process that cuts a row writes it, so no image passes
  through the writing process, and the file is the same byte for byte. On a dask cluster the
  output (in the work directory) must be on a file system the workers share.

The shard files lie in a folder beside the stage's temporary output (:func:`handover_for`:
``<output>-handover-<token>``), removed when the stage leaves it, whatever happens; a killed
run's folder is removed by the executor's clean-up of the output's leftovers before the next
run. Nothing in it looks like an output (no reader opens these files).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.core.files import start_writeback

SUFFIX = "-handover"
MODES = ("inline", "shard", "in_place")


@dataclass(frozen=True)
class Handed:
    """A work item's chunks on their way to the writer: the ``chunks`` themselves (inline), or
    the ``path`` of the shard file that holds them and each chunk's length in bytes, or (``stored``)
    only their lengths, the chunks already in the output (in place)."""

    chunks: tuple = ()
    path: str = ""
    lengths: tuple[int, ...] = ()
    stored: bool = False

    def __len__(self) -> int:
        return len(self.lengths) if self.path or self.stored else len(self.chunks)


@dataclass(frozen=True)
class Handover:
    """How work items hand their chunks to the writer (picklable: it travels with the items):
    ``mode`` (one of :data:`MODES`), the ``folder`` of the shard files, the ``output`` written in
    place or that the shards are for."""

    mode: str = "inline"
    folder: str = ""
    output: str = ""

    def put(self, chunks: Sequence[bytes], name: str, offsets: Sequence[int] = ()) -> Handed:
        """Hand ``chunks`` over (in the worker); ``name``: the work item's, unique in the run
        (its shard file's name); ``offsets``: in place, each chunk's byte offset in the output.
        A shard that cannot be written (a full disk) is an ``OSError`` naming the output it is
        for, as a failed write of the output itself would be."""
        if self.mode == "in_place" and len(chunks) != len(offsets):
            raise ValueError(f"{len(chunks)} chunks for {len(offsets)} offsets")
        with self.stream(name, offsets) as stream:
            for chunk in chunks:
                stream.add(chunk)
        return stream.handed

    @contextmanager
    def stream(self, name: str, offsets: Sequence[int] = ()) -> Iterator[ChunkStream]:
        """A work item's chunks handed over one at a time, as the worker makes them
        (``stream.add(chunk)``): in place each is written at once, at the next of ``offsets``;
        into a shard each is appended to the file at once; inline they are kept. A worker that
        hands each image over as soon as it is made holds no more than one image's chunks, where
        :meth:`put` needs the work item's all at once (8 MiB of crops, which the C library's
        allocator may hand back to the system at the item's end and take again, page by page, for
        the next). After the block, ``stream.handed`` is what :meth:`put` returns. An error in
        the block leaves no shard; in place, the rows written so far stay (a work item run again
        writes the same bytes)."""
        stream: ChunkStream
        if self.mode == "shard":
            stream = _ShardStream(os.path.join(self.folder, f"{name}.chunks"), self.output or self.folder)
        elif self.mode == "in_place":
            stream = _InPlaceStream(self.output, offsets)
        else:
            stream = ChunkStream()
        try:
            yield stream
            stream.finish()
        except BaseException:
            stream.abort()
            raise


class ChunkStream:
    """One work item's chunks on their way to the writer (:meth:`Handover.stream`), kept for
    the result (inline); ``handed`` once the stream is finished."""

    def __init__(self) -> None:
        self.chunks: list = []
        self.handed = Handed()

    def add(self, chunk) -> None:
        self.chunks.append(chunk)

    def finish(self) -> None:
        self.handed = Handed(chunks=tuple(self.chunks))

    def abort(self) -> None:
        self.chunks = []


INLINE = Handover()


@contextmanager
def handover_for(output: Path | str, runner) -> Iterator[Handover]:
    """The handover of a stage writing ``output`` (its temporary output) with ``runner``
    (:class:`posepipe.core.parallel.Runner`): ``shard`` for workers in other processes, else
    ``inline``; the folder of its files (``<output>-handover-<token>``, a token of its own for
    each run) is made and removed on leaving."""
    if not runner.in_other_processes:
        yield INLINE
        return
    folder = Path(f"{os.fspath(output)}{SUFFIX}-{os.urandom(6).hex()}")
    folder.mkdir(parents=True)
    try:
        yield Handover("shard", str(folder), output=os.fspath(output))
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def in_place(output: Path | str) -> Handover:
    """The handover that writes each chunk into ``output`` (the stage's temporary output, an
    uncompressed stack made in place) at its row's offset (:class:`_InPlaceStream`)."""
    return Handover("in_place", output=os.fspath(output))


# --------------------------------------------------------------------------- in place

class _InPlaceStream(ChunkStream):
    """Each chunk (raw image bytes, any buffer) written at once at the next of ``offsets`` in the
    file ``output`` (``os.pwrite`` of a descriptor of the stream's own, closed at its end, so
    that the bytes are the file system's before the result is returned, also on a shared one);
    at the end the disk is started on them (:func:`posepipe.core.files.start_writeback` of the
    span they cover): the writer's final fsync then waits for the last work items' bytes only.
    A row written again (a work item run again) gets the same bytes."""

    def __init__(self, output: str, offsets: Sequence[int]) -> None:
        super().__init__()
        self.output, self.offsets = output, [int(offset) for offset in offsets]
        self.lengths: list[int] = []
        try:
            self.fd = os.open(output, os.O_WRONLY)
        except FileNotFoundError:
            raise InputError("the output this worker writes into is not here", path=output,
                             hint="with --backend dask the work directory must be on a file system that the "
                                  "dask workers share with this machine") from None

    def add(self, chunk) -> None:
        if len(self.lengths) == len(self.offsets):
            raise ValueError(f"more chunks than the {len(self.offsets)} offsets")
        view, offset, written = memoryview(chunk).cast("B"), self.offsets[len(self.lengths)], 0
        try:
            while written < len(view):
                written += os.pwrite(self.fd, view[written:], offset + written)
        except OSError as exc:  # a full disk where nothing was reserved: named, one clear line
            raise OSError(exc.errno, exc.strerror, self.output) from None
        self.lengths.append(len(view))

    def finish(self) -> None:
        try:
            if len(self.lengths) != len(self.offsets):
                raise ValueError(f"{len(self.lengths)} chunks for {len(self.offsets)} offsets")
            if self.lengths:
                start = min(self.offsets)
                start_writeback(self.fd, start, max(o + n for o, n in zip(self.offsets, self.lengths)) - start)
        finally:
            self._close()
        self.handed = Handed(lengths=tuple(self.lengths), stored=True)

    def abort(self) -> None:
        self._close()

    def _close(self) -> None:
        fd, self.fd = self.fd, -1
        if fd >= 0:
            os.close(fd)


# --------------------------------------------------------------------------- shards (dask)

class _ShardStream(ChunkStream):
    """Each chunk appended at once to the shard file ``path`` (replaced if it is there: a work
    item run again writes its shard again); one that cannot be written (a full disk) is an
    ``OSError`` naming ``output``, the file the shard is for, and the shard goes at once (the
    stream's abort), its space with it."""

    def __init__(self, path: str, output: str) -> None:
        super().__init__()
        self.path, self.output = path, output
        self.lengths: list[int] = []
        try:
            self.file = open(path, "wb")
        except OSError as exc:
            raise self._named(exc) from None

    def _named(self, exc: OSError) -> OSError:
        return OSError(exc.errno, exc.strerror, self.output)

    def add(self, chunk) -> None:
        try:
            self.file.write(chunk)
        except OSError as exc:
            raise self._named(exc) from None
        self.lengths.append(memoryview(chunk).nbytes)

    def finish(self) -> None:
        try:
            self.file.close()  # its last bytes written: a full disk may show only now
        except OSError as exc:
            raise self._named(exc) from None
        self.handed = Handed(path=self.path, lengths=tuple(self.lengths))

    def abort(self) -> None:
        try:
            self.file.close()
        except OSError:
            pass
        Path(self.path).unlink(missing_ok=True)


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


class Receiver:
    """The writer's side: ``with receiver.take(handed) as chunks`` gives a work item's chunks
    (views of a shard's bytes, or the chunks themselves), valid inside the block; for chunks
    already stored in place, one ``None`` each (nothing left to write)."""

    @contextmanager
    def take(self, handed: Handed) -> Iterator[Sequence]:
        if handed.stored:
            yield [None] * len(handed)
        else:
            yield read_shard(handed) if handed.path else handed.chunks

    def close(self) -> None:
        pass

    def __enter__(self) -> Receiver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
