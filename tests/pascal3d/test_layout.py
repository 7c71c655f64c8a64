"""posepipe.pascal3d.layout's class list of a prepared file: the data set's own list where the
file names one (ObjectNet3D), Pascal3D+'s 12 where it names none."""

import json

import h5py
import pytest

from posepipe.core.errors import InputError
from posepipe.pascal3d.layout import (
    CLASSES,
    carried_attrs,
    check_classes,
    class_order,
    common_dataset_classes,
    dataset_classes,
    dataset_name,
    short_name,
)

OBJECTNET3D = ("aeroplane", "ashtray", "backpack", "can", "car", "cup", "zz_last")


def test_a_file_without_a_list_holds_pascal3ds_12(tmp_path):
    with h5py.File(tmp_path / "a.h5", "w") as fh:
        assert dataset_classes(fh.attrs) == CLASSES and dataset_name(fh.attrs) == "pascal3d"
        assert carried_attrs(fh.attrs) == {}


def test_a_file_names_its_own_list_and_data_set(tmp_path):
    with h5py.File(tmp_path / "a.h5", "w") as fh:
        fh.attrs["dataset_classes"] = json.dumps(list(OBJECTNET3D))
        fh.attrs["dataset"] = "objectnet3d"
        assert dataset_classes(fh.attrs) == OBJECTNET3D and dataset_name(fh.attrs) == "objectnet3d"
        assert carried_attrs(fh.attrs) == {"dataset": "objectnet3d", "dataset_classes": json.dumps(list(OBJECTNET3D))}


def test_class_order_follows_the_list_then_the_alphabet():
    assert class_order(["cup", "can", "zz_last", "can"], OBJECTNET3D) == ["can", "cup", "zz_last"]
    assert class_order(["mug", "can", "apple"], ("can",)) == ["can", "apple", "mug"]  # outside the list: after it
    # Pascal3D+'s order is the alphabet's, so ordering without a list keeps it
    assert class_order(reversed(CLASSES)) == list(CLASSES)
    assert class_order(["tvmonitor", "car", "aeroplane"]) == ["aeroplane", "car", "tvmonitor"]


def test_the_work_directorys_list_is_the_real_datas():
    assert common_dataset_classes([CLASSES, OBJECTNET3D, CLASSES]) == OBJECTNET3D  # rendered.h5 names none
    assert common_dataset_classes([CLASSES, CLASSES]) == CLASSES
    assert common_dataset_classes([]) == CLASSES


def test_short_names_fall_back_to_the_class_name():
    assert short_name("diningtable") == "dtable" and short_name("washing_machine") == "washing_machine"


def test_check_classes_names_the_file_and_suggests(tmp_path):
    assert check_classes(["cup"], OBJECTNET3D) == ["cup"]
    with pytest.raises(InputError, match=r"unknown class 'cupp'") as err:
        check_classes(["cupp"], OBJECTNET3D, tmp_path / "annotations.h5")
    assert "cup" in err.value.line() and "annotations.h5" in err.value.line() and "\n" not in err.value.line()
