"""The jitter stage through the executor: outputs, lazy = materialised, validation, preview, bad input."""

import json
import pickle

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from posepipe.core.errors import InputError, ManifestError
from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner
from posepipe.geometry import so3 as geometry
from posepipe.jitter.dataset import JitterSource, read_sample_patches, warp_patch
from posepipe.testing.jitter_fixture import FixtureObject, car_mesh, plate_mesh, write_fixture

from helpers.digests import file_digest
from helpers.handover import note_flushes, note_handed

ONE = Runner(jobs=1, show_progress=False)
OBJECTS = [FixtureObject(azimuth=30.0, elevation=10.0, theta=0.0),
           FixtureObject(azimuth=200.0, elevation=20.0, theta=5.0, px=150.0, py=130.0),
           FixtureObject(azimuth=80.0, elevation=5.0, split="val")]
SMALL = {"size": 64}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    work = tmp_path_factory.mktemp("jitter")
    write_fixture(work, OBJECTS, crop_size=64)
    return work


@pytest.fixture(scope="module")
def materialised(work):
    result = execute_stage("jitter", work, {**SMALL, "materialize": True}, runner=ONE)
    return result


def _read(path):
    """Every dataset of a jitter.h5, plus ``samples``: each sample's pixels when materialised."""
    with h5py.File(path, "r") as fh:
        data = {k: fh[k][()] for k in fh if k != "_posepipe"}, dict(fh.attrs)
    if "patches" in data[0]:
        data[0]["samples"] = read_sample_patches(path)
    return data


