"""prepare-pascal3d on small releases written by the tests, and on the real records in ../shared."""

import shutil

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner
from posepipe.io.h5 import read_strings

from helpers.digests import file_digest
from helpers.pascal3d_release import obj, small_release, viewpoint, write_image, write_lists, write_record
from helpers.paths import PASCAL3D


def _objects(path):
    with h5py.File(path, "r") as fh:
        g = fh["objects"]
        return {k: (read_strings(g[k]) if h5py.check_string_dtype(g[k].dtype) else g[k][()]) for k in g}


def _row(objects, record, index):
    rows = [i for i, (r, k) in enumerate(zip(objects["record"], objects["index"])) if r == record and k == index]
    assert len(rows) == 1, (record, index, rows)
    return rows[0]


@pytest.fixture
def release(tmp_path):
    root = tmp_path / "release"
    small_release(root)
    return root


def _prepare(workdir, root, **values):
    return execute_stage("prepare-pascal3d", workdir, values={"root": str(root), **values})


def test_parsed_values_equal_what_was_written(tmp_path, release):
    result = _prepare(tmp_path / "work", release)
    o = _objects(result.output)
    assert len(o["class"]) == 7
    i = _row(o, "Annotations/car_imagenet/n1_1.mat", 0)  # single-object record
    assert o["image"][i] == "Images/car_imagenet/n1_1.JPEG" and o["class"][i] == "car"
    assert o["bbox"][i].tolist() == [11, 21, 60, 70] and o["cad_index"][i] == 2
    assert (o["azimuth"][i], o["elevation"][i], o["theta"][i], o["distance"][i]) == (30, 10, 5, 5)
    assert (o["focal"][i], o["viewport"][i], o["px"][i], o["py"][i]) == (1, 3000, 50, 40)
    assert o["has_viewpoint"][i] and not o["truncated"][i] and not o["occluded"][i]
    oracle = Rotation.from_euler("ZXZ", [-5, 90 + 10, -30], degrees=True).as_matrix()
    np.testing.assert_allclose(o["rotation"][i], oracle, atol=1e-12)

    j = _row(o, "Annotations/car_imagenet/n1_2.mat", 1)  # distance 0: coarse angles only
    assert o["coarse"][j] and not o["has_viewpoint"][j] and o["truncated"][j]
    assert (o["azimuth"][j], o["elevation"][j], o["theta"][j], o["distance"][j]) == (95, 15, 0, 0)
    assert o["box_outside"][j] and o["bbox"][j].tolist() == [-5, 10, 130, 95]
    assert o["bbox_clipped"][j].tolist() == [1, 10, 120, 90]
    assert o["width"][j] == 120 and o["height"][j] == 90  # grayscale image, kept

    k = _row(o, "Annotations/chair_imagenet/n2_1.mat", 0)  # empty viewpoint, missing fields, CMYK image
    assert not o["has_viewpoint"][k] and not o["coarse"][k] and np.isnan(o["azimuth"][k])
    assert np.all(np.isnan(o["rotation"][k])) and o["cad_index"][k] == 0 and not o["truncated"][k]
    assert (o["width"][k], o["height"][k]) == (64, 48)

    m = _row(o, "Annotations/car_pascal/2008_000002.mat", 0)  # imgsize 100x80 but the file is 90x70
    assert (o["width"][m], o["height"][m], o["record_width"][m], o["record_height"][m]) == (90, 70, 100, 80)
    assert o["difficult"][m]
    # the chair of car_pascal/2008_000001 is kept from chair_pascal only, the person not at all
    assert sorted(zip(o["record"], o["index"])).count(("Annotations/chair_pascal/2008_000001.mat", 1)) == 1
    assert "person" not in o["class"]
    assert "not one of the 12 classes" in result.summary and "coarse angles only" in result.summary


