"""synth-objectnet3d: the exact ObjectNet3D layout, several classes an image, v5 and v7.3 records,
the angle quirks, the same bytes from the same seed."""

from __future__ import annotations

import h5py
import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.objectnet3d.layout import read_classes, read_id_list
from posepipe.objectnet3d.records import read_objectnet3d_record

from helpers.digests import output_digests

SMALL = {"images": 8, "image_min": 96, "image_max": 128, "models_per_class": 2, "seed": 1}


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    work = tmp_path_factory.mktemp("work")
    return execute_stage("synth-objectnet3d", work, values=SMALL).output


def test_the_layout_is_objectnet3ds(release):
    assert read_classes(release) == ("bottle", "can", "car", "chair", "cup")
    ids = [p.stem for p in sorted((release / "Annotations").glob("*.mat"))]
    assert len(ids) == 8 and sorted(p.stem for p in (release / "Images").glob("*.JPEG")) == ids
    listed = [i for s in ("train", "val", "test") for i in read_id_list(release / "Image_sets" / f"{s}.txt")]
    assert sorted(listed) == ids  # every image in exactly one global list
    for cls in read_classes(release):
        assert (release / "CAD" / "mat" / f"{cls}.mat").is_file()
        assert {"01.off", "02.off"} <= {p.name for p in (release / "CAD" / "off" / cls).glob("*.off")}
    assert any(p.stem.startswith("01_") for p in (release / "CAD" / "off" / "car").glob("*.off"))  # keypoints


def test_records_are_v5_and_v73_with_several_classes_and_the_quirks(release):
    records = [read_objectnet3d_record(p) for p in sorted((release / "Annotations").glob("*.mat"))]
    assert {r.format for r in records} == {"v5", "v7.3"}
    assert any(h5py.is_hdf5(p) for p in (release / "CAD" / "mat").glob("*.mat"))
    assert any(len({o.base.cls for o in r.objects}) > 1 for r in records)
    objects = [o for r in records for o in r.objects]
    sources = {o.viewpoint_source for o in objects}
    assert {"fine", "coarse", ""} <= sources
    assert any(o.azimuth_wrapped for o in objects) and any("viewport" in o.defaults for o in objects)
    assert any(o.viewpoint_annotated and not o.has_viewpoint for o in objects)  # distance 0
    assert any(o.shapenet_synset for o in objects)


def test_the_same_seed_writes_the_same_bytes(tmp_path, release):
    again = execute_stage("synth-objectnet3d", tmp_path, values=SMALL).output
    ours, theirs = output_digests(again), output_digests(release)
    assert {k: v for k, v in ours.items() if k != "posepipe-stage.json"} == {
        k: v for k, v in theirs.items() if k != "posepipe-stage.json"}


def test_a_class_it_cannot_draw_is_one_line(tmp_path):
    with pytest.raises(InputError) as error:
        execute_stage("synth-objectnet3d", tmp_path, values={**SMALL, "classes": ["cupp"]})
    assert "cannot draw class 'cupp' (did you mean 'cup'?)" in error.value.line()
