"""posepipe.dictionary.fitting: the groups a run fits and the K of each."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.dictionary.fitting import SHARED, DictionaryConfig, check_groups, fit_items, group_names, plan_ks
from posepipe.dictionary.kmeans import KMeansSettings
from posepipe.dictionary.samples import Samples

CONFIG = DictionaryConfig(ks=(4,), sweep=False, repr="axis-angle", convention="camera", metric="euclidean",
                          source="rendered", fit_files=("rendered",), label_files=("rendered", "jitter"),
                          per_class=True, classes=(), train_splits=("train",), seed=0, gamma=0.0, reduce_k=False,
                          compare=False, kmeans=KMeansSettings(n_init=1))


def samples(name: str, classes: list[str], targets) -> Samples:
    targets = np.asarray(targets, dtype=np.float64)
    return Samples(name, Path(f"{name}.h5"), np.arange(len(classes)), np.asarray(classes, dtype=object), targets,
                   np.tile(np.eye(3), (len(classes), 1, 1)))


def poses(n: int) -> np.ndarray:
    return np.column_stack([np.linspace(0.1, 1.0, n), np.zeros(n), np.zeros(n)])


def test_too_few_distinct_poses_lower_k_with_reduce_k_and_stop_without():
    targets = np.repeat(poses(3), 2, axis=0)  # 3 distinct poses
    lines = []
    assert plan_ks(replace(CONFIG, ks=(2, 4), reduce_k=True), "car", targets, lines.append) == [2, 3]
    assert lines == ["dictionary: class 'car': K reduced from 4 to 3 (its distinct training poses)"]
    with pytest.raises(InputError, match=r"class 'car' has 3 distinct training poses in rendered.h5, fewer than K = 4"):
        plan_ks(CONFIG, "car", targets, print)
    with pytest.raises(InputError, match="all classes has 1 distinct") as caught:
        plan_ks(replace(CONFIG, reduce_k=True), SHARED, np.zeros((5, 3)), print)
    assert caught.value.hint == "a dictionary needs at least 2 distinct poses"


def test_one_dictionary_a_class_of_the_fit_files_in_release_order_or_one_shared():
    fit = {"rendered": samples("rendered", ["sofa", "car", "sofa"], poses(3))}
    assert group_names(CONFIG, fit) == ["car", "sofa"]
    assert group_names(replace(CONFIG, per_class=False), fit) == [SHARED]


def test_a_labelled_class_without_a_dictionary_is_refused_naming_its_file():
    found = {"rendered": samples("rendered", ["car"], poses(1)), "jitter": samples("jitter", ["car", "bus"], poses(2))}
    with pytest.raises(InputError, match="class 'bus' has training samples here but none in the fit source") as caught:
        check_groups(CONFIG, found, group_names(CONFIG, found))
    assert caught.value.path == Path("jitter.h5")
    check_groups(replace(CONFIG, per_class=False), found, [SHARED])  # the shared dictionary covers every class


def test_each_group_fits_the_targets_of_its_own_class_with_a_seed_of_its_own():
    found = {"rendered": samples("rendered", ["car", "sofa", "car", "car", "car"], poses(5))}
    items = fit_items(replace(CONFIG, ks=(2,)), found, ["car"], print)
    assert [i.group for i in items] == ["car"]
    assert np.array_equal(items[0].targets, poses(5)[[0, 2, 3, 4]])
    shared = fit_items(replace(CONFIG, ks=(2,), per_class=False), found, [SHARED], print)
    assert len(shared[0].targets) == 5 and shared[0].seed != items[0].seed


def test_groups_are_ordered_and_seeded_by_the_files_own_class_list():
    """A data set's list (crops.h5 / jitter.h5 of ObjectNet3D) orders and numbers the groups: the
    seed of a class is its position there, the shared dictionary's the length of the list."""
    from posepipe.dictionary.fitting import class_list, group_seed
    from posepipe.dictionary.kmeans import _sub_seed

    own = ("can", "car", "cup", "mug")
    rendered = samples("rendered", ["cup", "car", "can", "cup"], poses(4))  # rendered.h5 names no list
    jitter = replace(samples("jitter", ["cup", "can"], poses(2)), dataset_classes=own)
    found = {"rendered": rendered, "jitter": jitter}
    assert class_list(found) == own
    assert group_names(CONFIG, found) == ["can", "car", "cup"]
    assert group_seed(0, "cup", own) == _sub_seed(0, 2) and group_seed(0, SHARED, own) == _sub_seed(0, 4)
    seeds = {i.group: i.seed for i in fit_items(replace(CONFIG, ks=(1,), reduce_k=True), found, ["can", "cup"], print)}
    assert seeds == {"can": _sub_seed(0, 0), "cup": _sub_seed(0, 2)}
    # Pascal3D+'s files: the 12, as always
    assert group_seed(0, "car") == _sub_seed(0, 5) and group_seed(0, SHARED) == _sub_seed(0, 12)