def test_has_keypoints_follows_the_records_anchors(tmp_path):
    """An ``anchors`` struct with keypoint fields (visible or not) is an object with keypoints;
    ``anchors = []`` or no ``anchors`` field is one without (the posecontrast test set needs it)."""
    root = tmp_path / "release"
    seen = {"location": np.array([[20.0, 30.0]]), "status": 1.0}
    hidden = {"location": np.zeros((0, 0)), "status": 2.0}
    write_record(root / "Annotations" / "car_pascal" / "2008_000001.mat", "2008_000001.jpg", [100, 80, 3],
                 [obj("car", [5, 5, 40, 30], viewpoint(10, 5, 0), anchors={"left_front_wheel": seen}),
                  obj("car", [45, 5, 90, 30], viewpoint(20, 5, 0), anchors={"left_back_wheel": hidden}),
                  obj("car", [5, 40, 40, 75], viewpoint(30, 5, 0), anchors=np.zeros((0, 0))),
                  obj("car", [45, 40, 90, 75], viewpoint(40, 5, 0))])
    write_image(root / "Images" / "car_pascal" / "2008_000001.jpg", 100, 80)
    write_lists(root, "car", pascal_flags={"val": {"2008_000001": 1}})
    o = _objects(_prepare(tmp_path / "work", root).output)
    assert o["has_keypoints"].tolist() == [True, True, False, False]


def test_split_counts_follow_the_paper_protocol(tmp_path, release):
    o = _objects(_prepare(tmp_path / "work", release).output)
    counts = {}
    for c, s in zip(o["class"], o["split"]):
        counts[(c, s)] = counts.get((c, s), 0) + 1
    # car: imagenet train n1_1 (1) + val n1_2 (2) -> train 3; pascal train 2008_000001 -> val; val 2008_000002 -> test
    assert counts == {("car", "train"): 3, ("car", "val"): 1, ("car", "test"): 1,
                      ("chair", "train"): 1, ("chair", "test"): 1}


def test_protocol_is_one_manifest_key(tmp_path, release):
    o = _objects(_prepare(tmp_path / "work", release, **{"splits.train": ["imagenet:train"],
                                                         "splits.test": ["imagenet:val"]}).output)
    car = [s for c, s, r in zip(o["class"], o["split"], o["record"]) if c == "car" and "imagenet" in r]
    assert sorted(car) == ["test", "test", "train"]


def test_cad_models_are_stored_zero_based(tmp_path, release):
    from posepipe.pascal3d.cad import load_cad_class

    out = _prepare(tmp_path / "work", release).output
    models = load_cad_class(release, "car")
    with h5py.File(out, "r") as fh:
        assert sorted(fh["cad/car"]) == ["1", "2"] and sorted(fh["cad/chair"]) == ["1"]
        for i, model in enumerate(models, 1):
            np.testing.assert_array_equal(fh[f"cad/car/{i}/vertices"][()], model.vertices)
            np.testing.assert_array_equal(fh[f"cad/car/{i}/faces"][()], model.faces)
        assert fh["cad/car/1/faces"][()].min() == 0
        assert fh.attrs["root"] == str(release.absolute())


def test_rerun_does_nothing_and_a_changed_record_reruns(tmp_path, release):
    work = tmp_path / "work"
    assert not _prepare(work, release).skipped
    assert _prepare(work, release).skipped
    write_record(release / "Annotations" / "car_imagenet" / "n1_1.mat", "n1_1.JPEG", [100, 80, 3],
                 [obj("car", [11, 21, 60, 70], viewpoint(31, 10, 5))])
    again = _prepare(work, release)
    assert not again.skipped and any("annotations" in r for r in again.reasons)


def test_same_bytes_for_one_and_two_jobs(tmp_path, release):
    a = _prepare(tmp_path / "a", release).output
    b = execute_stage("prepare-pascal3d", tmp_path / "b", values={"root": str(release)},
                      runner=Runner(jobs=2, show_progress=False)).output
    assert file_digest(a) == file_digest(b)


def test_unreadable_record_is_skipped_with_a_warning(tmp_path, release):
    bad = release / "Annotations" / "car_imagenet" / "n1_9.mat"
    bad.write_bytes(b"MATLAB 5.0 MAT-file, this is not one")
    (release / "Annotations" / "car_imagenet" / "n1_8.mat").write_bytes(b"")
    lines = []
    result = execute_stage("prepare-pascal3d", tmp_path / "work", values={"root": str(release)}, log=lines.append)
    assert len(_objects(result.output)["class"]) == 7
    assert any("n1_9.mat" in line and "warning" in line for line in lines)
    assert any("n1_8.mat" in line and "empty" in line for line in lines)
    assert "unreadable records" in result.summary


