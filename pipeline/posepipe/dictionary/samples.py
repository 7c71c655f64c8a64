"""The training samples a pose dictionary is fitted on and labels: rows of rendered.h5, crops.h5, jitter.h5.

Each file is read through :mod:`posepipe.io.contracts` and validated before any work: every
problem is one :class:`~posepipe.core.errors.InputError` line naming the file.

Convention: targets ``y*`` are the file's ``rotvec`` / ``quat`` (camera) or ``rotvec_paper`` /
    ``quat_paper`` (paper) column: axis-angle, or quaternions (quaternion order; all
    posepipe.geometry) put on the hemisphere ``w >= 0``; the rotation ``R*`` is the matching
    ``rotation`` / ``rotation_paper`` column. A target column that disagrees with its rotation
    column by more than :data:`CONSISTENCY_RAD` is refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError
from posepipe.dictionary import kmeans as pdict
from posepipe.geometry import so3 as geometry
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings
from posepipe.names import convention_suffix
from posepipe.pascal3d.layout import CLASSES, DATASET_CLASSES_ATTR, common_dataset_classes, dataset_classes

CONSISTENCY_RAD = 1e-5


@dataclass
class Samples:
    """The training samples of one source file: rows, classes, targets and rotations."""

    name: str
    path: Path
    index: np.ndarray  # int64 rows in the file
    classes: np.ndarray  # object array of class names
    targets: np.ndarray  # (n, D) canonical targets
    rotations: np.ndarray  # (n, 3, 3)
    dataset_classes: tuple[str, ...] = CLASSES  # the file's data set's class list (layout.dataset_classes)

    def take(self, mask: np.ndarray) -> Samples:
        return Samples(self.name, self.path, self.index[mask], self.classes[mask], self.targets[mask],
                       self.rotations[mask], self.dataset_classes)


def target_columns(repr: str, convention: str) -> tuple[str, str]:
    """The target and rotation columns of ``repr`` in ``convention``: e.g. ``("quat_paper", "rotation_paper")``."""
    suffix = convention_suffix(convention)
    return ("rotvec" if repr == "axis-angle" else "quat") + suffix, "rotation" + suffix


def read_split(path: Path, train_splits) -> np.ndarray:
    """Boolean per crops.h5 row: its split is a training split."""
    with C.open_input(path, "crops", require=("split",)) as fh:
        split = read_strings(fh["split"])
    return np.isin(np.asarray(split, dtype=object), list(train_splits))


def _training_rows(fh, name: str, path: Path, n: int, train_splits, crop_is_train: np.ndarray | None) -> np.ndarray:
    """Boolean per row: a training sample (crops.h5: its split; jitter.h5: its crop's split)."""
    if name == "crops":
        split = read_strings(C.dataset(fh, "split", path, name))
        if len(split) != n:
            raise InputError(f"'split' has {len(split)} rows but 'class' has {n}", path=path)
        return np.isin(np.asarray(split, dtype=object), list(train_splits))
    if name == "jitter" and crop_is_train is not None:
        crop = np.asarray(C.dataset(fh, "crop", path, name)[()])
        if crop.shape != (n,) or not np.issubdtype(crop.dtype, np.integer):
            raise InputError(f"'crop' must be {n} integer rows, got {crop.dtype} {crop.shape}", path=path)
        bad = np.flatnonzero((crop < 0) | (crop >= len(crop_is_train)))
        if len(bad):
            raise InputError(f"row {bad[0]}: crop {crop[bad[0]]} is not a row of crops.h5 "
                             f"({len(crop_is_train)} rows)", path=path, hint=C.rerun_hint("jitter"))
        return crop_is_train[crop]
    return np.ones(n, dtype=bool)


def _check_values(name: str, path: Path, index: np.ndarray, classes: np.ndarray, columns: dict[str, np.ndarray],
                  target_col: str, repr: str, known: tuple[str, ...] = CLASSES) -> None:
    """Known classes (of the data set's list ``known``), finite targets and rotations, no zero
    quaternion (rows named by ``index``)."""
    unknown = sorted(set(classes) - set(known))
    if unknown:
        raise InputError(f"unknown class {unknown[0]!r} in 'class'", path=path)
    for column, values in columns.items():
        finite = np.isfinite(values).all(axis=tuple(range(1, values.ndim)))
        if not finite.all():
            row = index[np.flatnonzero(~finite)[0]]
            raise InputError(f"row {row}: {column!r} is not finite", path=path)
    targets = columns[target_col]
    if repr == "quaternion" and len(targets):
        norms = np.linalg.norm(targets, axis=1)
        if np.any(norms < 1e-6):
            row = index[np.flatnonzero(norms < 1e-6)[0]]
            raise InputError(f"row {row}: {target_col!r} is a zero quaternion", path=path)


def _check_consistent(name: str, path: Path, index: np.ndarray, targets: np.ndarray, rotations: np.ndarray,
                      repr: str, target_col: str, rotation_col: str) -> None:
    """The targets and the rotations name the same rotations (within :data:`CONSISTENCY_RAD`)."""
    if not len(targets):
        return
    gap = geometry.rotmat_geodesic_distance(pdict.to_rotations(targets, repr), rotations)
    bad = np.flatnonzero(~(gap <= CONSISTENCY_RAD))
    if len(bad):
        row = index[bad[0]]
        raise InputError(f"row {row}: {target_col!r} and {rotation_col!r} are different rotations "
                         f"({np.rad2deg(gap[bad[0]]):.3g} degrees apart)", path=path, hint=C.rerun_hint(name))


def read_samples(name: str, path: Path, repr: str, convention: str, train_splits,
                 crop_is_train: np.ndarray | None, known: tuple[str, ...] | None = None) -> Samples:
    """Training samples of one source file (contract ``name``), in row order, validated: its
    classes those of its own class list, else of ``known`` (default Pascal3D+'s 12)."""
    path = Path(path)
    target_col, rotation_col = target_columns(repr, convention)
    with C.open_input(path, name) as fh:
        classes = np.asarray(read_strings(C.dataset(fh, "class", path, name)), dtype=object)
        n = len(classes)
        targets = np.asarray(C.dataset(fh, target_col, path, name)[()], dtype=np.float64)
        rotations = np.asarray(C.dataset(fh, rotation_col, path, name)[()], dtype=np.float64)
        keep = _training_rows(fh, name, path, n, train_splits, crop_is_train)
        if DATASET_CLASSES_ATTR in fh.attrs or known is None:
            known = dataset_classes(fh.attrs)
    dim = pdict.dimension(repr)
    if targets.shape != (n, dim):
        raise InputError(f"{target_col!r} has shape {targets.shape}, expected ({n}, {dim})", path=path)
    if rotations.shape != (n, 3, 3):
        raise InputError(f"{rotation_col!r} has shape {rotations.shape}, expected ({n}, 3, 3)", path=path)
    index = np.flatnonzero(keep).astype(np.int64)
    classes, targets, rotations = classes[index], targets[index], rotations[index]
    _check_values(name, path, index, classes, {target_col: targets, rotation_col: rotations}, target_col, repr,
                  known)
    targets = pdict.canonical_targets(targets, repr)
    _check_consistent(name, path, index, targets, rotations, repr, target_col, rotation_col)
    return Samples(name, path, index, classes, targets, rotations, known)


def _own_classes(path: Path, name: str) -> tuple[str, ...]:
    with C.open_input(path, name) as fh:
        return dataset_classes(fh.attrs)


def read_all(paths: dict[str, Path], names, repr: str, convention: str, train_splits,
             classes=()) -> dict[str, Samples]:
    """The samples of each file of ``names`` (in that order), only of ``classes`` when given; a
    jitter.h5 sample is a training sample when its crop (``paths["crops"]``) is."""
    crop_is_train = read_split(paths["crops"], train_splits) if "jitter" in paths else None
    # the work directory's class list: that of the real data's files (rendered.h5 names none)
    known = common_dataset_classes(_own_classes(paths[name], name) for name in names)
    out = {}
    for name in names:
        samples = read_samples(name, paths[name], repr, convention, train_splits, crop_is_train, known)
        if classes:
            samples = samples.take(np.isin(samples.classes, list(classes)))
        out[name] = samples
    return out
