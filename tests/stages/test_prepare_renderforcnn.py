"""prepare-renderforcnn on a small tree written by the tests."""

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner
from posepipe.geometry.crops import crop_image
from posepipe.io.h5 import read_strings
from posepipe.io.images import read_image_rgb
from posepipe.pascal3d.renderforcnn import parse_name

from helpers.digests import file_digest
from helpers.handover import note_flushes, note_handed

CAR, CHAIR = "02958343", "03001627"


def _write(tree: Path, synset: str, model: str, a, e, t, d=2, ext="png", seed=0, name=None, w=40, h=30):
    folder = tree / synset / model
    folder.mkdir(parents=True, exist_ok=True)
    name = name or f"{synset}_{model}_a{a:03d}_e{e:03d}_t{t:03d}_d{d:03d}.{ext}"
    image = (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(folder / name), image)
    return folder / name


@pytest.fixture
def tree(tmp_path):
    tree = tmp_path / "r4cnn" / "syn_images_cropped_bkg_overlaid"
    _write(tree, CAR, "abc123", 10, 5, 350, seed=1)       # tilt 350 -> theta 10
    _write(tree, CAR, "abc123", 200, -3, -1, seed=2)      # negative values: t-01 -> theta 1
    _write(tree, CAR, "def456", 359, 20, 0, ext="jpg", seed=3)
    _write(tree, CHAIR, "0f0f", 90, 10, 5, seed=4)        # theta -5
    _write(tree, CHAIR, "0f0f", 0, 0, 0, name="not_a_render.png")
    _write(tree, CHAIR, "0f0f", 0, 0, 0, name=f"{CAR}_0f0f_a001_e002_t003_d004.png")  # synset disagrees
    return tree


def test_names_parse_with_negative_values_and_tilt_to_theta():
    f = parse_name(f"{CAR}_abc_a-05_e-10_t-01_d003.png")
    assert (f["azimuth"], f["elevation"], f["tilt"], f["theta"], f["distance"]) == (-5, -10, -1, 1, 3)
    assert parse_name(f"{CAR}_abc_a005_e010_t350_d003.jpg")["theta"] == 10
    assert parse_name("02958343_abc_a005_e010.png") is None


def test_index_values_and_pixels(tmp_path, tree):
    lines = []
    result = execute_stage("prepare-renderforcnn", tmp_path / "work", values={"root": str(tree.parent), "size": 16},
                           log=lines.append)
    with h5py.File(result.output, "r") as fh:
        classes, paths, models = (read_strings(fh[k]) for k in ("class", "path", "model"))
        assert classes == ["car", "car", "car", "chair"]
        assert models == ["abc123", "abc123", "def456", "0f0f"]
        assert fh["theta"][()].tolist() == [10.0, 1.0, 0.0, -5.0]  # path order: a010 before a200
        az, el, th = fh["azimuth"][()], fh["elevation"][()], fh["theta"][()]
        for k in range(4):
            cam = Rotation.from_euler("ZXZ", [-th[k], 90 + el[k], -az[k]], degrees=True).as_matrix()
            np.testing.assert_allclose(fh["rotation"][k], cam, atol=1e-12)
            paper = Rotation.from_euler("ZXZ", [th[k], el[k], az[k]], degrees=True).as_matrix()
            np.testing.assert_allclose(fh["rotation_paper"][k], paper, atol=1e-12)
            ref = crop_image(read_image_rgb(tree / paths[k]), [1, 1, 40, 30], 16, "stretch")
            assert np.array_equal(fh["images"][k], ref)
    assert sum("warning" in line for line in lines) == 2
    assert "badly named" in result.summary


def test_per_class_sample_is_seeded(tmp_path, tree):
    def paths(work, seed):
        out = execute_stage("prepare-renderforcnn", work, values={"root": str(tree), "per_class": 1, "seed": seed})
        with h5py.File(out.output, "r") as fh:
            return read_strings(fh["path"])

    a = paths(tmp_path / "a", 0)
    assert len(a) == 2 and a == paths(tmp_path / "b", 0)
    assert {tuple(paths(tmp_path / f"s{s}", s)) for s in range(6)} != {tuple(a)}


def test_determinism_jobs_and_rerun(tmp_path, tree):
    values = {"root": str(tree.parent), "size": 16}
    a = execute_stage("prepare-renderforcnn", tmp_path / "a", values=values)
    assert execute_stage("prepare-renderforcnn", tmp_path / "a", values=values).skipped
    b = execute_stage("prepare-renderforcnn", tmp_path / "b", values=values, runner=Runner(jobs=2, show_progress=False))
    assert file_digest(a.output) == file_digest(b.output)


