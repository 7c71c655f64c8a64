"""Training data of the train stage, read through :mod:`posepipe.datasets` (one loader, not two).

Sources: ``rendered`` rows of ``rendered.h5`` (:class:`posepipe.datasets.RenderedDataset`) and
``real`` rows of ``jitter.h5`` (:class:`posepipe.datasets.JitterDataset`: its materialised
``patches``, or patches warped on the fly from the source photos by
``posepipe.jitter.dataset.JitterSource``, inside the DataLoader workers). Every row of
``jitter.h5`` is a training sample (the jitter stage jitters the training split only).

Targets, categories, labels, soft labels and images are the datasets' own
(``dataset.sample(row)``, ``dataset.images(rows)``, ``DictionaryLabels.soft_labels``), so a
train-stage sample is the item ``posepipe.datasets`` yields for the same row (tested). This
module adds what only training checks: the classes present in every source, the dictionary's
K, key-pose shape, convention and gamma (or the paper's gamma rule), each an error line naming
the file.

Convention: targets y* are the files' ``rotvec`` / ``quat`` columns (camera) or
    ``rotvec_paper`` / ``quat_paper`` (paper); axis-angle, quaternion order (posepipe.geometry).
Labels l* and soft labels p* come from ``dictionary.h5`` (``/{class}`` or ``/shared``, its
``rendered`` and ``jitter`` subgroups: ``index`` rows of the data file, ``labels``,
``soft_labels``). Rows the dictionary does not label are left out for dictionary models.

Batches: :mod:`posepipe.datasets.sampler` (``epoch_batches``, ``steps_per_epoch``,
``per_source_count``, ``rank_categories``, used by :mod:`posepipe.training.loop`), the batches of the public
``BalancedBatchSampler``: for each category (in class order) ``r`` rendered then ``r`` real
samples (``2 r`` of the one source for ``rendered`` / ``real`` only), seeded by (seed, trial,
epoch, category, source). With several processes (torch.distributed) each rank loads the
categories ``rank::world``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError, did_you_mean
from posepipe.datasets.h5sets import JitterDataset, RenderedDataset, default_classes, file_classes
from posepipe.datasets.sampler import REAL, RENDERED, category_pools
from posepipe.io import contracts as C
from posepipe.training.config import RULE_GAMMA


@dataclass
class Dictionary:
    """Key poses of every category (``centers`` (C, K, d) in class order), K and the soft
    labels' gamma (None without soft labels). Labels and soft labels: the datasets'
    :class:`posepipe.datasets.h5sets.DictionaryLabels`."""

    centers: np.ndarray
    k: int
    gamma: float | None


@dataclass
class TrainingData:
    """What the sampler and the loaders need: the classes, the sources, one
    ``posepipe.datasets`` dataset per source (at the network's ``image_size``, with the
    dictionary's labels for dictionary models), the per-(category, source) pools. Picklable
    (the datasets hold no open files across pickle or fork)."""

    classes: list[str]
    sources: tuple[int, ...]
    datasets: dict  # source -> RenderedDataset | JitterDataset
    pools: dict[tuple[int, int], np.ndarray]  # (category, source) -> rows
    image_size: int
    dictionary: Dictionary | None = None
    soft_labels: bool = False

    def used_rows(self, source: int) -> np.ndarray:
        """The rows of ``source`` that batches draw from (every pool's rows, ascending)."""
        return np.sort(np.concatenate([self.pools[(c, source)] for c in range(len(self.classes))]))

    def sample(self, source: int, row: int) -> dict:
        """The train stage's sample ``(source, row)``: the dataset's :meth:`sample` (soft labels
        read only when the run uses them; zeros (K,) otherwise)."""
        return self.datasets[source].sample(row, soft_label=self.soft_labels)


def check_rule_gamma(group, centers: np.ndarray, repr: str, path, name: str) -> float:
    """``loss.gamma = "dictionary"``: the gamma stored with ``group`` must be the paper's rule
    ``0.5 / min_{i != j} d(z_i, z_j)^2`` of its own centres (``posepipe dictionary`` with
    ``gamma = 0``), recomputed here with the group's metric. Returns it."""
    from posepipe.dictionary.kmeans import default_gamma

    if "gamma" not in group.attrs:
        raise InputError(f"dictionary {name!r} stores no gamma", path=path,
                         hint=f"run `{C.producer_command('dictionary')} --gamma 0`")
    stored = float(group.attrs["gamma"])
    metric = str(group.attrs.get("metric", "euclidean"))
    rule = default_gamma(np.asarray(group["centers"][()], dtype=np.float64), repr, metric)
    if not math.isclose(stored, rule, rel_tol=1e-6):
        raise InputError(f"dictionary {name!r} has soft labels of gamma {stored:g}, not the paper's rule "
                         f"0.5 / min distance^2 = {rule:g} of its key poses (loss.gamma = \"dictionary\")", path=path,
                         hint=f"run `{C.producer_command('dictionary')} --gamma 0`, or set loss.gamma to {stored:g}")
    return stored


def load_dictionary(path: str, classes: list[str], repr: str, convention: str, dim: int, k: int,
                    need_soft: bool, gamma: float | str | None) -> Dictionary:
    """Check ``dictionary.h5`` for this run (a dictionary for every class, key poses (K, d) with
    this K, the run's convention, the soft labels' gamma) and read its key poses."""
    with C.open_input(path, "dictionary", what="the pose dictionary") as fh:
        shared = "shared" in fh
        centers, group_names = [], []
        for cls in classes:
            name = "shared" if shared else cls
            if name not in fh or "centers" not in fh[name]:
                raise InputError(f"has no dictionary for class {cls!r}", path=path,
                                 hint=f"run `{C.producer_command('dictionary')}` over the same data")
            g = fh[name]
            c = np.asarray(g["centers"][()], dtype=np.float32)
            if c.ndim != 2 or c.shape[1] != dim:
                raise InputError(f"centers of {name!r} have shape {c.shape}; a {repr} dictionary has (K, {dim})",
                                 path=path, hint=f"build the dictionary with the {repr} representation")
            if c.shape[0] != k:
                raise InputError(f"dictionary {name!r} has K = {c.shape[0]} but this model uses K = {k}", path=path,
                                 hint=f"run `{C.producer_command('dictionary')} --k {k}`, or set "
                                      f"data.dictionary to a file with K = {k} (or --k {c.shape[0]})")
            conv = g.attrs.get("convention")
            if conv is not None and str(conv) != convention:
                raise InputError(f"dictionary {name!r} is in the {conv!r} convention, the run uses {convention!r}",
                                 path=path, hint="use the same convention for dictionary and train")
            if need_soft and gamma == RULE_GAMMA:
                check_rule_gamma(g, c, repr, path, name)
            elif need_soft and gamma is not None and "gamma" in g.attrs and \
                    not math.isclose(float(g.attrs["gamma"]), gamma, rel_tol=1e-6):
                raise InputError(f"dictionary {name!r} has soft labels of gamma {float(g.attrs['gamma'])}, the model "
                                 f"uses gamma {gamma}", path=path,
                                 hint=f"run `{C.producer_command('dictionary')} --gamma {gamma}`")
            centers.append(c)
            if name not in group_names:
                group_names.append(name)
        if gamma == RULE_GAMMA:  # the rule's value, as stored (the first group's where per class)
            gamma = float(fh[group_names[0]].attrs["gamma"]) if need_soft else None
    return Dictionary(np.stack(centers), k, gamma)


SOURCES = {"both": (RENDERED, REAL), "rendered": (RENDERED,), "real": (REAL,)}  # data.sources
KIND_OF = {RENDERED: "rendered", REAL: "jitter"}  # the contract of each source's file


def load_training_data(paths: dict[str, Path], *, repr: str, convention: str, sources: str, image_size: int,
                       classes=(), k: int = 0, needs_dictionary: bool = False, soft_labels: bool = False,
                       gamma: float | str | None = None, log=print) -> TrainingData:
    """The run's datasets (small per-row columns in memory, no images) and per-category pools.

    ``paths``: the stage's inputs (``rendered``, ``jitter``, ``annotations``, ``dictionary``);
    ``sources``: ``both``, ``rendered`` or ``real``; ``classes``: the categories to train (empty:
    every class present in all sources); ``k``, ``soft_labels`` and ``gamma`` (a number or
    ``"dictionary"``) are checked against the dictionary when ``needs_dictionary``.
    """
    from posepipe.models.losses import POSE_DIM

    used = SOURCES[sources]
    file_of = {source: str(paths[KIND_OF[source]]) for source in used}
    wanted = _classes_to_train(file_of, used, classes)
    dictionary = None
    if needs_dictionary:
        dictionary = load_dictionary(str(paths["dictionary"]), wanted, repr, convention, POSE_DIM[repr], k,
                                     soft_labels, gamma)
    common = dict(target=repr, convention=convention, image_size=image_size, classes=wanted,
                  dictionary=paths["dictionary"] if needs_dictionary else None)
    datasets = {}
    if RENDERED in used:
        datasets[RENDERED] = RenderedDataset(file_of[RENDERED], **common)
    if REAL in used:
        annotations = paths.get("annotations")
        datasets[REAL] = JitterDataset(file_of[REAL], annotations if annotations else None, **common)
    if soft_labels and dictionary is not None:
        for d in datasets.values():
            if d.dictionary.without_soft:
                raise InputError(f"{d.dictionary.without_soft[0]} has no soft_labels", path=paths["dictionary"])
    pools = category_pools(datasets, wanted, hint="rebuild the dictionary over this data" if dictionary else None)
    return TrainingData(classes=wanted, sources=used, datasets=datasets, pools=pools, image_size=image_size,
                        dictionary=dictionary, soft_labels=soft_labels)


def _classes_to_train(file_of: dict[int, str], sources: tuple[int, ...], classes) -> list[str]:
    """``classes``, each checked to have samples in every source; by default every class present
    in all sources, in class order."""
    classes_of = {}
    for source in sources:
        path = file_of[source]
        C.open_input(path, KIND_OF[source]).close()  # not found / unreadable: the contract's error line
        classes_of[source] = file_classes(path, f"{KIND_OF[source]}.h5")
    held = sorted(set().union(*(set(c) for c in classes_of.values())))
    for cls in classes:
        if cls not in held:
            raise InputError(f"data.classes: unknown class {cls!r}", path=file_of[sources[0]],
                             hint=did_you_mean(cls, held, f"classes of the training files: {', '.join(held)}"))
    wanted = list(classes) or default_classes({f"{KIND_OF[s]}.h5": file_of[s] for s in sources})
    for source in sources:
        missing = [c for c in wanted if c not in set(classes_of[source])]
        if missing:
            raise InputError(f"has no samples of class {missing[0]!r}", path=file_of[source],
                             hint="set data.classes to the classes present, or use --sources")
    if not wanted:
        raise InputError("no class has samples in every source", path=file_of[sources[0]])
    return wanted


# --------------------------------------------------------------------------- torch Dataset

class TrainDataset:
    """``dataset[(source, row)] -> dict`` of numpy arrays: ``image`` uint8 (S, S, 3) at the
    network's size, ``category``, ``target`` (d,), ``label``, ``soft_label`` (K,) (zeros when
    unused): :meth:`TrainingData.sample`, i.e. the ``posepipe.datasets`` dataset's
    ``sample(row)``; and ``source`` (the training loop's forward passes). Files are opened
    lazily in each process (h5py handles do not survive fork)."""

    def __init__(self, data: TrainingData):
        self.data = data

    def __len__(self) -> int:
        return sum(len(d) for d in self.data.datasets.values())

    def __getitem__(self, key: tuple[int, int]) -> dict:
        source, row = key
        return {**self.data.sample(source, row), "source": np.int64(source)}


# --------------------------------------------------------------------------- in-memory batches

def preload_bytes(data: TrainingData) -> int:
    """Bytes of every used training image at the network's size (uint8)."""
    rows = sum(len(data.used_rows(s)) for s in data.sources)
    return rows * data.image_size * data.image_size * 3


# a preload goes onto a GPU when it takes at most this share of the GPU's free memory
DEVICE_SHARE = 0.25


class MemoryData:
    """Every training image of the used rows in one uint8 tensor (N, S, S, 3) at the network's
    size, with its category, target, label and soft label: a batch is an index gather, no
    DataLoader, no worker processes, no per-sample file reads. For a GPU, :meth:`place` moves
    the tensors onto it when they fit (a batch is then a gather on the GPU), else into
    page-locked memory (a batch is gathered there and copied without blocking).

    Read through the same datasets as :class:`TrainDataset` (``dataset.images(rows)``: stored
    images and patches read in blocks and resized with the same function; patches that are not
    materialised warped once here by the same reader; ``DictionaryLabels.soft_labels``), so the
    bytes are those of the streamed items and a run gives the same model with or without preloading.
    """

    def __init__(self, data: TrainingData, log=print):
        import torch

        self.position: dict[int, np.ndarray] = {}  # per source: data row -> index in the tensors (-1: unused)
        images, category, target, label, soft = [], [], [], [], []
        k = data.dictionary.k if data.dictionary is not None else 0
        total = 0
        for source in data.sources:
            d = data.datasets[source]
            used = data.used_rows(source)
            position = np.full(len(d), -1, dtype=np.int64)
            position[used] = np.arange(len(used)) + total
            self.position[source] = position
            if not d.pixels_stored:
                log(f"warping {len(used)} jitter patches once into memory (jitter.h5 has no stored patches; "
                    f"`posepipe jitter --materialize` stores them)")
            images.append(d.images(used))
            category.append(d.categories[used])
            target.append(d.targets[used])
            label.append(d.dictionary.labels[used] if d.dictionary is not None
                         else np.full(len(used), -1, dtype=np.int64))
            if data.soft_labels and d.dictionary is not None:
                soft.append(d.dictionary.soft_labels(used))
            total += len(used)
        self.images = torch.from_numpy(np.concatenate(images))
        self.category = torch.from_numpy(np.concatenate(category).astype(np.int64))
        self.target = torch.from_numpy(np.concatenate(target).astype(np.float32))
        self.label = torch.from_numpy(np.concatenate(label).astype(np.int64))
        self.soft = torch.from_numpy(np.concatenate(soft)) if soft else None
        self.k = k
        self.device = torch.device("cpu")  # where images, target, label and soft are (category: on the host,
        self.pinned = False  # where the batch's layout is made); pinned: in page-locked host memory

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.images, self.category, self.target, self.label,
                                                          self.soft) if t is not None)

    def place(self, device, log=print) -> None:
        """For a GPU ``device``: the tensors onto it when they take at most :data:`DEVICE_SHARE` of
        its free memory, else into page-locked host memory. Nothing changes for the CPU."""
        import torch

        if device.type != "cuda":
            return
        mb = self.nbytes() / (1 << 20)
        free, _ = torch.cuda.mem_get_info(device)
        on_device = self.nbytes() <= DEVICE_SHARE * free
        if on_device:
            log(f"preloaded images on {device} ({mb:.0f} MiB): batches are gathered there")
        else:
            log(f"preloaded images in page-locked host memory ({mb:.0f} MiB, more than {DEVICE_SHARE:.0%} of "
                f"{device}'s free {free / (1 << 20):.0f} MiB)")

        def move(t):
            return None if t is None else t.to(device) if on_device else t.pin_memory()

        self.images, self.target, self.label, self.soft = (move(t) for t in (self.images, self.target, self.label,
                                                                              self.soft))
        self.device = device if on_device else self.device
        self.pinned = not on_device

    def index(self, items: list[tuple[int, int]]):
        import torch

        return torch.from_numpy(np.array([self.position[s][r] for s, r in items], dtype=np.int64))

    def batch(self, items: list[tuple[int, int]]) -> dict:
        """The batch of (source, row) items as tensors (the keys of :class:`TrainDataset` items):
        ``category`` on the host, the others where the preload is (after :meth:`place`: on the
        GPU, or in page-locked host memory)."""
        import torch

        idx = self.index(items)
        at = idx
        if self.device.type != "cpu":
            from posepipe.training.devices import host_to_device

            at = host_to_device(idx, self.device)

        def gather(t):
            return _gather_pinned(t, idx) if self.pinned else t[at]

        if self.soft is not None:
            soft = gather(self.soft)
        else:
            soft = torch.zeros(len(idx), self.k, device=self.device, pin_memory=self.pinned)
        return {"image": gather(self.images), "category": self.category[idx], "target": gather(self.target),
                "label": gather(self.label), "soft_label": soft,
                "source": torch.tensor([source for source, _ in items], dtype=torch.int64)}


def _gather_pinned(source, idx):
    """``source[idx]`` gathered into page-locked memory (for a copy to the GPU that does not block)."""
    import torch

    out = torch.empty((len(idx),) + tuple(source.shape[1:]), dtype=source.dtype, pin_memory=True)
    return torch.index_select(source, 0, idx, out=out)
