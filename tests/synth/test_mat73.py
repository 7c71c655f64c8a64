"""posepipe.synth.mat73: MAT v7.3 files in MATLAB's layout (the real v7.3 record's), read back by
the records' h5py reader as the v5 file of the same variables is read by scipy."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from posepipe.pascal3d.matio import mat_bytes
from posepipe.pascal3d.records import load_mat
from posepipe.synth.mat73 import mat73_bytes
from posepipe.synth.records import EMPTY, struct, struct_array

PLAIN = {"record": {"filename": "n1.JPEG", "imgsize": np.array([64.0, 48.0, 3.0]), "segmented": False,
                    "objects": [{"class": "cup", "bbox": np.array([1.0, 2.0, 30.0, 40.0]), "viewpoint": None,
                                 "names": ("a", "bc")},
                                {"class": "car", "bbox": np.array([5.0, 6.0, 7.0, 8.0]),
                                 "viewpoint": {"azimuth_coarse": -30.0, "distance": 2.5}, "names": ("d",)}]}}


def _v5_variables():
    def cell(items):
        out = np.empty((1, len(items)), dtype=object)
        out[0, :] = list(items)
        return out

    objects = [{"class": "cup", "bbox": np.array([[1.0, 2.0, 30.0, 40.0]]), "viewpoint": EMPTY,
                "names": cell(("a", "bc"))},
               {"class": "car", "bbox": np.array([[5.0, 6.0, 7.0, 8.0]]),
                "viewpoint": struct({"azimuth_coarse": -30.0, "distance": 2.5}), "names": cell(("d",))}]
    return {"record": struct({"filename": "n1.JPEG", "imgsize": np.array([[64.0, 48.0, 3.0]]), "segmented": False,
                              "objects": struct_array(objects)})}


def _same(a, b):
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b) or set(a) == set(b), (a, b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), (a, b)
        for x, y in zip(a, b):
            _same(x, y)
    elif isinstance(a, str):
        assert a == b
    else:
        np.testing.assert_array_equal(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))


def test_v73_file_reads_back_as_the_v5_file_of_the_same_variables(tmp_path):
    (tmp_path / "a.mat").write_bytes(mat73_bytes(PLAIN))
    (tmp_path / "b.mat").write_bytes(mat_bytes(_v5_variables()))
    v73, v5 = load_mat(tmp_path / "a.mat"), load_mat(tmp_path / "b.mat")
    assert (v73.pop("__format__"), v5.pop("__format__")) == ("v7.3", "v5")
    _same(v73, v5)


def test_the_same_variables_give_the_same_bytes():
    assert mat73_bytes(PLAIN) == mat73_bytes(PLAIN)


def test_the_header_and_types_are_matlabs(tmp_path, real_records):
    path = tmp_path / "a.mat"
    path.write_bytes(mat73_bytes(PLAIN))
    head = path.read_bytes()[:128]
    real = (real_records / "left_000445.mat").read_bytes()[:128]
    assert head.startswith(b"MATLAB 7.3 MAT-file") and head[124:] == real[124:] == b"\x00\x02IM"
    with h5py.File(path, "r") as ours, h5py.File(real_records / "left_000445.mat", "r") as theirs:
        assert ours.userblock_size == theirs.userblock_size == 512
        for name, kind in (("record", "struct"), ("record/filename", "char"), ("record/imgsize", "double"),
                           ("record/segmented", "logical")):
            assert ours[name].attrs["MATLAB_class"] == theirs[name].attrs["MATLAB_class"] == kind.encode()
            if kind != "struct":
                assert ours[name].dtype == theirs[name].dtype
                assert dict(ours[name].attrs).get("MATLAB_int_decode") == dict(theirs[name].attrs).get(
                    "MATLAB_int_decode")
        assert ours["record/imgsize"].shape == theirs["record/imgsize"].shape == (3, 1)  # column-major
        def names(group):
            return ["".join(c.decode() for c in f) for f in group.attrs["MATLAB_fields"]]

        assert names(theirs["record"])[:2] == ["folder", "filename"]
        assert names(ours["record"]) == ["filename", "imgsize", "segmented", "objects"]
        assert ours["record/objects"].attrs["MATLAB_fields"].dtype == theirs["record"].attrs["MATLAB_fields"].dtype
        empty = theirs["record/objects/mask"]
        ours_empty = ours["#refs#"][ours["record/objects/viewpoint"][0, 0]]
        assert ours_empty.dtype == empty.dtype == np.uint64 and ours_empty.attrs["MATLAB_empty"] == 1


def test_struct_arrays_need_the_same_fields():
    with pytest.raises(ValueError, match="differ in fields"):
        mat73_bytes({"x": [{"a": 1.0}, {"b": 2.0}]})
