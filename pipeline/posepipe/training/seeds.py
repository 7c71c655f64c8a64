"""The seeds of one trial, each derived from the run's ``seed`` and the trial's index.

Determinism (docs/train.md): the network is initialised from :attr:`TrialSeeds.network`; the
global torch RNG (dropout) is seeded from :meth:`TrialSeeds.step` before every step; a step's
augmentation parameters are drawn from :meth:`TrialSeeds.augment`, a stream apart from the step's
own. Batches draw from (seed, trial, epoch, category, source) (:mod:`posepipe.datasets.sampler`).
So every number a trial draws depends on (seed, trial, epoch, step) only, and a resumed trial
redoes exactly what an uninterrupted one does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AUGMENT_STREAM = 0xA06  # the last number of an augmentation seed tuple: a stream apart from the steps' own


def derive_seed(*numbers: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence: independent streams per tuple)."""
    return int(np.random.SeedSequence([int(n) for n in numbers]).generate_state(2, dtype=np.uint32)
               .astype(np.uint64).dot([1 << 31, 1])) & ((1 << 63) - 1)


@dataclass(frozen=True)
class TrialSeeds:
    """The seeds of trial ``trial`` of a run with seed ``seed``."""

    seed: int
    trial: int

    @property
    def network(self) -> int:
        """The torch seed of the network's initialisation (``history.json``'s ``seed``)."""
        return derive_seed(self.seed, self.trial)

    def step(self, epoch: int, step: int) -> int:
        """The global torch seed before ``step`` of ``epoch`` (both 0-based)."""
        return derive_seed(self.seed, self.trial, epoch, step)

    def augment(self, epoch: int, step: int) -> int:
        """The seed of the augmentation parameters of ``step`` of ``epoch``."""
        return derive_seed(self.seed, self.trial, epoch, step, AUGMENT_STREAM)
