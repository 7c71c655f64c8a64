"""prepare-objectnet3d on small synthetic releases: the annotations.h5 contract of prepare-pascal3d,
ObjectNet3D's viewpoint rules, its global splits, v5 and v7.3 records giving the same file, and
unreadable files reported in one line each or fatal with strict."""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.geometry.so3 import viewpoint_to_rotmat
from posepipe.io.contracts import CONTRACTS
from posepipe.io.h5 import read_strings
from posepipe.objectnet3d.layout import read_id_list
from posepipe.objectnet3d.records import read_objectnet3d_record

SMALL = {"images": 8, "image_min": 96, "image_max": 128, "models_per_class": 2, "seed": 1}


def _objects(path):
    with h5py.File(path, "r") as fh:
        g = fh["objects"]
        return {k: (read_strings(g[k]) if h5py.check_string_dtype(g[k].dtype) else g[k][()]) for k in g}


def _synth(work, **values):
    return execute_stage("synth-objectnet3d", work, values={**SMALL, **values}).output


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    work = tmp_path_factory.mktemp("work")
    release = _synth(work)
    return release, execute_stage("prepare-objectnet3d", work, values={"validation_share": 0.5}).output


def test_the_file_has_the_annotations_contract_and_says_its_data_set(prepared):
    release, path = prepared
    with h5py.File(path, "r") as fh:
        for name in CONTRACTS["annotations"].datasets:
            assert name.rstrip("/") in fh, name
        assert fh.attrs["dataset"] == "objectnet3d" and fh.attrs["root"] == "data/objectnet3d"
        assert json.loads(fh.attrs["dataset_classes"]) == ["bottle", "can", "car", "chair", "cup"]
        classes = json.loads(fh.attrs["classes"])
        assert set(classes) == set(read_strings(fh["objects/class"]))
        assert sorted(fh["cad"]) == sorted(classes) and sorted(fh["cad/cup"]) == ["1", "2"]
        assert "keypoints" in fh["cad/car/1"] and len(fh["cad/car/1/keypoints"]) > 0


def test_every_object_of_every_record_with_the_toolboxs_viewpoint(prepared):
    release, path = prepared
    o = _objects(path)
    records = {p.name: read_objectnet3d_record(p) for p in (release / "Annotations").glob("*.mat")}
    assert len(o["class"]) == sum(len(r.objects) for r in records.values())
    az = o["azimuth"][o["viewpoint_annotated"]]
    assert np.all((az >= 0) & (az < 360))
    for i in range(len(o["class"])):
        obj = records[o["record"][i].split("/")[-1]].objects[o["index"][i]]
        assert o["class"][i] == obj.base.cls and o["image"][i] == f"Images/{o['record'][i][12:-4]}.JPEG"
        assert o["viewpoint_source"][i] == obj.viewpoint_source
        assert bool(o["has_viewpoint"][i]) == obj.has_viewpoint and bool(o["coarse"][i]) == obj.coarse
        if obj.viewpoint_annotated:
            assert o["azimuth"][i] == obj.azimuth and o["viewport"][i] == obj.viewport
            want = viewpoint_to_rotmat(obj.azimuth, obj.elevation, obj.theta, "camera")
            np.testing.assert_allclose(o["rotation"][i], want, atol=1e-12)
        else:
            assert math.isnan(o["azimuth"][i]) and np.all(np.isnan(o["rotation"][i]))
    assert {"fine", "coarse", ""} <= set(o["viewpoint_source"])
    assert 2000.0 in o["viewport"] and not o["has_viewpoint"].all() and o["has_viewpoint"].any()


def test_splits_come_from_the_global_lists(prepared):
    release, path = prepared
    o = _objects(path)
    lists = {s: set(read_id_list(release / "Image_sets" / f"{s}.txt")) for s in ("train", "val", "test")}
    for image, split in zip(o["image"], o["split"]):
        image_id = image[len("Images/"):-len(".JPEG")]
        if image_id in lists["val"]:
            assert split == "test"
        elif image_id in lists["train"]:
            assert split in ("train", "val")
        else:
            assert image_id in lists["test"] and split == ""
    assert {"train", "val", "test"} <= set(o["split"])


def test_v5_and_v73_records_give_the_same_file(tmp_path):
    files = []
    for fraction in (0.0, 1.0):
        work = tmp_path / str(fraction)
        release = _synth(work, v73_fraction=fraction)
        formats = {read_objectnet3d_record(p).format for p in (release / "Annotations").glob("*.mat")}
        assert formats == ({"v5"} if fraction == 0 else {"v7.3"})
        files.append(_objects(execute_stage("prepare-objectnet3d", work).output))
    a, b = files
    assert sorted(a) == sorted(b)
    for name in a:
        np.testing.assert_array_equal(np.asarray(a[name]), np.asarray(b[name]), err_msg=name)


def test_unreadable_records_are_one_line_each_or_fatal_with_strict(tmp_path):
    release = _synth(tmp_path)
    (release / "Annotations" / "broken.mat").write_bytes(b"not a MAT file at all")
    (release / "Annotations" / "empty.mat").write_bytes(b"")
    lines = []
    result = execute_stage("prepare-objectnet3d", tmp_path, log=lines.append)
    warnings = [line for line in lines if line.startswith("warning: skipped")]
    assert len(warnings) == 2 and any("broken.mat" in w for w in warnings) and any("empty.mat" in w for w in warnings)
    assert all("\n" not in w for w in warnings)
    with h5py.File(result.output, "r") as fh:
        assert fh.attrs["skipped_records"] == 2
    with pytest.raises(InputError) as error:
        execute_stage("prepare-objectnet3d", tmp_path, values={"strict": True}, force=True)
    assert "broken.mat" in error.value.line() and "\n" not in error.value.line()


def test_classes_are_chosen_from_classes_txt(tmp_path):
    _synth(tmp_path)
    out = execute_stage("prepare-objectnet3d", tmp_path, values={"classes": ["cup", "car"]}).output
    assert set(_objects(out)["class"]) <= {"cup", "car"}
    with pytest.raises(InputError) as error:
        execute_stage("prepare-objectnet3d", tmp_path, values={"classes": ["cupp"]}, force=True)
    assert "did you mean 'cup'" in error.value.line()
