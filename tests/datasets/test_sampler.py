"""posepipe.datasets.sampler: the balanced sampler gives the train stage's batches."""

from __future__ import annotations

from posepipe.datasets import open_workdir
from posepipe.datasets import sampler as batches
from posepipe.training import data as training_data


def _training_data(workdir, sources="both"):
    paths = {"rendered": workdir / "rendered.h5", "jitter": workdir / "jitter.h5",
             "dictionary": workdir / "dictionary.h5"}
    return training_data.load_training_data(paths, repr="axis-angle", convention="camera", sources=sources, k=4,
                                            needs_dictionary=True, soft_labels=False, gamma=10.0, image_size=32)


def test_sampler_gives_the_train_stage_batches(workdir):
    wd = open_workdir(workdir, dictionary="dictionary.h5")
    sampler = wd.balanced_sampler(r=3, seed=5, trial=1)
    expected_data = _training_data(workdir)
    steps = batches.steps_per_epoch(expected_data, 3, 0)
    assert len(sampler) == steps == 2  # 6 real car samples, 3 a batch
    n_rendered = len(wd.rendered)
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        expected = batches.epoch_batches(expected_data, 3, steps, 5, 1, epoch, [0, 1])
        got = list(sampler)
        assert got == [[row if s == 0 else n_rendered + row for s, row in b] for b in expected]
        for batch in got:  # r rendered then r real samples per class, in class order
            items = [sampler.dataset[i] for i in batch]
            assert [(it["category"], "jitter" if i >= n_rendered else "rendered") for it, i in zip(items, batch)] \
                == [(c, s) for c in (0, 1) for s in ("rendered", "jitter") for _ in range(3)]
    assert sampler.batch_size == 12


def test_sampler_with_one_source_draws_2r(workdir):
    wd = open_workdir(workdir)
    sampler = wd.balanced_sampler(r=2, sources="rendered")
    assert sampler.batch_size == 8 and all(len(b) == 8 for b in sampler)


def test_balanced_batches_with_classes_of_fewer_objects_than_a_batch_takes():
    """Classes with 1 and 3 objects, r = 5: every batch still holds r of each (class, source) in
    class order; a class's draws cycle through its objects (within each permutation every object
    once, so no object is drawn more than one time above another over an epoch); the epoch's
    length follows the largest class; the batches depend only on (seed, trial, epoch)."""
    import numpy as np

    rendered, real = batches.RENDERED, batches.REAL
    pools = {(0, rendered): np.array([10]), (0, real): np.array([20]),  # one object of each source
             (1, rendered): np.array([11, 12, 13]), (1, real): np.array([21, 22, 23]),
             (2, rendered): np.arange(100, 140), (2, real): np.arange(200, 230)}  # a class with many objects
    data = batches.Pools(["few", "fewer", "many"], (rendered, real), pools)
    r = 5
    steps = batches.steps_per_epoch(data, r, 0)
    assert steps == 6  # the largest class's 30 real objects, 5 a step
    epoch = batches.epoch_batches(data, r, steps, seed=3, trial=0, epoch=0, categories=[0, 1, 2])
    assert len(epoch) == steps
    for batch in epoch:
        assert len(batch) == 3 * 2 * r
        for position, (source, row) in enumerate(batch):
            category, slot = divmod(position, 2 * r)
            assert source == (rendered if slot < r else real)
            assert row in pools[(category, source)]
    for (category, source), pool in pools.items():
        drawn = [row for batch in epoch for position, (s, row) in enumerate(batch)
                 if s == source and position // (2 * r) == category]
        assert len(drawn) == steps * r
        counts = np.array([drawn.count(int(p)) for p in pool])
        assert counts.max() - counts.min() <= 1 and (counts.min() >= 1 or len(drawn) < len(pool))
        # each run of len(pool) draws from the start is one permutation of the pool
        for start in range(0, len(drawn) - len(pool) + 1, len(pool)):
            assert sorted(drawn[start:start + len(pool)]) == sorted(pool.tolist())
    again = batches.epoch_batches(data, r, steps, seed=3, trial=0, epoch=0, categories=[0, 1, 2])
    other = batches.epoch_batches(data, r, steps, seed=3, trial=1, epoch=0, categories=[0, 1, 2])
    assert again == epoch and other != epoch
