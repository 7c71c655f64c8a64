"""posepipe.objectnet3d.splits: train less a validation share drawn per image, val.txt as test,
an image in both lists in test."""

from __future__ import annotations

import pytest

from posepipe.core.errors import InputError
from posepipe.objectnet3d.splits import SplitRule, build_global_splits, in_validation_share


def _lists(root, train, val, test=()):
    (root / "Image_sets").mkdir(parents=True)
    for name, ids in (("train", train), ("val", val), ("test", test)):
        (root / "Image_sets" / f"{name}.txt").write_text("".join(f"{i}\n" for i in ids))


def test_train_less_the_share_val_as_test_and_test_in_no_split(tmp_path):
    train = [f"n1_{i}" for i in range(400)]
    _lists(tmp_path, train, ["v1", "v2"], ["t1"])
    table = build_global_splits(tmp_path, SplitRule(validation_share=0.25, validation_seed=3))
    assert table.split_of("any", "imagenet", "v1") == "test" and table.split_of("cup", "x", "t1") == ""
    val = [i for i in train if table.by_id[i] == "val"]
    assert 70 <= len(val) <= 130  # a quarter of 400, drawn
    assert all(table.by_id[i] == "train" for i in train if i not in val)
    assert val == [i for i in train if in_validation_share(i, 0.25, 3)]
    again = build_global_splits(tmp_path, SplitRule(validation_share=0.25, validation_seed=4))
    assert [i for i in train if again.by_id[i] == "val"] != val  # another seed, another share


def test_the_draw_is_per_image_and_stable():
    assert all(in_validation_share(f"n{i}", 1.0, 0) for i in range(20))
    assert not any(in_validation_share(f"n{i}", 0.0, 0) for i in range(20))
    assert [in_validation_share(f"n{i}", 0.5, 0) for i in range(50)] == [
        in_validation_share(f"n{i}", 0.5, 0) for i in range(50)]


def test_an_image_in_both_lists_is_in_test(tmp_path):
    _lists(tmp_path, ["a", "b"], ["b"])
    table = build_global_splits(tmp_path, SplitRule(validation_share=0.0))
    assert table.by_id == {"b": "test", "a": "train"} and table.conflicts == 1


def test_a_missing_list_is_one_line(tmp_path):
    (tmp_path / "Image_sets").mkdir()
    (tmp_path / "Image_sets" / "train.txt").write_text("a\n")
    with pytest.raises(InputError, match="list not found"):
        build_global_splits(tmp_path, SplitRule())
