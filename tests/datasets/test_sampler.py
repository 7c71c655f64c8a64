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
