"""Encoded image chunks handed from worker processes to the process that writes them.

The stages that store images compress them in their workers (:mod:`posepipe.io.image_stacks`)
and one process writes the HDF5 file, each chunk with ``write_direct_chunk`` in the order it
always did. On one machine ``crop`` runs its workers as threads of its own process
(:meth:`posepipe.core.parallel.Runner.in_threads`), and the chunks travel in the results as
they are. Workers in other processes (a dask cluster) do not send the chunks back through the
scheduler: a work item hands them over (:meth:`Handover.put`, in the worker) and returns a small
:class:`Handed`; the writer takes the chunks (:class:`Receiver`, views of the bytes:
``write_direct_chunk`` takes any buffer) and stores them. The output is the same file, byte for
byte, whichever way the chunks came.

Two ways (:func:`handover_for` picks one for a runner):

- ``inline``: the chunks travel in the result (one process, or threads: nothing is copied).
- ``shard`` (workers in other processes: dask, or loky): each work item writes one file (a
  shard: the chunks one after the other) into the folder, in the work directory, which the
  workers share with the writing process as they share the dataset they read; the writer reads
  it at once and removes it. Nothing large goes through the scheduler.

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

SUFFIX = "-handover"
MODES = ("inline", "shard")


@dataclass(frozen=True)
class Handed:
    """A work item's chunks on their way to the writer: the ``chunks`` themselves (inline), or
    the ``path`` of the shard file that holds them and each chunk's length in bytes."""

    chunks: tuple = ()
    path: str = ""
    lengths: tuple[int, ...] = ()

    def __len__(self) -> int:
        return len(self.lengths) if self.path else len(self.chunks)


@dataclass(frozen=True)
class Handover:
    """How work items hand their chunks to the writer (picklable: it travels with the items):
    ``mode`` (one of :data:`MODES`) and the ``folder`` of the shard files."""

    mode: str = "inline"
    folder: str = ""

    def put(self, chunks: Sequence[bytes], name: str) -> Handed:
        """Hand ``chunks`` over (in the worker); ``name``: the work item's, unique in the run
        (its shard file's name)."""
        if self.mode == "shard":
            return write_shard(os.path.join(self.folder, f"{name}.chunks"), chunks)
        return Handed(chunks=tuple(chunks))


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
        yield Handover("shard", str(folder))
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


class Receiver:
    """The writer's side: ``with receiver.take(handed) as chunks`` gives a work item's chunks
    (views of a shard's bytes, or the chunks themselves), valid inside the block."""

    @contextmanager
    def take(self, handed: Handed) -> Iterator[Sequence]:
        yield read_shard(handed) if handed.path else handed.chunks

    def close(self) -> None:
        pass

    def __enter__(self) -> Receiver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
