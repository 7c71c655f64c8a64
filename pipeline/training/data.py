"""Training data of the train stage: per-category pools, balanced batches, a torch Dataset.

Sources: ``rendered`` rows of ``rendered.h5`` (its ``images``) and ``real`` rows of
``jitter.h5`` through ``posepipe.jitter.dataset.JitterSource`` (its materialised ``patches``, or
patches warped on the fly from the source photos inside the DataLoader workers). Every row of
``jitter.h5`` is a training sample (the jitter stage jitters the training split only).

Convention: targets y* are the files' ``rotvec`` / ``quat`` columns (camera) or
    ``rotvec_paper`` / ``quat_paper`` (paper); axis-angle, quaternion order (posepipe.geometry).
Labels l* and soft labels p* come from ``dictionary.h5`` (``/{class}`` or ``/shared``, its
``rendered`` and ``jitter`` subgroups: ``index`` rows of the data file, ``labels``,
``soft_labels``). Rows the dictionary does not label are left out for dictionary models.

Batches: for each category (in ``CLASSES`` order) ``r`` rendered then ``r`` real samples
(``2 r`` of the one source for ``rendered`` / ``real`` only). Each (category, source) draws
from its own endless stream of seeded permutations (seed, trial, epoch, category, source), so
an epoch's batches depend only on those numbers: resuming at an epoch boundary reproduces them.
With several processes (torch.distributed) each rank loads the categories ``rank::world``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings
from posepipe.pascal3d.layout import CLASSES

SOURCES = ("rendered", "real")
RENDERED, REAL = 0, 1


def target_column(repr: str, convention: str) -> str:
    return ("rotvec" if repr == "axis-angle" else "quat") + ("_paper" if convention == "paper" else "")


@dataclass
class Dictionary:
    """Key poses and labels of every category (``centers`` (C, K, d) in class order)."""

    centers: np.ndarray
    k: int
    gamma: float | None
    # per source: label of each data row (-1: not labelled), and where its soft label is
    labels: dict[int, np.ndarray] = field(default_factory=dict)
    soft_group: dict[int, np.ndarray] = field(default_factory=dict)
    soft_row: dict[int, np.ndarray] = field(default_factory=dict)
    group_names: list[str] = field(default_factory=list)


@dataclass
class TrainingData:
    """What the sampler and the Dataset need; picklable (no open files)."""

    classes: list[str]
    sources: tuple[int, ...]
    paths: dict[str, str]
    targets: dict[int, np.ndarray]
    row_class: dict[int, np.ndarray]  # category index of each row, -1 if not used
    pools: dict[tuple[int, int], np.ndarray]  # (category, source) -> rows
    image_size: int
    dictionary: Dictionary | None = None
    materialized: bool = True
    soft_labels: bool = False


def _read_class_column(fh: h5py.File, path: str) -> list[str]:
    if "class" not in fh:
        raise InputError("has no 'class' column", path=path)
    return read_strings(fh["class"])


def _read_targets(fh: h5py.File, column: str, path: str, dim: int) -> np.ndarray:
    if column not in fh:
        raise InputError(f"has no {column!r} column (the target of this repr and convention)", path=path)
    values = np.asarray(fh[column][()], dtype=np.float32)
    if values.ndim != 2 or values.shape[1] != dim:
        raise InputError(f"column {column!r} has shape {values.shape}, expected (N, {dim})", path=path)
    return values


RULE_GAMMA = "dictionary"  # loss.gamma: the dictionary's own gamma, which must be the paper's rule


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
                    lengths: dict[int, int], need_soft: bool, gamma: float | str | None) -> Dictionary:
    subgroup = {RENDERED: "rendered", REAL: "jitter"}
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
                                 hint=f"run `{C.producer_command('dictionary')} --k {k}`, or set data.dictionary to a file with "
                                      f"K = {k} (or --k {c.shape[0]})")
            conv = g.attrs.get("convention")
            if conv is not None and str(conv) != convention:
                raise InputError(f"dictionary {name!r} is in the {conv!r} convention, the run uses {convention!r}",
                                 path=path, hint="use the same convention for dictionary and train")
            if need_soft and gamma == RULE_GAMMA:
                check_rule_gamma(g, c, repr, path, name)
            elif need_soft and gamma is not None and "gamma" in g.attrs and \
                    not math.isclose(float(g.attrs["gamma"]), gamma, rel_tol=1e-6):
                raise InputError(f"dictionary {name!r} has soft labels of gamma {float(g.attrs['gamma'])}, the model "
                                 f"uses gamma {gamma}", path=path, hint=f"run `{C.producer_command('dictionary')} --gamma {gamma}`")
            centers.append(c)
            if name not in group_names:
                group_names.append(name)
        if gamma == RULE_GAMMA:  # the rule's value, as stored (the first group's where per class)
            gamma = float(fh[group_names[0]].attrs["gamma"]) if need_soft else None
        d = Dictionary(np.stack(centers), k, gamma, group_names=group_names)
        for source, n in lengths.items():
            labels = np.full(n, -1, dtype=np.int64)
            soft_group = np.full(n, -1, dtype=np.int32)
            soft_row = np.full(n, -1, dtype=np.int64)
            for gi, name in enumerate(group_names):
                sub = fh[name].get(subgroup[source])
                if sub is None:
                    continue
                index = np.asarray(sub["index"][()], dtype=np.int64)
                if index.size and (index.min() < 0 or index.max() >= n):
                    raise InputError(f"{name}/{subgroup[source]}/index points outside the data file's {n} rows",
                                     path=path, hint="rebuild the dictionary after the data changed")
                lab = np.asarray(sub["labels"][()], dtype=np.int64)
                if lab.size and (lab.min() < 0 or lab.max() >= k):
                    raise InputError(f"{name}/{subgroup[source]}/labels outside 0..{k - 1}", path=path)
                labels[index] = lab
                if need_soft:
                    if "soft_labels" not in sub:
                        raise InputError(f"{name}/{subgroup[source]} has no soft_labels", path=path)
                    soft_group[index] = gi
                    soft_row[index] = np.arange(len(index))
            d.labels[source], d.soft_group[source], d.soft_row[source] = labels, soft_group, soft_row
    return d


def load_training_data(manifest: dict, paths: dict[str, Path], k: int, needs_dictionary: bool,
                       soft_labels: bool, image_size: int, log=print) -> TrainingData:
    """Read the columns the sampler needs (not the images) and build the per-category pools."""
    from posepipe.models.losses import POSE_DIM

    data = manifest["data"]
    repr, convention = manifest["repr"], manifest["convention"]
    dim = POSE_DIM[repr]
    column = target_column(repr, convention)
    sources = {"both": (RENDERED, REAL), "rendered": (RENDERED,), "real": (REAL,)}[data["sources"]]
    file_of = {RENDERED: str(paths["rendered"]) if RENDERED in sources else "",
               REAL: str(paths["jitter"]) if REAL in sources else ""}
    classes_of, targets, materialized = {}, {}, True
    for source in sources:
        path = file_of[source]
        with C.open_input(path, "rendered" if source == RENDERED else "jitter") as fh:
            classes_of[source] = _read_class_column(fh, path)
            targets[source] = _read_targets(fh, column, path, dim)
            if len(targets[source]) != len(classes_of[source]):
                raise InputError("'class' and target columns differ in length", path=path)
            if source == RENDERED:
                if "images" not in fh or fh["images"].ndim != 4:
                    raise InputError("has no (N, S, S, 3) 'images' dataset", path=path)
            elif "patches" not in fh:
                materialized = False
    if not materialized and "annotations" not in paths:
        raise InputError("has no materialised patches and no annotations.h5 to warp them from", path=file_of[REAL])
    present = [set(classes_of[s]) for s in sources]
    wanted = list(data["classes"]) or [c for c in CLASSES if all(c in p for p in present)]
    for source in sources:
        missing = [c for c in wanted if c not in set(classes_of[source])]
        if missing:
            raise InputError(f"has no samples of class {missing[0]!r}", path=file_of[source],
                             hint="set data.classes to the classes present, or use --sources")
    if not wanted:
        raise InputError("no class has samples in every source", path=file_of[sources[0]])
    dictionary = None
    if needs_dictionary:
        dictionary = load_dictionary(str(paths["dictionary"]), wanted, repr, convention, dim, k,
                                     {s: len(targets[s]) for s in sources}, soft_labels,
                                     manifest["loss"]["gamma"])
    index_of = {c: i for i, c in enumerate(wanted)}
    row_class, pools = {}, {}
    for source in sources:
        cats = np.array([index_of.get(c, -1) for c in classes_of[source]], dtype=np.int64)
        if dictionary is not None:
            cats = np.where(dictionary.labels[source] >= 0, cats, -1)
        row_class[source] = cats
        for ci, cls in enumerate(wanted):
            rows = np.flatnonzero(cats == ci)
            if rows.size == 0:
                raise InputError(f"no {'labelled ' if dictionary else ''}samples of class {cls!r}",
                                 path=file_of[source], hint="rebuild the dictionary over this data"
                                 if dictionary else None)
            pools[(ci, source)] = rows
    return TrainingData(classes=wanted, sources=sources,
                        paths={"rendered": file_of[RENDERED], "jitter": file_of[REAL],
                               "annotations": str(paths.get("annotations", "")),
                               "dictionary": str(paths.get("dictionary", ""))},
                        targets=targets, row_class=row_class, pools=pools, image_size=image_size,
                        dictionary=dictionary, materialized=materialized, soft_labels=soft_labels)


# --------------------------------------------------------------------------- sampling

def per_source_count(r: int, sources: tuple[int, ...]) -> int:
    """Samples of each source per category and batch: r, or 2 r when only one source is used."""
    return r if len(sources) == 2 else 2 * r


def steps_per_epoch(data: TrainingData, r: int, requested: int) -> int:
    """``requested``, or (0) enough steps for the largest category's real samples (rendered
    samples when training on rendered images only) to be drawn once."""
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


def epoch_batches(data: TrainingData, r: int, steps: int, seed: int, trial: int, epoch: int,
                  categories: list[int]) -> list[list[tuple[int, int]]]:
    """The (source, row) items of every step of one epoch, for the given categories."""
    n = per_source_count(r, data.sources)
    streams = {(c, s): _stream(data.pools[(c, s)], steps * n, (seed, trial, epoch, c, s))
               for c in categories for s in data.sources}
    return [[(s, int(row)) for c in categories for s in data.sources
             for row in streams[(c, s)][step * n:(step + 1) * n]] for step in range(steps)]


def rank_categories(num_classes: int, rank: int, world: int) -> list[int]:
    return list(range(rank, num_classes, world))


# --------------------------------------------------------------------------- torch Dataset

class TrainDataset:
    """``dataset[(source, row)] -> dict`` of numpy arrays: ``image`` uint8 (S, S, 3) at the
    network's size, ``category``, ``target`` (d,), ``label``, ``soft_label`` (K,) (zeros when
    unused). Files are opened lazily in each process (h5py handles do not survive fork)."""

    def __init__(self, data: TrainingData):
        self.data = data
        self._pid = None
        self._files: dict = {}
        self._jitter = None

    def _open(self):
        if self._pid == os.getpid():
            return
        self._pid = os.getpid()
        d = self.data
        self._files = {}
        if RENDERED in d.sources:
            self._files[RENDERED] = h5py.File(d.paths["rendered"], "r")
        if REAL in d.sources:
            try:
                from posepipe.jitter.dataset import JitterSource
            except ImportError:
                JitterSource = None
            if JitterSource is not None:
                # the jitter stage's reader: stored patches, or one warp of the cached source photo
                self._jitter = JitterSource(d.paths["jitter"], d.paths["annotations"] or None, columns=())
            elif d.materialized:
                self._files[REAL] = h5py.File(d.paths["jitter"], "r")
            else:
                raise InputError("jitter.h5 has no materialised patches and posepipe.jitter.dataset is not "
                                 "available", path=d.paths["jitter"], hint=f"run `{C.producer_command('jitter')} --materialize`")
        if d.soft_labels and d.dictionary is not None:
            self._files["dictionary"] = h5py.File(d.paths["dictionary"], "r")

    def __len__(self) -> int:
        return sum(len(v) for v in self.data.targets.values())

    def _image(self, source: int, row: int) -> np.ndarray:
        if source == RENDERED:
            image = self._files[RENDERED]["images"][row]
        elif self._jitter is None:
            image = self._files[REAL]["patches"][row]
        else:
            image = self._jitter.patch(row)
        from posepipe.models.network import resize_images

        return resize_images(np.asarray(image, dtype=np.uint8)[None], self.data.image_size)[0]

    def __getitem__(self, key: tuple[int, int]) -> dict:
        self._open()
        source, row = key
        d = self.data
        k = d.dictionary.k if d.dictionary is not None else 0
        item = {
            "image": self._image(source, row),
            "category": np.int64(d.row_class[source][row]),
            "target": d.targets[source][row],
            "label": np.int64(d.dictionary.labels[source][row]) if d.dictionary is not None else np.int64(-1),
            "soft_label": np.zeros(k, dtype=np.float32),
        }
        if d.soft_labels and d.dictionary is not None:
            group = d.dictionary.group_names[d.dictionary.soft_group[source][row]]
            sub = "rendered" if source == RENDERED else "jitter"
            item["soft_label"] = np.asarray(
                self._files["dictionary"][group][sub]["soft_labels"][d.dictionary.soft_row[source][row]],
                dtype=np.float32)
        return item


# --------------------------------------------------------------------------- in-memory batches

def preload_bytes(data: TrainingData) -> int:
    """Bytes of every used training image at the network's size (uint8)."""
    rows = sum(int((data.row_class[s] >= 0).sum()) for s in data.sources)
    return rows * data.image_size * data.image_size * 3


