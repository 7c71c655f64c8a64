"""posepipe.objectnet3d.records: the toolbox's reading of viewpoints (fine or _coarse fields,
azimuth in [0, 360), empty viewpoint, distance 0, the tool's defaults), the same from a v5 and a
v7.3 file of one record, and the real v5 / v7.3 pair of ../shared."""

from __future__ import annotations

import math

import numpy as np
import pytest

from posepipe.objectnet3d.records import normalise_azimuth, read_objectnet3d_record
from posepipe.pascal3d.records import read_record
from posepipe.synth.objectnet3d import record_bytes, record_value


def _object(cls, viewpoint, shapenet=None, cad=1.0):
    return {"class": cls, "bbox": np.array([11.0, 21.0, 60.0, 70.0]), "truncated": 0.0, "occluded": 1.0,
            "difficult": False, "viewpoint": viewpoint, "cad_index": cad, "shapenet": shapenet}


TOOL = {"azimuth_coarse": -30.0, "elevation_coarse": 12.0, "theta": 4.0, "distance": 3.0, "px": 40.0, "py": 45.0,
        "focal": 1.0, "viewport": None}  # as annotate_pose.m writes it, viewport left empty
FINE = {"azimuth_coarse": 195.0, "elevation_coarse": 10.0, "azimuth": 190.0, "elevation": 8.0, "distance": 5.0,
        "focal": 1.0, "px": 30.0, "py": 35.0, "theta": -3.0, "viewport": 2000.0}
ZERO = dict(FINE, distance=0.0)
MIXED = {"azimuth": 100.0, "elevation_coarse": 20.0, "azimuth_coarse": 0.0, "theta": 0.0, "distance": 2.0,
         "focal": 1.0, "px": 30.0, "py": 35.0, "viewport": 2000.0}
SHAPENET = [{"synset": "03797390", "selected": ("1a2b", "3c4d")}]
OBJECTS = [_object("cup", TOOL, SHAPENET), _object("car", FINE), _object("cup", None, cad=None),
           _object("chair", ZERO), _object("can", MIXED)]


@pytest.fixture(params=["v5", "v7.3"])
def record(request, tmp_path):
    path = tmp_path / "n1_1.mat"
    path.write_bytes(record_bytes(record_value("n1_1.JPEG", 120, 90, OBJECTS), v73=request.param == "v7.3"))
    rec = read_objectnet3d_record(path)
    assert rec.format == request.param
    return rec


def test_objects_of_several_classes_in_record_order(record):
    assert [o.base.cls for o in record.objects] == ["cup", "car", "cup", "chair", "can"]
    assert record.imgsize == (120, 90) and record.filename == "n1_1.JPEG"
    assert record.objects[0].base.occluded and record.objects[0].base.bbox.tolist() == [11, 21, 60, 70]


def test_the_tools_coarse_fields_are_the_viewpoint_with_azimuth_in_0_360(record):
    o = record.objects[0]
    assert o.viewpoint_source == "coarse" and o.viewpoint_annotated and o.has_viewpoint and not o.coarse
    assert (o.azimuth, o.elevation, o.theta, o.distance) == (330.0, 12.0, 4.0, 3.0)
    assert o.azimuth_wrapped and o.azimuth_coarse == 330.0


def test_an_empty_viewport_is_the_tools_2000(record):
    o = record.objects[0]
    assert o.viewport == 2000.0 and o.defaults == ["viewport"]
    assert record.objects[1].defaults == []


def test_fine_fields_win_over_coarse_ones(record):
    o = record.objects[1]
    assert o.viewpoint_source == "fine" and (o.azimuth, o.elevation, o.theta) == (190.0, 8.0, -3.0)
    assert o.azimuth_coarse == 195.0 and not o.azimuth_wrapped
    m = record.objects[4]
    assert m.viewpoint_source == "mixed" and (m.azimuth, m.elevation) == (100.0, 20.0)


def test_an_empty_viewpoint_is_no_viewpoint(record):
    o = record.objects[2]
    assert not o.viewpoint_annotated and not o.has_viewpoint and o.viewpoint_source == ""
    assert math.isnan(o.azimuth) and o.base.cad_index == 0


def test_distance_0_keeps_the_angles_without_a_3d_annotation(record):
    o = record.objects[3]
    assert o.viewpoint_annotated and not o.has_viewpoint and o.coarse
    assert (o.azimuth, o.elevation, o.distance) == (190.0, 8.0, 0.0)


def test_the_shapenet_field(record):
    assert (record.objects[0].shapenet_synset, record.objects[0].shapenet_models) == ("03797390", "1a2b;3c4d")
    assert record.objects[1].shapenet_synset == ""


def test_v5_and_v73_of_one_record_read_the_same(tmp_path):
    values = record_value("n1_1.JPEG", 120, 90, OBJECTS)
    (tmp_path / "a.mat").write_bytes(record_bytes(values, v73=False))
    (tmp_path / "b.mat").write_bytes(record_bytes(values, v73=True))
    a, b = read_objectnet3d_record(tmp_path / "a.mat"), read_objectnet3d_record(tmp_path / "b.mat")
    for x, y in zip(a.objects, b.objects, strict=True):
        fx, fy = dict(vars(x)), dict(vars(y))
        bx, by = fx.pop("base"), fy.pop("base")
        assert {k: str(v) for k, v in fx.items()} == {k: str(v) for k, v in fy.items()}
        assert str(vars(bx)) == str(vars(by))


@pytest.mark.parametrize(("stored", "normalised"), [(-30.0, 330.0), (180.0, 180.0), (-180.0, 180.0), (360.0, 0.0),
                                                    (-0.0, 0.0), (-1e-14, 0.0), (725.0, 5.0), (12.5, 12.5)])
def test_normalise_azimuth(stored, normalised):
    out = normalise_azimuth(stored)
    assert out == normalised and 0.0 <= out < 360.0 and math.copysign(1.0, out) == 1.0


def test_the_real_v5_and_v73_pair_read_as_the_pascal3d_parser_reads_them(real_records):
    for name, fmt in (("left_000410.mat", "v5"), ("left_000445.mat", "v7.3")):
        ours, theirs = read_objectnet3d_record(real_records / name), read_record(real_records / name)
        assert ours.format == theirs.format == fmt
        o, t = ours.objects[0], theirs.objects[0]
        assert o.viewpoint_source == "fine" and o.has_viewpoint == t.has_viewpoint is True
        assert (o.azimuth, o.elevation, o.theta, o.distance) == (t.azimuth, t.elevation, t.theta, t.distance)
        assert (o.viewport, o.px, o.py, o.focal) == (t.viewport, t.px, t.py, t.focal) and o.defaults == []
        assert o.base.cad_index == t.cad_index == 2 and o.base.cls == "car"
