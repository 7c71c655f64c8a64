"""posepipe.evaluation.test_sets: each named set's objects on a table written by hand, the
protocol checks, the folder names, and the documented real-release count against the real labels."""

from __future__ import annotations

import csv
import re
from collections import Counter

import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.evaluation import test_sets as T
from posepipe.pascal3d.layout import CLASSES

from helpers.paths import ROOT

PAPER = {"train": ["imagenet:train", "imagenet:val"], "val": ["pascal:train"], "test": ["pascal:val"]}
# one object a row: split, source, truncated, occluded, difficult, fine viewpoint, keypoints, elevation
ROWS = [
    ("test", "pascal", 0, 0, 0, 1, 1, 10.0),  # 0 easy, keypoints
    ("test", "pascal", 1, 0, 0, 1, 1, 10.0),  # 1 truncated
    ("test", "pascal", 0, 1, 0, 1, 1, 10.0),  # 2 occluded
    ("test", "pascal", 0, 0, 1, 1, 1, 10.0),  # 3 difficult
    ("test", "pascal", 0, 0, 0, 0, 1, 0.0),  # 4 coarse angles only
    ("test", "pascal", 0, 0, 0, 1, 0, 10.0),  # 5 easy, no keypoints
    ("test", "pascal", 0, 0, 0, 1, 1, 90.0),  # 6 easy, elevation 90
    ("val", "pascal", 0, 0, 0, 1, 1, 10.0),  # 7 VOC train
    ("train", "imagenet", 0, 0, 0, 1, 1, 10.0),  # 8 ImageNet (train or val: one split)
]
EXPECTED = {"voc12val-easy": [0, 5, 6], "voc12val-easy-with-difficult": [0, 3, 5, 6],
            "voc12val-all": [0, 1, 2, 3, 5, 6], "posecontrast": [0]}


def objects(rows=ROWS, protocol=PAPER, keypoints=True) -> dict:
    columns = list(zip(*rows))
    out = {"split": np.array(columns[0], dtype=object), "source": np.array(columns[1], dtype=object),
           "truncated": np.array(columns[2], bool), "occluded": np.array(columns[3], bool),
           "difficult": np.array(columns[4], bool), "has_viewpoint": np.array(columns[5], bool),
           "elevation": np.array(columns[7], float), "class": np.array(["car"] * len(rows), dtype=object),
           "protocol": protocol}
    if keypoints:
        out["has_keypoints"] = np.array(columns[6], bool)
    return out


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_named_set_selects_the_rows_written_by_hand(name):
    assert T.select(T.named(name), objects(), "test").tolist() == EXPECTED[name]


def test_imagenet_val_is_the_imagenet_objects_of_a_split_holding_that_list_alone():
    protocol = {"train": ["imagenet:train"], "val": ["pascal:train"], "test": ["imagenet:val"]}
    rows = ROWS + [("test", "imagenet", 0, 0, 0, 1, 0, 10.0), ("test", "imagenet", 0, 0, 1, 1, 0, 10.0)]
    assert T.select(T.named("imagenet-val"), objects(rows, protocol), "test").tolist() == [9]
    with pytest.raises(InputError, match="which split 'test' does not hold") as err:  # the paper's protocol
        T.select(T.named("imagenet-val"), objects(), "test")
    assert "the ImageNet val images are in split 'train'" in err.value.line()
    mixed = {"train": ["imagenet:train"], "test": ["imagenet:val", "imagenet:train"]}
    with pytest.raises(InputError, match="together with imagenet:train"):
        T.select(T.named("imagenet-val"), objects(rows, mixed), "test")


def test_what_a_selection_cannot_do_is_one_line():
    with pytest.raises(InputError, match="which split 'val' does not hold") as err:
        T.select(T.named("voc12val-easy"), objects(), "val")
    assert "evaluate --split test" in err.value.line() and "--test-set all-crops" in err.value.line()
    with pytest.raises(InputError, match="no attribute 'splits'"):
        T.select(T.named("voc12val-easy"), objects(protocol=None), "test")
    with pytest.raises(InputError, match="lack 'has_keypoints'"):
        T.select(T.named("posecontrast"), objects(keypoints=False), "test")
    with pytest.raises(InputError, match="unknown test set 'voc07'") as err:
        T.named("voc07")
    assert "voc12val-easy" in err.value.line()