class MemoryData:
    """Every training image of the used rows in one uint8 tensor (N, S, S, 3) at the network's
    size, with its category, target, label and soft label: a batch is an index gather, no
    DataLoader, no worker processes, no per-sample file reads.

    Images are the bytes :class:`TrainDataset` yields for the same (source, row) (rendered and
    materialised patches are read whole and resized with the same function; patches that are
    not materialised are warped once here through the same reader), so a run gives the same
    model with or without preloading.
    """

    def __init__(self, data: TrainingData, log=print):
        import torch

        from posepipe.models.network import resize_images

        self.position: dict[int, np.ndarray] = {}  # per source: data row -> index in the tensors (-1: unused)
        images, category, target, label, soft = [], [], [], [], []
        k = data.dictionary.k if data.dictionary is not None else 0
        reader = TrainDataset(data)
        total = 0
        for source in data.sources:
            cats = data.row_class[source]
            used = np.flatnonzero(cats >= 0)
            position = np.full(len(cats), -1, dtype=np.int64)
            position[used] = np.arange(len(used)) + total
            self.position[source] = position
            stored = source == RENDERED or data.materialized
            if stored:
                name, dataset = (data.paths["rendered"], "images") if source == RENDERED else \
                    (data.paths["jitter"], "patches")
                with h5py.File(name, "r") as fh:
                    block = np.asarray(fh[dataset][()], dtype=np.uint8)[used]
                block = np.concatenate([resize_images(block[i:i + 1024], data.image_size)
                                        for i in range(0, len(block), 1024)]) if len(block) else \
                    np.zeros((0, data.image_size, data.image_size, 3), np.uint8)
            else:
                log(f"warping {len(used)} jitter patches once into memory (jitter.h5 has no stored patches; "
                    f"`posepipe jitter --materialize` stores them)")
                reader._open()
                block = np.empty((len(used), data.image_size, data.image_size, 3), dtype=np.uint8)
                for i, row in enumerate(used):
                    block[i] = reader._image(source, int(row))
            images.append(block)
            category.append(cats[used])
            target.append(data.targets[source][used])
            label.append(data.dictionary.labels[source][used] if data.dictionary is not None
                         else np.full(len(used), -1, dtype=np.int64))
            if data.soft_labels and data.dictionary is not None:
                soft.append(_soft_labels(data, source, used))
            total += len(used)
        self.images = torch.from_numpy(np.concatenate(images))
        self.category = torch.from_numpy(np.concatenate(category).astype(np.int64))
        self.target = torch.from_numpy(np.concatenate(target).astype(np.float32))
        self.label = torch.from_numpy(np.concatenate(label).astype(np.int64))
        self.soft = torch.from_numpy(np.concatenate(soft)) if soft else None
        self.k = k

    def index(self, items: list[tuple[int, int]]):
        import torch

        return torch.from_numpy(np.array([self.position[s][r] for s, r in items], dtype=np.int64))

    def batch(self, items: list[tuple[int, int]]) -> dict:
        """The batch of (source, row) items as tensors (the keys of :class:`TrainDataset` items)."""
        import torch

        idx = self.index(items)
        soft = self.soft[idx] if self.soft is not None else torch.zeros(len(idx), self.k)
        return {"image": self.images[idx], "category": self.category[idx], "target": self.target[idx],
                "label": self.label[idx], "soft_label": soft}


def _soft_labels(data: TrainingData, source: int, rows: np.ndarray) -> np.ndarray:
    d = data.dictionary
    sub = "rendered" if source == RENDERED else "jitter"
    out = np.zeros((len(rows), d.k), dtype=np.float32)
    groups = d.soft_group[source][rows]
    with h5py.File(data.paths["dictionary"], "r") as fh:
        for gi, name in enumerate(d.group_names):
            mask = groups == gi
            if mask.any():
                table = np.asarray(fh[name][sub]["soft_labels"][()], dtype=np.float32)
                out[mask] = table[d.soft_row[source][rows[mask]]]
    return out
