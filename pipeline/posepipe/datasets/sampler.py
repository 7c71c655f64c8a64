"""The paper's balanced batches (see :mod:`posepipe.datasets`): the one implementation, used by
:class:`BalancedBatchSampler` and by the train stage (:mod:`posepipe.training`).

For each class, in ``classes`` order, ``r`` rendered then ``r`` real samples (``2 r`` of one
source when only one is given), each (class, source) drawing from its own endless stream of
seeded permutations (seed, trial, epoch, class, source), so an epoch's batches depend only on
those numbers: resuming at an epoch boundary reproduces them. With several processes
(torch.distributed) each rank draws the classes ``rank::world``. The pools are the rows of each
class of each source (:func:`category_pools`: rows of the known classes, labelled by the
dictionary where the datasets carry one).

:class:`BalancedBatchSampler` indices point into ``sampler.dataset``, the ``ConcatDataset`` of
the rendered then the real dataset, so rendered row ``i`` is index ``i`` and real row ``j`` is
``len(rendered) + j``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from posepipe.core.errors import InputError

RENDERED, REAL = 0, 1


@dataclass
class Pools:
    """What the batch functions read: the classes, the sources (``RENDERED``, ``REAL``) and the
    rows of each (category index, source)."""

    classes: list[str]
    sources: tuple[int, ...]
    pools: dict[tuple[int, int], np.ndarray]


def category_pools(datasets: dict, classes: list[str], hint: str | None = None) -> dict[tuple[int, int], np.ndarray]:
    """``(category, source) -> rows`` of each dataset (``{source: dataset}``): the rows of class
    ``classes[category]``, labelled by the dictionary where the dataset has one (ascending).
    An empty pool is one :class:`InputError` naming the dataset's file (``hint``: what to do)."""
    pools = {}
    for source, d in datasets.items():
        rows = d.rows(labelled=True)
        for ci, cls in enumerate(classes):
            pool = rows[d.categories[rows] == ci]
            if not len(pool):
                raise InputError(f"no {'labelled ' if d.dictionary is not None else ''}samples of class {cls!r}",
                                 path=d.path, hint=hint)
            pools[(ci, source)] = pool
    return pools


def per_source_count(r: int, sources: tuple[int, ...]) -> int:
    """Samples of each source per category and batch: r, or 2 r when only one source is used."""
    return r if len(sources) == 2 else 2 * r


def steps_per_epoch(data, r: int, requested: int) -> int:
    """``requested``, or (0) enough steps for the largest category's real samples (rendered
    samples when training on rendered images only) to be drawn once. ``data``: a :class:`Pools`
    (or anything with its attributes)."""
    if requested > 0:
        return requested
    primary = REAL if REAL in data.sources else RENDERED
    n = per_source_count(r, data.sources)
    return max(1, max(math.ceil(len(data.pools[(c, primary)]) / n) for c in range(len(data.classes))))


def _stream(rows: np.ndarray, count: int, seed: tuple[int, ...]) -> np.ndarray:
    """``count`` rows from back-to-back seeded permutations of ``rows``."""
    rng = np.random.default_rng(list(seed))
    reps = math.ceil(count / len(rows))
    return np.concatenate([rows[rng.permutation(len(rows))] for _ in range(reps)])[:count]


def epoch_batches(data, r: int, steps: int, seed: int, trial: int, epoch: int,
                  categories: list[int]) -> list[list[tuple[int, int]]]:
    """The (source, row) items of every step of one epoch, for the given categories."""
    n = per_source_count(r, data.sources)
    streams = {(c, s): _stream(data.pools[(c, s)], steps * n, (seed, trial, epoch, c, s))
               for c in categories for s in data.sources}
    return [[(s, int(row)) for c in categories for s in data.sources
             for row in streams[(c, s)][step * n:(step + 1) * n]] for step in range(steps)]


def rank_categories(num_classes: int, rank: int, world: int) -> list[int]:
    """The categories of process ``rank`` of ``world``: ``rank::world``."""
    return list(range(rank, num_classes, world))


class BalancedBatchSampler:
    """``DataLoader(sampler.dataset, batch_sampler=sampler)``; call :meth:`set_epoch` each epoch.

    ``steps=0``: enough steps for the largest class's real samples (rendered without real) to be
    drawn once, as the train stage does. ``rank``/``world``: the classes ``rank::world`` of this
    process (torch.distributed). Rows without a dictionary label are left out when the
    datasets carry a dictionary.
    """

    def __init__(self, rendered=None, real=None, *, r: int = 4, steps: int = 0, seed: int = 0, trial: int = 0,
                 epoch: int = 0, rank: int = 0, world: int = 1):
        import torch.utils.data as tud

        given = [(s, d) for s, d in ((RENDERED, rendered), (REAL, real)) if d is not None]
        if not given:
            raise InputError("a balanced sampler needs a rendered or a real dataset (or both)")
        if int(r) < 1:
            raise InputError(f"r must be at least 1, got {r}")
        classes = given[0][1].classes
        for _, d in given[1:]:
            if list(d.classes) != list(classes):
                raise InputError(f"the datasets' classes differ: {classes} and {d.classes}", path=d.path,
                                 hint="pass classes=[...] to both datasets")
        self.classes = list(classes)
        self.r, self.seed, self.trial, self.epoch = int(r), int(seed), int(trial), int(epoch)
        self.sources = tuple(s for s, _ in given)
        self.offsets = {}
        offset, parts = 0, []
        for s, d in given:
            if getattr(d, "_keep", None) is not None:
                raise InputError("a balanced sampler draws from whole files: give datasets without split=",
                                 path=d.path)
            self.offsets[s] = offset
            offset += len(d)
            parts.append(d)
        self.dataset: tud.ConcatDataset = tud.ConcatDataset(parts)
        self.data = Pools(self.classes, self.sources,
                          category_pools(dict(given), self.classes,
                                         hint="choose classes=[...] present in every source"))
        self.steps = steps_per_epoch(self.data, self.r, int(steps))
        self.categories = rank_categories(len(self.classes), int(rank), int(world))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def batches(self, epoch: int | None = None) -> list[list[tuple[int, int]]]:
        """The train stage's (source, row) items of every step of an epoch."""
        epoch = self.epoch if epoch is None else int(epoch)
        return epoch_batches(self.data, self.r, self.steps, self.seed, self.trial, epoch, self.categories)

    def __iter__(self):
        for batch in self.batches():
            yield [self.offsets[s] + row for s, row in batch]

    def __len__(self) -> int:
        return self.steps

    @property
    def batch_size(self) -> int:
        return len(self.categories) * len(self.sources) * per_source_count(self.r, self.sources)
