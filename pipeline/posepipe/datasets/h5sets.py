"""torch Datasets over crops.h5, rendered.h5 and jitter.h5 (see :mod:`posepipe.datasets`).

The train stage reads its samples through these classes too (:meth:`_PoseDataset.sample`,
:meth:`_PoseDataset.images`, :meth:`DictionaryLabels.soft_labels`; ``posepipe.training.data``).

Convention: camera or paper (posepipe.geometry); axis-angle in radians, quaternion order.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings
from posepipe.io.images import mirror_where, resize_images
from posepipe.names import CONVENTIONS, convention_suffix

TARGETS = ("rotation", "axis-angle", "quaternion")
_DIM = {"rotation": (3, 3), "axis-angle": (3,), "quaternion": (4,)}


def target_column(target: str, convention: str) -> str:
    """The column of a target: ``rotation``, ``rotvec`` or ``quat``, ``_paper`` for the paper convention."""
    if target not in TARGETS:
        raise InputError(f"unknown target {target!r}", hint=f"one of {', '.join(TARGETS)}")
    if convention not in CONVENTIONS:
        raise InputError(f"unknown convention {convention!r}", hint="camera or paper")
    base = {"rotation": "rotation", "axis-angle": "rotvec", "quaternion": "quat"}[target]
    return base + convention_suffix(convention)


def _open(path: Path, what: str) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except FileNotFoundError:
        raise InputError(f"{what} not found", path=path) from None
    except OSError as exc:
        raise InputError(f"not a readable HDF5 file ({exc})", path=path) from None


def file_classes(path, what: str) -> list[str]:
    """The ``class`` column of a data file (``what``: its name in the error line)."""
    with _open(Path(path), what) as fh:
        if "class" not in fh:
            raise InputError("has no 'class' column", path=path)
        return read_strings(fh["class"])


def default_classes(paths: dict[str, Path]) -> list[str]:
    """The classes present in every file of ``paths`` (name in the error line -> path), in the
    files' data set's order (:func:`posepipe.pascal3d.layout.common_dataset_classes`)."""
    from posepipe.pascal3d.layout import class_order, common_dataset_classes, dataset_classes

    held, lists = [], []
    for what, path in paths.items():
        held.append(set(file_classes(path, what)))
        with _open(Path(path), what) as fh:
            lists.append(dataset_classes(fh.attrs))
    common = set.intersection(*held) if held else set()
    return class_order(common, common_dataset_classes(lists))


def _column(fh: h5py.File, name: str, path: Path, n: int | None, shape: tuple, dtype=np.float32,
            note: str = "") -> np.ndarray:
    if name not in fh:
        raise InputError(f"has no {name!r} column{note}", path=path)
    values = np.asarray(fh[name][()], dtype=dtype)
    if values.shape[1:] != shape or (n is not None and len(values) != n):
        raise InputError(f"column {name!r} has shape {values.shape}, expected ({n if n is not None else 'N'}, "
                         f"{', '.join(map(str, shape))})", path=path)
    return values


class DictionaryLabels:
    """Labels of one data file from ``dictionary.h5`` (``/{class}`` or ``/shared``, subgroup
    ``rendered`` | ``crops`` | ``jitter``: ``index``, ``labels``, ``soft_labels``); soft labels are
    read a row at a time, in each process."""

    def __init__(self, path, subgroup: str, rows: int, classes: list[str]):
        self.path = Path(path)
        self.subgroup = subgroup
        self.labels = np.full(rows, -1, dtype=np.int64)
        self._soft_group = np.full(rows, -1, dtype=np.int32)
        self._soft_row = np.full(rows, -1, dtype=np.int64)
        self.groups: list[str] = []
        self.without_soft: list[str] = []  # "group/subgroup" that label rows but store no soft labels
        self._pid: int | None = None
        self._fh: Any = None  # the h5py.File of this process, opened on first use
        self._tables: dict[int, h5py.Dataset] = {}  # its soft-label tables looked up, by group
        with _open(self.path, "dictionary.h5") as fh:
            names = ["shared"] if "shared" in fh else [c for c in dict.fromkeys(classes) if c in fh]
            if not names:
                raise InputError("has no dictionary of any class of the data", path=self.path,
                                 hint=C.rerun_hint("dictionary", suffix=" over the same data"))
            ks = {int(fh[n]["centers"].shape[0]) for n in names if "centers" in fh[n]}
            self.k = ks.pop() if len(ks) == 1 else 0
            if not self.k:
                raise InputError("dictionaries without 'centers' or of different K", path=self.path)
            for name in names:
                sub = fh[name].get(subgroup)
                if sub is None:
                    continue
                index = np.asarray(sub["index"][()], dtype=np.int64)
                if index.size and (index.min() < 0 or index.max() >= rows):
                    raise InputError(f"{name}/{subgroup}/index points outside the data file's {rows} rows",
                                     path=self.path, hint="rebuild the dictionary after the data changed")
                labels = np.asarray(sub["labels"][()], dtype=np.int64)
                if labels.shape != index.shape:
                    raise InputError(f"{name}/{subgroup}/labels has {labels.shape} rows, index {index.shape}",
                                     path=self.path, hint="rebuild the dictionary")
                if labels.size and (labels.min() < 0 or labels.max() >= self.k):
                    raise InputError(f"{name}/{subgroup}/labels outside 0..{self.k - 1}", path=self.path)
                self.labels[index] = labels
                if "soft_labels" in sub:
                    self._soft_group[index] = len(self.groups)
                    self._soft_row[index] = np.arange(len(index))
                else:
                    self.without_soft.append(f"{name}/{subgroup}")
                self.groups.append(name)

    def __getstate__(self):
        return {**self.__dict__, "_pid": None, "_fh": None, "_tables": {}}

    def soft_label(self, row: int) -> np.ndarray:
        g = self._soft_group[row]
        if g < 0:
            return np.zeros(self.k, dtype=np.float32)
        if self._pid != os.getpid():
            self._fh, self._pid = h5py.File(self.path, "r"), os.getpid()
            self._tables = {}
        table = self._tables.get(g)
        if table is None:  # looked up once in each process (a lookup costs more than the row)
            table = self._tables[g] = self._fh[self.groups[g]][self.subgroup]["soft_labels"]
        return np.asarray(table[self._soft_row[row]], dtype=np.float32)

    def soft_labels(self, rows) -> np.ndarray:
        """The soft labels of many rows (n, K) float32, as :meth:`soft_label` gives them (each
        group's table read once)."""
        rows = np.asarray(rows, dtype=np.int64)
        out = np.zeros((len(rows), self.k), dtype=np.float32)
        groups = self._soft_group[rows]
        if (groups >= 0).any():
            with h5py.File(self.path, "r") as fh:
                for gi, name in enumerate(self.groups):
                    mask = groups == gi
                    if mask.any():
                        table = np.asarray(fh[name][self.subgroup]["soft_labels"][()], dtype=np.float32)
                        out[mask] = table[self._soft_row[rows[mask]]]
        return out


class _PoseDataset:
    """Common part: per-row columns in memory, images read per item (subclasses give ``_pixels``)."""

    kind = ""
    subgroup = ""

    def __init__(self, path, *, target: str = "axis-angle", convention: str = "camera", dictionary=None,
                 transform=None, image_size: int | None = None, classes=None, split: str | None = None):
        self.path = Path(path)
        self.target, self.convention = target, convention
        self.transform = transform
        self.image_size = None if image_size is None else int(image_size)
        column = target_column(target, convention)
        self._pid: int | None = None
        self._fh: Any = None  # the h5py.File of this process, opened on first use
        self._datasets: dict[str, h5py.Dataset] = {}  # its datasets looked up (:meth:`_dataset`)
        with _open(self.path, self.kind) as fh:
            self._validate(fh)
            if "class" not in fh:
                raise InputError("has no 'class' column", path=self.path)
            names = read_strings(fh["class"])
            n = len(names)
            self.targets = _column(fh, column, self.path, n, _DIM[target],
                                   note=" (the target of this representation and convention)")
            rot = target_column("rotation", convention)
            self.rotations = self.targets if target == "rotation" else _column(fh, rot, self.path, n, (3, 3))
            # numpy strings, not objects: forked DataLoader workers share the pages (no refcounts)
            self.splits = np.asarray(read_strings(fh["split"]) if "split" in fh else ["train"] * n, dtype=str)
            self.objects = (np.asarray(fh["object"][()], dtype=np.int64) if "object" in fh
                            else np.full(n, -1, dtype=np.int64))
            from posepipe.pascal3d.layout import class_order, dataset_classes

            order = dataset_classes(fh.attrs)
        self.classes = list(classes) if classes is not None else class_order(names, order)
        index_of = {c: i for i, c in enumerate(self.classes)}
        self.class_names = np.asarray(names, dtype=str)
        self.categories = np.array([index_of.get(c, -1) for c in names], dtype=np.int64)
        self.dictionary = None
        if dictionary is not None:
            self.dictionary = DictionaryLabels(dictionary, self.subgroup, n, self.classes)
        self.split = split
        self._keep = None  # items -> file rows when a split is chosen
        if split is not None:
            self._keep = np.flatnonzero(self.splits == split)
            if not len(self._keep):
                raise InputError(f"has no rows of split {split!r}", path=self.path,
                                 hint=f"splits: {', '.join(sorted(set(self.splits)))}")

    # -- subclass hooks
    def _validate(self, fh: h5py.File) -> None:
        pass

    def _pixels(self, row: int) -> np.ndarray:
        raise NotImplementedError

    def _stored(self):
        """The HDF5 dataset of stored pixels, or None where pixels are made per row."""
        return None

    def _stored_rows(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Rows of :meth:`_stored` holding file rows ``rows``, and which to mirror (None: none)."""
        return rows, None

    @property
    def pixels_stored(self) -> bool:
        """Whether the rows' pixels are stored in the file (else each is made when read: the
        jitter patches of a lazy ``jitter.h5``, warped from the source photo)."""
        return self._stored() is not None

    # -- process-local file handle
    def __getstate__(self):
        return {**self.__dict__, "_pid": None, "_fh": None, "_datasets": {}}

    def _file(self) -> h5py.File:
        if self._pid != os.getpid():  # first use in this process (or a forked worker)
            self._fh, self._pid = h5py.File(self.path, "r"), os.getpid()
            self._datasets = {}
        return self._fh

    def _dataset(self, name: str) -> h5py.Dataset:
        """The file's dataset ``name``, looked up once in each process (a lookup by name costs
        more than reading one 224 px image: the feed reads a row a sample)."""
        fh = self._file()
        found = self._datasets.get(name)
        if found is None:
            found = self._datasets[name] = fh[name]
        return found

    def __len__(self) -> int:
        return len(self.targets) if self._keep is None else len(self._keep)

    def image(self, row: int) -> np.ndarray:
        """The pixels of row ``row``: uint8 (S, S, 3) RGB, resized to ``image_size`` when set."""
        pixels = np.asarray(self._pixels(row), dtype=np.uint8)
        if self.image_size is not None and pixels.shape[0] != self.image_size:
            pixels = resize_images(pixels[None], self.image_size)[0]
        return pixels

    def images(self, rows, block: int = 1024) -> np.ndarray:
        """The pixels of many rows, uint8 (n, S, S, 3): the bytes :meth:`image` gives for each
        (stored pixels read ``block`` file rows at a time, resized with the same function)."""
        rows = np.asarray(rows, dtype=np.int64)
        stored = self._stored()
        if stored is None:
            if not len(rows):
                size = self.image_size or self._pixels(0).shape[0]
                return np.zeros((0, size, size, 3), dtype=np.uint8)
            return np.stack([self.image(int(row)) for row in rows])
        size = self.image_size or int(stored.shape[1])
        out = np.empty((len(rows), size, size, 3), dtype=np.uint8)
        stored_rows, mirrored = self._stored_rows(rows)
        order = np.argsort(stored_rows, kind="stable")
        sorted_rows = stored_rows[order]
        start = 0
        while start < len(rows):  # one read of each block of stored rows that holds wanted rows
            lo = int(sorted_rows[start]) // block * block
            stop = int(np.searchsorted(sorted_rows, lo + block))
            at = order[start:stop]
            chunk = np.asarray(stored[lo:lo + block], dtype=np.uint8)[sorted_rows[start:stop] - lo]
            if mirrored is not None:  # mirrored before the resize, as image() does
                mirror_where(chunk, mirrored[at])
            out[at] = resize_images(chunk, size)
            start = stop
        return out

    def sample(self, row: int, soft_label: bool = True) -> dict:
        """File row ``row`` as numpy arrays, before ``transform``: ``image`` uint8 (S, S, 3)
        (:meth:`image`), ``category`` int64, ``target`` float32, ``label`` int64 (-1 where the
        dictionary does not label the row, or without a dictionary), ``soft_label`` float32 (K,)
        (zeros where unlabelled or with ``soft_label=False``; (0,) without a dictionary). Items
        (``dataset[i]``) and the train stage's samples are made from it."""
        d = self.dictionary
        if d is None:
            label, soft = np.int64(-1), np.zeros(0, dtype=np.float32)
        else:
            label = np.int64(d.labels[row])
            soft = d.soft_label(row) if soft_label else np.zeros(d.k, dtype=np.float32)
        return {"image": self.image(row), "category": np.int64(self.categories[row]), "target": self.targets[row],
                "label": label, "soft_label": soft}

    def __getitem__(self, i):
        """Item ``i`` (the file's row ``i``, or the ``i``-th row of ``split``)."""
        import torch

        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"item {i} out of range 0..{len(self) - 1}")
        row = i if self._keep is None else int(self._keep[i])
        s = self.sample(row)
        image = torch.from_numpy(np.ascontiguousarray(s["image"].transpose(2, 0, 1)))
        if self.transform is not None:
            image = self.transform(image)
        item = {"image": image, "target": torch.from_numpy(s["target"]),
                "rotation": torch.from_numpy(self.rotations[row]),
                "category": int(s["category"]), "class": str(self.class_names[row]),
                "object": int(self.objects[row]), "split": str(self.splits[row]), "index": row}
        if self.dictionary is not None:
            item["label"] = int(s["label"])
            item["soft_label"] = torch.from_numpy(s["soft_label"])
        return item

    def rows(self, split: str | None = None, labelled: bool = False) -> np.ndarray:
        """File rows of the known classes (and of ``split``; labelled by the dictionary with ``labelled``)."""
        keep = self.categories >= 0
        if split is not None:
            keep &= self.splits == split
        if labelled and self.dictionary is not None:
            keep &= self.dictionary.labels >= 0
        return np.flatnonzero(keep)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({str(self.path)!r}, {len(self)} rows, target={self.target!r}, "
                f"convention={self.convention!r})")