def test_strict_stops_at_the_first_bad_record_and_writes_nothing(tmp_path, release):
    (release / "Annotations" / "car_imagenet" / "n1_9.mat").write_bytes(b"garbage")
    work = tmp_path / "work"
    with pytest.raises(InputError, match="n1_9.mat") as info:
        _prepare(work, release, strict=True)
    assert info.value.exit_code == 2
    assert not (work / "annotations.h5").exists()
    assert not [p for p in work.iterdir() if p.name.startswith(".posepipe-tmp")]


def test_old_output_survives_a_failed_run(tmp_path, release):
    work = tmp_path / "work"
    out = _prepare(work, release).output
    before = out.read_bytes()
    (release / "Annotations" / "car_imagenet" / "n1_9.mat").write_bytes(b"garbage")
    with pytest.raises(InputError):
        _prepare(work, release, strict=True)
    assert out.read_bytes() == before


def test_missing_root_and_empty_release_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        _prepare(tmp_path / "work", tmp_path / "nowhere")
    (tmp_path / "empty" / "Annotations").mkdir(parents=True)
    with pytest.raises(InputError, match="no annotation files"):
        _prepare(tmp_path / "work", tmp_path / "empty")


def test_missing_image_leaves_its_objects_out(tmp_path, release):
    (release / "Images" / "car_imagenet" / "n1_1.JPEG").unlink()
    lines = []
    result = execute_stage("prepare-pascal3d", tmp_path / "work", values={"root": str(release)}, log=lines.append)
    assert len(_objects(result.output)["class"]) == 6
    assert "image missing" in result.summary and any("n1_1" in line for line in lines)


def test_bad_manifest_values_are_rejected(tmp_path, release):
    from posepipe.core.errors import ManifestError

    with pytest.raises(ManifestError):
        _prepare(tmp_path / "work", release, classes=["cars"])
    with pytest.raises(ManifestError, match="bad source"):
        _prepare(tmp_path / "work", release, **{"splits.test": ["voc:val"]})


def test_default_root_is_the_synth_folder(tmp_path):
    work = tmp_path / "work"
    small_release(work / "data" / "pascal3d")
    result = execute_stage("prepare-pascal3d", work)
    assert len(_objects(result.output)["class"]) == 7


# --------------------------------------------------------------------------- real files

def test_prepare_on_real_records_and_cad(tmp_path, real_records):
    root = tmp_path / "release"
    ann = root / "Annotations" / "car_pascal"
    ann.mkdir(parents=True)
    for name in ("left_000410", "left_000445"):
        shutil.copy(real_records / f"{name}.mat", ann / f"{name}.mat")
        write_image(root / "Images" / "car_pascal" / f"{name}.jpg", 748, 1531)
    (root / "CAD").symlink_to(PASCAL3D / "CAD")
    (root / "meshes").symlink_to(PASCAL3D / "meshes")  # car models live there
    write_lists(root, "car", pascal_flags={"train": {"left_000410": 1}, "val": {"left_000445": 1}})
    result = _prepare(tmp_path / "work", root)
    o = _objects(result.output)
    assert o["split"] == ["val", "test"] and o["has_viewpoint"].all()
    assert o["has_keypoints"].all()  # both real records carry an `anchors` struct
    assert o["box_outside"].tolist() == [True, True]  # the placeholder box [0 0 1 1]
    assert o["bbox_clipped"][0].tolist() == [1, 1, 1, 1]
    oracle = Rotation.from_euler("ZXZ", [10.112, 98, -197], degrees=True).as_matrix()
    np.testing.assert_allclose(o["rotation"][0], oracle, atol=1e-12)
    with h5py.File(result.output, "r") as fh:
        assert len(fh["cad/car"]) == 5 and "keypoints" in fh["cad/car/1"]
