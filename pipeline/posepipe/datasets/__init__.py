"""posepipe's prepared data from Python: torch Datasets and the paper's balanced sampler.

>>> from posepipe.datasets import open_workdir
>>> wd = open_workdir("posepipe-work", target="axis-angle", convention="camera")
>>> wd.crops[0]["image"].shape, wd.crops[0]["target"]      # (3, S, S) uint8, (3,) float32
>>> sampler = wd.balanced_sampler(r=4)                      # r rendered + r real per class
>>> loader = torch.utils.data.DataLoader(sampler.dataset, batch_sampler=sampler, num_workers=2)

Datasets (``torch.utils.data.Dataset``): :class:`CropsDataset` (``crops.h5``),
:class:`RenderedDataset` (``rendered.h5``), :class:`JitterDataset` (``jitter.h5``, lazy or
materialised, through :class:`posepipe.jitter.dataset.JitterSource`). Each item is a dict:

``image``
    uint8 tensor (3, S, S), RGB (S the file's size, or ``image_size``), then ``transform``.
``target``
    float32 tensor: ``rotation`` (3, 3), ``axis-angle`` (3,) or ``quaternion`` (4,) in the
    ``camera`` or ``paper`` convention, read from the file's ``rotation[_paper]``,
    ``rotvec[_paper]`` or ``quat[_paper]`` column.
``rotation``
    float32 (3, 3) in the same convention (whatever ``target`` is).
``category``, ``class``
    index into ``dataset.classes`` and the class name.
``object``, ``split``, ``index``
    row of ``annotations.h5`` (-1 for rendered images), the split ("train" for rendered
    images), the row of the file.
``label``, ``soft_label``
    only with a ``dictionary``: the key-pose label (-1 where the dictionary does not label the
    row) and the soft label (K,) float32 (zeros where unlabelled).

Convention: camera or paper (posepipe.geometry), chosen by ``convention``; axis-angle in
    radians, quaternion order (w, x, y, z), column vectors.

Worker-safe: no dataset holds an open HDF5 handle across ``pickle`` or ``fork``; each process
opens its own on first use. Only the small per-row columns (class, split, targets) are read
into memory; images and soft labels are read a row at a time.

:class:`BalancedBatchSampler` yields the train stage's batches (:func:`posepipe.datasets.sampler.epoch_batches`:
for each class ``r`` rendered then ``r`` real samples, seeded per seed, trial, epoch, class
and source) as lists of indices into ``sampler.dataset``, the concatenation of the rendered
and the real dataset (rendered first).

One loader: the train stage (``posepipe.training.data``) reads its samples through these
classes (``dataset.sample(row)``: the item's arrays before ``transform``, images HWC;
``dataset.images(rows)`` and ``DictionaryLabels.soft_labels(rows)`` when it preloads) and draws
its batches with :mod:`posepipe.datasets.sampler`, so a training sample is this API's item of
the same row (tests/training/test_data.py). This package sits below ``posepipe.models`` and
``posepipe.training`` in the layers and imports neither.
"""

from posepipe.datasets.h5sets import (
    TARGETS,
    CropsDataset,
    DictionaryLabels,
    JitterDataset,
    RenderedDataset,
    target_column,
)
from posepipe.datasets.sampler import BalancedBatchSampler
from posepipe.datasets.workdir import Workdir, open_workdir

__all__ = ["TARGETS", "CropsDataset", "DictionaryLabels", "JitterDataset", "RenderedDataset", "BalancedBatchSampler",
           "Workdir", "open_workdir", "target_column"]