def test_folder_names_keep_the_default_path_and_separate_the_others():
    assert T.folder_name("test", "voc12val-easy", "geodesic") == "test"
    assert T.folder_name("test", "posecontrast", "geodesic") == "test-posecontrast"
    assert T.folder_name("test", "voc12val-easy", "spectral-norm") == "test-spectral-norm"
    assert T.folder_name("val", "all-crops", "spectral-norm") == "val-all-crops-spectral-norm"


def test_the_record_counts_per_class_in_release_order():
    record = T.record(T.named("voc12val-easy"), ["car", "bus", "car", "aeroplane"])
    assert record["objects"] == 4 and list(record["per_class"].items()) == [("aeroplane", 1), ("bus", 1), ("car", 2)]
    assert T.count_line(record) == "test set voc12val-easy: 4 objects"


def test_the_documented_real_release_count_is_the_real_labels(shared_dir):
    """docs/evaluate.md states voc12val-easy's count on the real release per class; the real
    VOC 2012 val labels without truncated, occluded or difficult objects give the same."""
    path = shared_dir / "pascal3d" / "labels" / "pascal3d_valid_easy.csv"
    if not path.exists():
        pytest.skip("../shared/pascal3d/labels is absent")
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))[1:]
    counts = Counter(CLASSES[int(r[5])] for r in rows)  # objClass: the index in alphabetical class order
    docs = (ROOT / "docs" / "evaluate.md").read_text()
    stated = re.search(r"`voc12val-easy` has (\d+)\s+objects: (.+?)\. That", docs, re.S)
    assert stated, "docs/evaluate.md no longer states the count"
    items = re.sub(r"\s+", " ", stated.group(2)).split(", ")
    per_class = {c: int(n) for c, n in (item.rsplit(" ", 1) for item in items)}
    assert int(stated.group(1)) == len(rows) == sum(per_class.values()) == 2113
    assert per_class == dict(counts)
    from posepipe.report.tables import REAL_EASY_COUNT  # the count beside the report's published tables

    assert REAL_EASY_COUNT == len(rows)


def test_render_for_cnns_2108_objects_are_the_list_without_views_rounding_to_azimuth_and_elevation_0(shared_dir):
    """Render-for-CNN's reference accuracies (published_results.csv) are whole numbers of objects
    over the 2113-object list less its objects whose azimuth and elevation round to 0, which its
    preparation skips (docs/evaluate.md)."""
    from posepipe.report.tables import published_results

    path = shared_dir / "pascal3d" / "labels" / "pascal3d_valid_easy.csv"
    if not path.exists():
        pytest.skip("../shared/pascal3d/labels is absent")
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))[1:]
    kept = Counter(CLASSES[int(r[5])] for r in rows if (r[6], r[7]) != ("0", "0"))  # azimuth, elevation (rounded)
    assert sum(kept.values()) == 2108 and len(rows) - 2108 == 5
    acc = next(r for r in published_results() if r["method"].startswith("Su2015") and r["metric"] == "Acc_pi/6")
    for cls, short in zip(CLASSES, ("aero", "bike", "boat", "bottle", "bus", "car", "chair", "dtable", "mbike", "sofa",
                                    "train", "tv")):
        n = kept[cls]
        assert round(acc[short] * n) / n == pytest.approx(acc[short], abs=5e-7), cls


def test_pascal3ds_named_sets_are_refused_on_another_data_sets_annotations():
    other = objects() | {"dataset": {"dataset": "objectnet3d"}}
    with pytest.raises(InputError, match="test set voc12val-easy is one of Pascal3D\\+'s; annotations.h5 holds "
                                         "objectnet3d") as err:
        T.select(T.named("voc12val-easy"), other, "test")
    assert "all-crops" in err.value.hint


def test_the_record_counts_classes_outside_pascal3ds_in_order():
    assert T.record(T.named("all-crops"), ["cup", "can", "cup", "car"])["per_class"] == {"can": 1, "car": 1, "cup": 2}
