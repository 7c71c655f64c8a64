"""Spies on how a stage's images reach its writer (posepipe.io.handover) and the disk."""

from __future__ import annotations

from pathlib import Path


def note_handed(monkeypatch) -> list:
    """The list that every :class:`posepipe.io.handover.Handed` the writers take is added to."""
    from posepipe.io import handover

    taken: list = []
    take = handover.Receiver.take

    def noting_take(self, handed):
        taken.append(handed)
        return take(self, handed)

    monkeypatch.setattr(handover.Receiver, "take", noting_take)
    return taken


def note_flushes(monkeypatch, module) -> list:
    """The list that the name of each file ``module`` hands to the disk while writing it
    (its ``flushed_while_written``) is added to."""
    flushed: list = []
    flushed_while_written = module.flushed_while_written

    def noting_flush(path, *args, **kwargs):
        flushed.append(Path(path).name)
        return flushed_while_written(path, *args, **kwargs)

    monkeypatch.setattr(module, "flushed_while_written", noting_flush)
    return flushed
