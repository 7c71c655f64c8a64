"""The paper's balanced batches as a torch batch sampler (see :mod:`posepipe.datasets`).

The batches are the train stage's own (:func:`posepipe.training.data.epoch_batches`): for each
class, in ``dataset.classes`` order, ``r`` rendered then ``r`` real samples (``2 r`` of one source
when only one is given), each (class, source) drawing from its seeded stream (seed, trial,
epoch, class, source). Indices point into ``sampler.dataset``, the ``ConcatDataset`` of the
rendered then the real dataset, so rendered row ``i`` is index ``i`` and real row ``j`` is
``len(rendered) + j``.
"""

from __future__ import annotations


from posepipe.core.errors import InputError
from posepipe.training import data as training_data

RENDERED, REAL = training_data.RENDERED, training_data.REAL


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
            self.offsets[s] = offset
            offset += len(d)
            parts.append(d)
        self.dataset = tud.ConcatDataset(parts)
        pools = {}
        for s, d in given:
            if getattr(d, "_keep", None) is not None:
                raise InputError("a balanced sampler draws from whole files: give datasets without split=",
                                 path=d.path)
            rows = d.rows(labelled=True)
            for ci, cls in enumerate(self.classes):
                pool = rows[d.categories[rows] == ci]
                if not len(pool):
                    raise InputError(f"no {'labelled ' if d.dictionary is not None else ''}samples of class "
                                     f"{cls!r}", path=d.path, hint="choose classes=[...] present in every source")
                pools[(ci, s)] = pool
        # what epoch_batches and steps_per_epoch read: the sources and the per-(class, source) pools
        self.data = training_data.TrainingData(
            classes=self.classes, sources=self.sources, paths={}, targets={}, row_class={}, pools=pools,
            image_size=0)
        self.steps = training_data.steps_per_epoch(self.data, self.r, int(steps))
        self.categories = training_data.rank_categories(len(self.classes), int(rank), int(world))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def batches(self, epoch: int | None = None) -> list[list[tuple[int, int]]]:
        """The train stage's (source, row) items of every step of an epoch."""
        epoch = self.epoch if epoch is None else int(epoch)
        return training_data.epoch_batches(self.data, self.r, self.steps, self.seed, self.trial, epoch,
                                           self.categories)

    def __iter__(self):
        for batch in self.batches():
            yield [self.offsets[s] + row for s, row in batch]

    def __len__(self) -> int:
        return self.steps

    @property
    def batch_size(self) -> int:
        return len(self.categories) * len(self.sources) * training_data.per_source_count(self.r, self.sources)