def test_smoke_columns_and_counts(work, materialised):
    data, attrs = _read(materialised.output)
    assert materialised.output.name == "jitter.h5"
    n = 2 * 90  # the two training crops, 45 grid poses each, flipped
    assert data["homography"].shape == (n, 3, 3) and data["samples"].shape == (n, 64, 64, 3)
    assert data["object"].tolist() == [0] * 90 + [1] * 90 and data["crop"].tolist() == [0] * 90 + [1] * 90
    assert data["flip"].tolist() == [False, True] * 90
    # one stored image a flip pair: the flipped sample is its pair's image mirrored
    assert data["patches"].shape == (n // 2, 64, 64, 3)
    assert data["patch"].tolist() == [k // 2 for k in range(n)]
    assert data["patch_mirrored"].tolist() == [False, True] * 90
    assert attrs["size"] == 64 and attrs["samples"] == n and attrs["objects"] == 2 and attrs["materialized"]
    assert attrs["grid_theta"].tolist() == [-4, -2, 0, 2, 4]
    assert json.loads(attrs["skipped"]) == {r: 0 for r in json.loads(attrs["skipped"])}
    for name in ("rotation", "rotation_paper"):
        assert data[name].shape == (n, 3, 3)
    assert {c.decode() for c in data["class"]} == {"car"} and {s.decode() for s in data["split"]} == {"train"}
    assert "90 an object" in materialised.summary


def test_targets_of_shifts_and_flips(work, materialised):
    data, _ = _read(materialised.output)
    for k in range(0, 180, 7):
        o = OBJECTS[data["object"][k]]
        d_az, d_el, d_ct = data["offset"][k]
        az, el, th = o.azimuth + d_az, o.elevation + d_el, o.theta + d_ct
        if data["flip"][k]:
            az, el, th = geometry.flip_viewpoint(az, el, th)
        assert data["azimuth"][k] == pytest.approx(np.mod(az, 360.0))
        assert data["elevation"][k] == pytest.approx(el) and data["theta"][k] == pytest.approx(th)
        rotation = geometry.viewpoint_to_rotmat(az, el, th)
        assert np.allclose(data["rotation"][k], rotation, atol=1e-12)
        assert np.allclose(data["rotation_paper"][k], geometry.viewpoint_to_rotmat(az, el, th, "paper"), atol=1e-12)
        assert np.allclose(data["quat"][k], geometry.rotmat_to_quat(rotation), atol=1e-12)
        if data["flip"][k]:
            assert np.allclose(data["rotation"][k], geometry.flip_rotmat(data["rotation"][k - 1]), atol=1e-12)


def test_unjittered_patch_is_the_crop_and_flip_mirrors_it(work, materialised):
    data, _ = _read(materialised.output)
    with h5py.File(work / "crops.h5", "r") as fh:
        crop = fh["images"][0]
        crop_h = fh["homography"][0]
    zero = int(np.flatnonzero((np.abs(data["offset"]).sum(1) == 0) & ~data["flip"] & (data["crop"] == 0))[0])
    assert np.allclose(data["homography"][zero], crop_h)
    assert np.array_equal(data["samples"][zero], crop)
    # bilinear taps of a mirrored grid are the mirrored taps: the flip is an exact mirror
    assert np.array_equal(data["samples"][zero + 1], crop[:, ::-1])


def test_lazy_equals_materialised_pixels(work, materialised, tmp_path, monkeypatch):
    stored = _read(materialised.output)[0]["samples"]
    lazy = execute_stage("jitter", work, SMALL, runner=ONE)
    assert not lazy.skipped
    with h5py.File(lazy.output, "r") as fh:
        assert "patches" not in fh and fh["homography"].shape == (180, 3, 3)
    with pytest.raises(InputError, match="no stored patches"):
        read_sample_patches(lazy.output)
    source = JitterSource(lazy.output, work / "annotations.h5")
    assert len(source) == 180 and not source.stored
    for i in (0, 1, 44, 91, 179):
        patch, row = source[i]
        assert np.array_equal(patch, stored[i])
        assert row["index"] == i and row["class"] == "car" and isinstance(row["flip"], bool)
    # patch(i) alone (as the training datasets call it) reads the sample's columns itself: the same
    # pixels, here and in a copy sent to another process
    copy = pickle.loads(pickle.dumps(source))
    for i in (0, 1, 44, 91, 179):
        assert np.array_equal(source.patch(i), stored[i]) and np.array_equal(copy.patch(i), stored[i])
    copy.close()
    # a flipped patch (the mirror of its unflipped warp) is the single warp by its stored homography
    image = cv2.cvtColor(cv2.imread(str(work / "dataset" / "Images" / "car_pascal" / "002000.png")), cv2.COLOR_BGR2RGB)
    with h5py.File(lazy.output, "r") as fh:
        homographies, flips = fh["homography"][()], fh["flip"][()]
    for i in np.flatnonzero(flips[:90])[:10]:
        assert np.array_equal(warp_patch(image, homographies[i], 64), stored[i])
        assert np.array_equal(stored[i], stored[i - 1][:, ::-1])
    # a DataLoader worker's read of a sample (the datasets call patch(i) alone) takes the
    # homography, object and flip from memory, not from the file a row at a time
    read = []
    getitem = h5py.Dataset.__getitem__
    monkeypatch.setattr(h5py.Dataset, "__getitem__", lambda ds, key: (read.append(ds.name), getitem(ds, key))[1])
    for i in (0, 1, 44, 91, 179):
        assert np.array_equal(source.patch(i), stored[i])
    assert read == []
    monkeypatch.undo()
    source.close()
    # put the materialised file back for the tests that follow
    execute_stage("jitter", work, {**SMALL, "materialize": True}, runner=ONE)


def test_rerun_does_nothing(work, materialised):
    again = execute_stage("jitter", work, {**SMALL, "materialize": True}, runner=ONE)
    assert again.skipped


def test_same_bytes_for_jobs_1_and_2(tmp_path):
    write_fixture(tmp_path, OBJECTS[:2], crop_size=32)
    values = {"size": 32, "materialize": True, "grid.azimuth": [0.0, 1.0], "grid.theta": [0.0]}
    execute_stage("jitter", tmp_path, values, runner=ONE)
    first = (tmp_path / "jitter.h5").read_bytes()
    execute_stage("jitter", tmp_path, values, force=True, runner=Runner(jobs=2, show_progress=False))
    assert (tmp_path / "jitter.h5").read_bytes() == first


def test_materialised_patches_from_worker_processes_come_in_shard_files(tmp_path, monkeypatch):
    """Materialised with worker processes, no patch comes back through the pool's pipes: each
    object's patches are written by its worker into a shard file that the writer stores and
    removes (one process: in the result). Both files are the same, byte for byte, and the disk is
    handed the output while it is written; lazy, nothing is handed over."""
    from posepipe.io import handover
    from posepipe.jitter import writer

    write_fixture(tmp_path, OBJECTS[:2], crop_size=32)
    taken, flushed = note_handed(monkeypatch), note_flushes(monkeypatch, writer)
    values = {"size": 32, "materialize": True, "grid.azimuth": [0.0, 1.0], "grid.theta": [0.0]}
    first = file_digest(execute_stage("jitter", tmp_path, values, runner=ONE).output)
    assert len(taken) == 2 and all(h.chunks and not h.path for h in taken)
    assert flushed and all(name.startswith(".posepipe-tmp-jitter.h5") for name in flushed)
    taken.clear()
    again = execute_stage("jitter", tmp_path, values, force=True, runner=Runner(jobs=2, show_progress=False))
    assert len(taken) == 2 and all(h.path.endswith(".chunks") and not h.chunks for h in taken)
    assert file_digest(again.output) == first
    assert not [p for p in tmp_path.iterdir() if handover.SUFFIX in p.name]
    taken.clear(), flushed.clear()
    execute_stage("jitter", tmp_path, {k: v for k, v in values.items() if k != "materialize"}, force=True,
                  runner=Runner(jobs=2, show_progress=False))
    assert not taken and not flushed


def test_patches_and_samples_are_made_by_worker_processes(tmp_path, monkeypatch):
    write_fixture(tmp_path, OBJECTS[:2], crop_size=32)
    seen = []
    map_of = Runner.map

    def spying_map(self, fn, items, **kwargs):
        seen.append((getattr(fn, "__name__", ""), self.backend))
        return map_of(self, fn, items, **kwargs)

    monkeypatch.setattr(Runner, "map", spying_map)
    values = {"size": 32, "grid.azimuth": [0.0, 1.0], "grid.theta": [0.0]}
    two = Runner(jobs=2, show_progress=False)
    execute_stage("jitter", tmp_path, {**values, "materialize": True}, runner=two)
    assert ("jitter_item", "loky") in seen and ("jitter_item", "threading") not in seen
    seen.clear()
    execute_stage("jitter", tmp_path, values, force=True, runner=two)
    assert ("jitter_item", "loky") in seen  # the samples alone are Python: processes


def test_validation_is_exact_on_a_planar_object(tmp_path):
    objects = [FixtureObject(azimuth=15.0, elevation=8.0, theta=3.0, distance=8.0)]
    write_fixture(tmp_path, objects, meshes={("car", 1): plate_mesh()}, crop_size=48)
    result = execute_stage("jitter", tmp_path, {"size": 48, "validate": True, "grid.theta": [0.0, 4.0]}, runner=ONE)
    _, attrs = _read(result.output)
    assert attrs["validation_samples"] == 18
    assert attrs["validation_keypoint_p95_px"] < 1e-6
    assert attrs["validation_iou_p5"] > 0.999
    table = json.loads(attrs["validation"])
    assert set(table["by_offset"]) >= {"az+1 el-1 ct+4", "az+0 el+0 ct+0"} and "car" in table["by_class"]
    assert "validation at 48 px" in result.summary


def test_validation_figures_on_a_solid_object(work):
    result = execute_stage("jitter", work, {**SMALL, "validate": True, "validation.objects": 1}, runner=ONE)
    _, attrs = _read(result.output)
    assert attrs["validation_samples"] == 45
    # 64 px patches of a box-shaped car: the homography is off by a fraction of a pixel
    assert 0.0 < attrs["validation_keypoint_median_px"] < 1.0 and attrs["validation_iou_median"] > 0.95
    execute_stage("jitter", work, {**SMALL, "materialize": True}, runner=ONE)


def test_preview_writes_a_png_grid(work):
    from posepipe.core.manifest import effective_manifest
    from posepipe.stages import jitter

    path = jitter.preview("1", effective_manifest(jitter.STAGE, SMALL), work, log=lambda line: None)
    image = cv2.imread(str(path))
    assert path.name == "jitter-object1.png" and image.shape[0] > 9 * 64 and image.shape[1] > 11 * 64
    with pytest.raises(InputError, match="no crop of object 7"):
        jitter.preview("7", effective_manifest(jitter.STAGE), work)
    with pytest.raises(InputError, match="object number"):
        jitter.preview("car", effective_manifest(jitter.STAGE), work)


def test_cli_grid_flags_and_errors(work):
    from posepipe.cli.app import main

    runner = CliRunner()
    out = runner.invoke(main, ["jitter", "--workdir", str(work), "--size", "32", "--az", "0..1", "--el", "0",
                               "--ct", "-4..4:4", "--no-flip", "--jobs", "1"])
    assert out.exit_code == 0, out.output
    with h5py.File(work / "jitter.h5", "r") as fh:
        assert fh["offset"].shape == (2 * 6, 3) and not fh["flip"][()].any()
    bad = runner.invoke(main, ["jitter", "--workdir", str(work), "--az", "-4..4:0"])
    assert bad.exit_code == 2 and "step of 0" in bad.output
    bad = runner.invoke(main, ["jitter", "--workdir", str(work), "--el", "-60,0"])
    assert bad.exit_code == 2 and "out of range" in bad.output
    preview = runner.invoke(main, ["jitter", "--workdir", str(work), "--preview", "0"])
    assert preview.exit_code == 0 and preview.output.strip().splitlines()[-1].endswith("jitter-object0.png")
    execute_stage("jitter", work, {**SMALL, "materialize": True}, runner=ONE)


def test_bad_grids_in_manifests(work):
    with pytest.raises(ManifestError, match="grid.azimuth"):
        execute_stage("jitter", work, {"grid.azimuth": [0.0, 50.0]}, runner=ONE)
    with pytest.raises(InputError, match="empty"):
        execute_stage("jitter", work, {"grid.theta": []}, runner=ONE)
    with pytest.raises(InputError, match="repeats"):
        execute_stage("jitter", work, {"grid.elevation": [0.0, 0.0]}, runner=ONE)


def test_missing_inputs(tmp_path):
    with pytest.raises(InputError, match="not found"):
        execute_stage("jitter", tmp_path, runner=ONE)
    write_fixture(tmp_path, OBJECTS[:1], crop_size=32)
    with pytest.raises(InputError, match="no crops of split test"):
        execute_stage("jitter", tmp_path, {"splits": ["test"]}, runner=ONE)
    (tmp_path / "dataset" / "Images" / "car_pascal" / "002000.png").unlink()
    with pytest.raises(InputError, match="source image not found"):
        execute_stage("jitter", tmp_path, {"materialize": True}, runner=ONE)
    assert not (tmp_path / "jitter.h5").exists()


def test_missing_cad_model_is_named(tmp_path):
    write_fixture(tmp_path, OBJECTS[:1], crop_size=32)
    with h5py.File(tmp_path / "annotations.h5", "a") as fh:
        del fh["cad/car/1"]
    with pytest.raises(InputError, match=r"crop 0 \(object 0, car\) needs CAD model cad/car/1"):
        execute_stage("jitter", tmp_path, runner=ONE)


def test_degenerate_objects_are_skipped_and_counted(tmp_path):
    vertices, faces, keypoints = car_mesh()
    tiny = (np.array([[0.0, -0.2, 0.0], [0.1, -0.2, 0.0], [0.0, -0.2, 0.1]]), np.array([[0, 1, 2]]), {})
    objects = [FixtureObject(), FixtureObject(cad_index=2, azimuth=0.0, elevation=0.0)]
    write_fixture(tmp_path, objects, meshes={("car", 1): (vertices, faces, keypoints), ("car", 2): tiny}, crop_size=32)
    result = execute_stage("jitter", tmp_path, {"size": 32}, runner=ONE)
    _, attrs = _read(result.output)
    assert attrs["samples"] == 90 and json.loads(attrs["skipped"])["few_visible_points"] == 90
    assert "90 samples: fewer than 4 visible CAD points" in result.summary
    with h5py.File(tmp_path / "crops.h5", "a") as fh:
        fh["object"][0] = 1  # now every crop is of the degenerate object
    with pytest.raises(InputError, match="no sample could be made"):
        execute_stage("jitter", tmp_path, {"size": 32}, runner=ONE)


def test_jitter_source_stored_patches_and_errors(work, materialised):
    source = JitterSource(materialised.output, columns=("object", "flip"))
    patch, row = source[-1]
    assert source.stored and patch.shape == (64, 64, 3) and set(row) == {"index", "object", "flip"}
    with pytest.raises(IndexError):
        source[len(source)]
    with pytest.raises(InputError, match="no column"):
        JitterSource(materialised.output, columns=("nope",))
    with pytest.raises(InputError, match="not found"):
        JitterSource(work / "missing.h5")
    image = np.zeros((10, 10, 3), np.uint8)
    with pytest.raises(InputError, match="3 x 3"):
        warp_patch(image, np.eye(2), 4)
    with pytest.raises(InputError, match="uint8"):
        warp_patch(image.astype(np.float32), np.eye(3), 4)


@pytest.mark.parametrize("codec", ["zstd", "gzip", "none"])
def test_every_codec_stores_the_same_patches(work, materialised, codec, tmp_path):
    stored = _read(materialised.output)[0]  # the default codec, lz4
    out = execute_stage("jitter", work, {**SMALL, "materialize": True, "codec": codec}, runner=ONE).output
    data, attrs = _read(out)
    assert np.array_equal(data["patches"], stored["patches"]) and attrs["compression"] == codec
    assert np.array_equal(data["samples"], stored["samples"])
    with h5py.File(out, "r") as fh:
        assert fh["patches"].attrs["codec"] == codec and fh["patches"].chunks == (1, 64, 64, 3)
    execute_stage("jitter", work, {**SMALL, "materialize": True}, runner=ONE)  # back to the default
