"""Rows of a file's columns gathered in memory and handed out in blocks.

A writer that receives its rows a few at a time (an object's jittered samples, a batch of
renders) stores each column in blocks of many rows instead: one HDF5 write a column and block,
not one a batch, and whole chunks only (``posepipe.jitter.writer``,
``posepipe.pascal3d.renderforcnn``). :class:`GatheredRows` keeps the rows not yet written and
says where the whole blocks end; :class:`BlockWriter` is the part such a writer shares: gather a
batch's rows, write every whole block, and the rest at the end.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np


class GatheredRows:
    """The rows of ``names`` added (:meth:`add`) and not yet taken (:meth:`take`), in order.

    ``count``: rows added; ``written``: rows taken (the writer's rows already in its file).
    """

    def __init__(self, names: Iterable[str]):
        self._parts: dict[str, list[np.ndarray]] = {name: [] for name in names}
        self.count = 0
        self.written = 0

    def add(self, values: Mapping[str, np.ndarray], rows: int) -> None:
        """Append ``rows`` rows: ``values[name]`` for every column, each ``rows`` long."""
        for name, parts in self._parts.items():
            column = values[name]
            if len(column) != rows:
                raise ValueError(f"column {name}: {len(column)} rows, not {rows}")
            parts.append(column)
        self.count += rows

    def blocks_end(self, block: int) -> int:
        """The row at which the whole blocks of ``block`` rows gathered since :attr:`written` end
        (:attr:`written` itself when less than a block is gathered)."""
        return self.written + (self.count - self.written) // block * block

    def take(self, end: int) -> dict[str, np.ndarray]:
        """Each column's rows from :attr:`written` to ``end`` as one array (the rows after
        ``end`` stay gathered); :attr:`written` becomes ``end``."""
        n = end - self.written
        if not 0 < n <= self.count - self.written:
            raise ValueError(f"cannot take rows {self.written} to {end} of {self.count}")
        taken = {}
        for name, parts in self._parts.items():
            rows = parts[0] if len(parts) == 1 else np.concatenate(parts)
            taken[name] = rows[:n]
            self._parts[name] = [rows[n:]] if len(rows) > n else []
        self.written = end
        return taken


class BlockWriter:
    """The part of a writer that gathers its column rows in :attr:`rows` and writes them
    :attr:`block` rows at a time: a subclass sets both and writes rows ``written`` to ``end`` of
    every column in :meth:`_write_rows`."""

    rows: GatheredRows
    block: int

    @property
    def count(self) -> int:
        """Rows added."""
        return self.rows.count

    @property
    def written(self) -> int:
        """Rows of the columns already in the file."""
        return self.rows.written

    def _gather(self, values: Mapping[str, np.ndarray], rows: int) -> None:
        """Add ``rows`` rows of every column, and write the whole blocks gathered."""
        self.rows.add(values, rows)
        end = self.rows.blocks_end(self.block)
        if end > self.written:
            self._write_rows(end)

    def _write_gathered(self) -> None:
        """Write the rows still gathered (less than a block), if any."""
        if self.count > self.written:
            self._write_rows(self.count)

    def _write_rows(self, end: int) -> None:
        raise NotImplementedError