class _ImagesDataset(_PoseDataset):
    def _validate(self, fh):
        if "images" not in fh or fh["images"].ndim != 4 or fh["images"].shape[-1] != 3:
            raise InputError("has no (N, S, S, 3) 'images' dataset", path=self.path)

    def _pixels(self, row):
        return self._dataset("images")[row]

    def _stored(self):
        return self._dataset("images")


class CropsDataset(_ImagesDataset):
    """``crops.h5``: ground-truth crops of every split (``split="test"`` keeps one)."""

    kind, subgroup = "crops.h5", "crops"


class RenderedDataset(_ImagesDataset):
    """``rendered.h5``: Render-for-CNN images (split ``train``, object -1)."""

    kind, subgroup = "rendered.h5", "rendered"


class JitterDataset(_PoseDataset):
    """``jitter.h5``: jittered training samples; pixels from :class:`posepipe.jitter.dataset.JitterSource`
    (stored ``patches``, or one warp of the source photo named by ``annotations.h5``)."""

    kind, subgroup = "jitter.h5", "jitter"

    def __init__(self, path, annotations=None, **kwargs):
        from posepipe.jitter.dataset import JitterSource

        self.source = JitterSource(path, annotations, columns=())  # validates the file, pickles without handles
        super().__init__(path, **kwargs)

    def _pixels(self, row):
        return self.source.patch(row)

    def _stored(self):
        return self._dataset("patches") if self.source.stored else None

    def _stored_rows(self, rows):
        return self.source.stored_rows(rows)