def test_bad_input(tmp_path, tree):
    with pytest.raises(InputError, match="not found"):
        execute_stage("prepare-renderforcnn", tmp_path / "w", values={"root": str(tmp_path / "none")})
    (tmp_path / "empty" / "syn_images_cropped_bkg_overlaid").mkdir(parents=True)
    with pytest.raises(InputError, match="no Render-for-CNN images"):
        execute_stage("prepare-renderforcnn", tmp_path / "w", values={"root": str(tmp_path / "empty")})
    broken = tree / CAR / "abc123" / f"{CAR}_abc123_a001_e001_t001_d001.png"
    broken.write_bytes(b"")
    lines = []
    out = execute_stage("prepare-renderforcnn", tmp_path / "w2", values={"root": str(tree)}, log=lines.append)
    assert any("empty" in line for line in lines) and "unreadable" in out.summary
    with pytest.raises(InputError, match="empty"):
        execute_stage("prepare-renderforcnn", tmp_path / "w3", values={"root": str(tree), "strict": True})


@pytest.mark.parametrize("codec", ["gzip", "zstd", "none"])
def test_images_stored_with_the_codec_hold_the_same_pixels(tmp_path, tree, codec):
    values = {"root": str(tree.parent), "size": 16}
    default = execute_stage("prepare-renderforcnn", tmp_path / "lz4", values=values).output
    other = execute_stage("prepare-renderforcnn", tmp_path / codec, values={**values, "codec": codec}).output
    with h5py.File(default, "r") as a, h5py.File(other, "r") as b:
        assert a["images"].attrs["codec"] == "lz4" and b["images"].attrs["codec"] == codec
        assert "32004" in a["images"]._filters  # the HDF5 LZ4 filter: the default
        assert (b["images"].compression == "gzip") == (codec == "gzip")
        assert np.array_equal(a["images"][()], b["images"][()])


def test_worker_processes_hand_their_images_over_in_shard_files(tmp_path, tree, monkeypatch):
    """With worker processes no image comes back through the pool's pipes: each batch writes its
    chunks into a shard file that the writer stores and removes; one process hands them over in
    the result. The two files are the same, byte for byte, and the disk is handed the output
    while it is written."""
    from posepipe.io import handover
    from posepipe.pascal3d import renderforcnn

    taken, flushed = note_handed(monkeypatch), note_flushes(monkeypatch, renderforcnn)
    values = {"root": str(tree.parent), "size": 16}
    a = execute_stage("prepare-renderforcnn", tmp_path / "a", values=values)
    assert taken and all(h.chunks and not h.path for h in taken)
    assert flushed and all(name.startswith(".posepipe-tmp-rendered.h5") for name in flushed)
    taken.clear()
    b = execute_stage("prepare-renderforcnn", tmp_path / "b", values=values, runner=Runner(jobs=2, show_progress=False))
    assert len(taken) > 1 and all(h.path.endswith(".chunks") and not h.chunks for h in taken)
    assert sum(len(h) for h in taken) == 4
    assert file_digest(a.output) == file_digest(b.output)
    assert not [p for p in (tmp_path / "b").iterdir() if handover.SUFFIX in p.name]


def test_column_rows_are_written_a_block_at_a_time_not_a_batch(tmp_path, tree, monkeypatch):
    """A batch an image, yet each column is written once (its rows gathered into one block): the
    writer's HDF5 writes do not grow with the batches; the file holds the same values as when the
    blocks are one row long."""
    from posepipe.pascal3d import renderforcnn

    values = {"root": str(tree.parent), "size": 16}
    monkeypatch.setattr(renderforcnn, "BATCH", 1)
    writes = []
    setitem = h5py.Dataset.__setitem__

    def counting_setitem(self, key, value):
        writes.append(self.name)
        return setitem(self, key, value)

    monkeypatch.setattr(h5py.Dataset, "__setitem__", counting_setitem)
    a = execute_stage("prepare-renderforcnn", tmp_path / "a", values=values)
    with h5py.File(a.output, "r") as fh:
        columns = [name for name in fh if name not in ("images", "_posepipe")]
        stored = {name: fh[name][()] for name in columns}
    assert len(columns) > 10 and sorted(writes) == sorted(f"/{name}" for name in columns)  # once each
    monkeypatch.setattr(renderforcnn.RenderedWriter, "__init__", _one_row_blocks(renderforcnn.RenderedWriter.__init__))
    b = execute_stage("prepare-renderforcnn", tmp_path / "b", values=values)
    with h5py.File(b.output, "r") as fh:
        for name in columns:
            assert np.array_equal(fh[name][()], stored[name]), name


def _one_row_blocks(init):
    def one_row(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.block = 1
    return one_row
