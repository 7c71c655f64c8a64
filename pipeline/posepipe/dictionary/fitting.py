"""Which dictionaries a run fits (one per class, or one shared) and fitting them.

:class:`DictionaryConfig` is the ``dictionary`` stage's typed configuration; :func:`fit_items`
plans one :class:`FitItem` a group (its targets, seed and the K of each requested K, lowered
or refused when a group has too few distinct poses); :func:`fit_group` fits one (in worker
processes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from posepipe.core.errors import InputError
from posepipe.dictionary import kmeans as pdict
from posepipe.dictionary.samples import Samples
from posepipe.io import contracts as C
from posepipe.pascal3d.layout import CLASSES, class_order, common_dataset_classes

SHARED = "shared"  # the group of a dictionary shared by all classes


@dataclass(frozen=True)
class DictionaryConfig:
    """What the ``dictionary`` stage fits and labels (see ``manifests/dictionary.toml``).

    ``ks``: the requested K (several: a sweep of the quantization floor, ``sweep``);
    ``fit_files`` / ``label_files``: contract names of the files clustered / labelled;
    ``classes``: only these (empty: all present); ``gamma`` 0: the default soft-label gamma.
    """

    ks: tuple[int, ...]
    sweep: bool
    repr: str
    convention: str
    metric: str
    source: str
    fit_files: tuple[str, ...]
    label_files: tuple[str, ...]
    per_class: bool
    classes: tuple[str, ...]
    train_splits: tuple[str, ...]
    seed: int
    gamma: float
    reduce_k: bool
    compare: bool
    kmeans: pdict.KMeansSettings

    @property
    def metrics(self) -> list[str]:
        """The chosen metric first, then the other one when comparing."""
        return [self.metric] + ([m for m in pdict.METRICS if m != self.metric] if self.compare else [])


@dataclass(frozen=True)
class FitItem:
    group: str
    seed: int
    targets: np.ndarray
    ks: tuple[int, ...]
    repr: str
    metrics: tuple[str, ...]
    settings: pdict.KMeansSettings


def group_names(config: DictionaryConfig, samples: dict[str, Samples]) -> list[str]:
    """The dictionaries to fit: :data:`SHARED`, or every class of the fit files (release order)."""
    if not config.per_class:
        return [SHARED]
    present = set()
    for name in config.fit_files:
        present |= set(samples[name].classes)
    return class_order(present, class_list(samples))


def class_list(samples: dict[str, Samples]) -> tuple[str, ...]:
    """The data set's class list that orders and numbers the dictionaries: that of the sample
    files that name their own (``crops.h5`` / ``jitter.h5`` of ObjectNet3D), else Pascal3D+'s,
    followed by any class of the files it lacks (alphabetically)."""
    order = common_dataset_classes(s.dataset_classes for s in samples.values())
    held = set().union(*(set(s.classes) for s in samples.values())) if samples else set()
    return tuple(class_order(set(order) | held, order))


def group_mask(group: str, s: Samples) -> np.ndarray:
    """The samples of ``s`` a group's dictionary covers."""
    return np.ones(len(s.classes), dtype=bool) if group == SHARED else s.classes == group


def group_seed(seed: int, group: str, classes: tuple[str, ...] = CLASSES) -> int:
    """The K-Means seed of a group: ``seed`` and the group's position in the data set's class
    list ``classes`` (:data:`SHARED` after them)."""
    position = len(classes) if group == SHARED else classes.index(group)
    return pdict._sub_seed(seed, position)


def files_text(names) -> str:
    """``rendered.h5 + crops.h5``: the files of the contracts ``names``."""
    return " + ".join(C.CONTRACTS[name].file for name in names)


def plan_ks(config: DictionaryConfig, group: str, targets: np.ndarray, log: Callable[[str], None]) -> list[int]:
    """K per requested K for this group: refused or reduced when there are too few distinct poses."""
    distinct = min(pdict.distinct_count(targets, config.repr, m) for m in config.metrics)
    what = "all classes" if group == SHARED else f"class {group!r}"
    out = []
    for k in config.ks:
        if distinct >= k:
            out.append(k)
            continue
        if distinct < 2 or not config.reduce_k:
            raise InputError(f"{what} has {distinct} distinct training poses in {files_text(config.fit_files)}, "
                             f"fewer than K = {k}",
                             hint="lower --k, or pass --reduce-k (manifest reduce_k = true)" if distinct >= 2
                             else "a dictionary needs at least 2 distinct poses")
        log(f"dictionary: {what}: K reduced from {k} to {distinct} (its distinct training poses)")
        out.append(distinct)
    return out


def check_groups(config: DictionaryConfig, samples: dict[str, Samples], groups: list[str]) -> None:
    """Per class: every class with samples in a labelled file has a dictionary."""
    if not config.per_class:
        return
    for name in config.label_files:
        missing = class_order(set(samples[name].classes) - set(groups), class_list(samples))
        if missing:
            raise InputError(f"class {missing[0]!r} has training samples here but none in the fit source "
                             f"{config.source!r}, so it has no dictionary", path=samples[name].path,
                             hint="fit on a source that has it (--source all) or restrict `classes`")


def fit_items(config: DictionaryConfig, samples: dict[str, Samples], groups: list[str],
              log: Callable[[str], None]) -> list[FitItem]:
    """One fit a group: the targets of its samples in the fit files, its seed and its K."""
    items = []
    classes = class_list(samples)
    for group in groups:
        targets = np.concatenate([samples[f].targets[group_mask(group, samples[f])] for f in config.fit_files])
        used = plan_ks(config, group, targets, log)
        items.append(FitItem(group, group_seed(config.seed, group, classes), targets, tuple(used), config.repr,
                             tuple(config.metrics), config.kmeans))
    return items


def fit_group(item: FitItem) -> list[list[pdict.FloorResult]]:
    """For each K, for each metric: the fitted dictionary and its floor (module level: picklable)."""
    return [[pdict.quantization_floor(item.targets, k, item.repr, metric, item.seed, item.settings, reduce_k=False)
             for metric in item.metrics] for k in item.ks]
