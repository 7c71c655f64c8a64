"""Stage `dictionary`: dictionary.h5 from small fixture rendered.h5 / crops.h5 / jitter.h5 files
written here in the schema of docs/contracts.md.

Smoke (schema, labels against brute force, soft labels against the formula), sources and
splits, conventions and representations, the sweep, bad input, determinism (bytes; jobs 1 and 2)
and rerun-does-nothing.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from posepipe.cli.app import main
from posepipe.core.errors import InputError, ManifestError
from posepipe.core.executor import execute_stage, plan_stage
from posepipe.core.parallel import Runner
from posepipe.dictionary import kmeans as pdict
from posepipe.geometry import so3 as geometry
from posepipe.io.h5 import read_strings, write_strings

from helpers.digests import file_digest

CLASSES = ("boat", "car", "chair")
FAST = {"k": 6, "n_init": 1, "per_class": True}  # per-class groups: the tests read each class's


def write_pose_file(path: Path, n: int, seed: int, classes=CLASSES, extra: dict | None = None) -> None:
    """A file with the per-sample pose columns every source file has (angles in degrees)."""
    rng = np.random.default_rng(seed)
    az, el, th = rng.uniform(0, 360, n), rng.normal(10, 20, n), rng.normal(0, 10, n)
    with h5py.File(path, "w") as fh:
        write_strings(fh, "class", [classes[i % len(classes)] for i in range(n)])
        fh["azimuth"], fh["elevation"], fh["theta"] = az, el, th
        for suffix, convention in (("", "camera"), ("_paper", "paper")):
            rotation = geometry.viewpoint_to_rotmat(az, el, th, convention)
            fh["rotation" + suffix] = rotation
            fh["rotvec" + suffix] = geometry.rotmat_to_rotvec(rotation)
            fh["quat" + suffix] = geometry.rotmat_to_quat(rotation)
        for name, values in (extra or {}).items():
            if isinstance(values, list):
                write_strings(fh, name, values)
            else:
                fh[name] = values


def crops_split(n: int) -> list[str]:
    return [("train", "train", "val", "test")[(i // 3) % 4] for i in range(n)]  # every class in each split


def make_workdir(root: Path, rendered=240, crops=96, jitter=192) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    write_pose_file(root / "rendered.h5", rendered, seed=1)
    write_pose_file(root / "crops.h5", crops, seed=2, extra={"split": crops_split(crops)})
    write_pose_file(root / "jitter.h5", jitter, seed=3, extra={"crop": np.arange(jitter, dtype=np.int64) % crops})
    return root


@pytest.fixture
def workdir(tmp_path) -> Path:
    return make_workdir(tmp_path / "work")


def read_column(path: Path, name: str) -> np.ndarray:
    with h5py.File(path, "r") as fh:
        return fh[name][()]


# --------------------------------------------------------------------------- smoke

def test_default_dictionary_schema_labels_and_soft_labels(workdir):
    result = execute_stage("dictionary", workdir, FAST)
    assert not result.skipped and result.output == workdir / "dictionary.h5"
    assert "quantization floor" in result.summary and "car" in result.summary
    classes = np.array(read_strings(h5py.File(workdir / "rendered.h5")["class"]), dtype=object)
    rotvec = read_column(workdir / "rendered.h5", "rotvec")
    rotation = read_column(workdir / "rendered.h5", "rotation")
    with h5py.File(result.output, "r") as fh:
        assert sorted(k for k in fh if not k.startswith("_")) == list(CLASSES)
        assert fh.attrs["repr"] == "axis-angle" and fh.attrs["convention"] == "camera"
        floors = json.loads(fh.attrs["quantization_floor_deg"])
        for cls in CLASSES:
            g = fh[cls]
            centers = g["centers"][()]
            assert centers.shape == (6, 3) and g.attrs["k"] == 6
            assert list(g) == ["centers", "jitter", "key_rotations", "rendered"]  # fit source + jitter by default
            assert np.allclose(g["key_rotations"][()], geometry.rotvec_to_rotmat(centers))
            pairwise = [np.sum((a - b) ** 2) for i, a in enumerate(centers) for b in centers[i + 1:]]
            assert g.attrs["gamma"] == pytest.approx(0.5 / min(pairwise))
            s = g["rendered"]
            index = s["index"][()]
            assert np.array_equal(index, np.flatnonzero(classes == cls))
            y = s["targets"][()]
            assert np.allclose(y, rotvec[index])
            brute = np.argmin(((y[:, None] - centers[None]) ** 2).sum(-1), axis=1)
            assert np.array_equal(s["labels"][()], brute)
            d2 = ((y[:, None] - centers[None]) ** 2).sum(-1)
            p = np.exp(-g.attrs["gamma"] * d2)
            p /= p.sum(axis=1, keepdims=True)
            soft = s["soft_labels"][()]
            assert soft.dtype == np.float32 and np.allclose(soft, p, atol=1e-6)
            assert np.allclose(soft.sum(axis=1), 1.0, atol=1e-5)
            assert np.allclose(s["simple_targets"][()], y - centers[brute])
            keys = g["key_rotations"][()]
            logs = s["log_euclidean_targets"][()]
            assert np.allclose(keys[brute] @ geometry.rotvec_to_rotmat(logs), rotation[index], atol=1e-10)
            errors = np.rad2deg(geometry.rotmat_geodesic_distance(rotation[index], keys[brute]))
            assert g.attrs["floor_deg"] == pytest.approx(np.median(errors))
            assert floors[cls]["euclidean"] == pytest.approx(np.median(errors))
            assert 0 < g.attrs["floor_deg_geodesic"] < 90 and g.attrs["floor_deg_euclidean"] == g.attrs["floor_deg"]


def test_rerun_does_nothing_and_a_changed_key_reruns(workdir):
    first = execute_stage("dictionary", workdir, FAST)
    digest = file_digest(first.output)
    second = execute_stage("dictionary", workdir, FAST)
    assert second.skipped and file_digest(second.output) == digest
    plan = plan_stage("dictionary", workdir, {**FAST, "k": 5})
    assert "changed manifest key k" in plan.reasons


def test_same_seed_same_bytes_in_another_workdir_and_with_two_jobs(tmp_path):
    values = {**FAST, "label": ["crops", "jitter"], "metric": "geodesic"}
    a = execute_stage("dictionary", make_workdir(tmp_path / "a"), values, runner=Runner(jobs=1, show_progress=False))
    b = execute_stage("dictionary", make_workdir(tmp_path / "b"), values, runner=Runner(jobs=2, show_progress=False))
    assert file_digest(a.output) == file_digest(b.output)
    c = execute_stage("dictionary", make_workdir(tmp_path / "c"), {**values, "seed": 1})
    assert not np.array_equal(read_column(a.output, "car/centers"), read_column(c.output, "car/centers"))


# --------------------------------------------------------------------------- sources, conventions, representations

def test_real_source_uses_training_crops_and_their_jitter(workdir):
    result = execute_stage("dictionary", workdir, {**FAST, "source": "real", "label": ["rendered"]})
    split = np.array(crops_split(96), dtype=object)
    crop_of = read_column(workdir / "jitter.h5", "crop")
    crop_class = np.array([CLASSES[i % 3] for i in range(96)], dtype=object)
    jitter_class = np.array([CLASSES[i % 3] for i in range(192)], dtype=object)
    with h5py.File(result.output, "r") as fh:
        for cls in CLASSES:
            g = fh[cls]
            assert sorted(g) == ["centers", "crops", "jitter", "key_rotations", "rendered"]
            crops = g["crops/index"][()]
            assert np.array_equal(crops, np.flatnonzero((split == "train") & (crop_class == cls)))
            jitter = g["jitter/index"][()]
            assert np.array_equal(jitter, np.flatnonzero((split[crop_of] == "train") & (jitter_class == cls)))
            assert g.attrs["samples"] == len(crops) + len(jitter)
            assert g["rendered/index"].shape == (80,)


def test_shared_dictionary_paper_convention_quaternions(workdir):
    # stored quaternions with w < 0 are the same rotations: they must land on the hemisphere w >= 0
    with h5py.File(workdir / "rendered.h5", "a") as fh:
        q = fh["quat_paper"][()]
        q[::2] *= -1.0
        fh["quat_paper"][...] = q
    values = {**FAST, "per_class": False, "convention": "paper", "repr": "quaternion", "metric": "geodesic"}
    result = execute_stage("dictionary", workdir, values)
    rotation = read_column(workdir / "rendered.h5", "rotation_paper")
    with h5py.File(result.output, "r") as fh:
        assert [k for k in fh if not k.startswith("_")] == ["shared"]
        g = fh["shared"]
        assert g.attrs["convention"] == "paper" and g.attrs["repr"] == "quaternion"
        centers = g["centers"][()]
        assert centers.shape == (6, 4) and np.all(centers[:, 0] >= 0)
        assert np.allclose(np.linalg.norm(centers, axis=1), 1.0)
        y = g["rendered/targets"][()]
        assert len(y) == 240 and np.all(y[:, 0] >= 0)
        assert np.allclose(y, geometry.rotmat_to_quat(rotation))
        angles = geometry.rotmat_geodesic_distance(rotation[:, None], g["key_rotations"][()][None])
        assert np.array_equal(g["rendered/labels"][()], angles.argmin(axis=1))


def test_classes_key_restricts_the_dictionaries(workdir):
    result = execute_stage("dictionary", workdir, {**FAST, "classes": ["car"]})
    with h5py.File(result.output, "r") as fh:
        assert [k for k in fh if not k.startswith("_")] == ["car"]


# --------------------------------------------------------------------------- sweep

def test_sweep_writes_the_floor_table(workdir):
    result = execute_stage("dictionary", workdir, {"k": [4, 16], "n_init": 1, "per_class": True})
    assert result.output == workdir / "dictionary-sweep.h5" and not (workdir / "dictionary.h5").exists()
    assert "euclidean K-Means" in result.summary and "geodesic K-Means" in result.summary
    with h5py.File(result.output, "r") as fh:
        groups = read_strings(fh["group"])
        assert groups == ["boat", "boat", "car", "car", "chair", "chair"]
        assert fh["k"][()].tolist() == [4, 16] * 3
        for metric in pdict.METRICS:
            floors = fh[f"floor_deg_{metric}"][()].reshape(3, 2)
            assert np.all(floors[:, 1] < floors[:, 0])


def test_cli_sweep_and_bad_flag(workdir):
    runner = CliRunner()
    ok = runner.invoke(main, ["dictionary", "--workdir", str(workdir), "--k", "4,8", "--no-compare",
                              "--shared", "--source", "crops"])
    assert ok.exit_code == 0, ok.output
    assert "| K |" in ok.output.replace("  ", " ") or "| K " in ok.output
    assert ok.output.strip().splitlines()[-1].endswith("dictionary-sweep.h5")
    bad = runner.invoke(main, ["dictionary", "--workdir", str(workdir), "--k", "four"])
    assert bad.exit_code == 2 and "--k expects an integer" in bad.output


# --------------------------------------------------------------------------- bad input

def test_missing_source_names_the_producer(tmp_path):
    with pytest.raises(InputError, match="input 'rendered' not found"):
        execute_stage("dictionary", tmp_path, FAST)
    write_pose_file(tmp_path / "rendered.h5", 60, seed=1)
    with pytest.raises(InputError, match="input 'crops' not found"):  # jitter.h5 is labelled by default
        execute_stage("dictionary", tmp_path, FAST)
    result = execute_stage("dictionary", tmp_path, {**FAST, "label": []})  # rendered.h5 alone
    assert read_column(result.output, "car/rendered/labels").shape == (20,)


def test_missing_column_and_inconsistent_targets(workdir):
    with h5py.File(workdir / "rendered.h5", "a") as fh:
        del fh["rotvec"]
    with pytest.raises(InputError, match="has no dataset 'rotvec'") as info:
        execute_stage("dictionary", workdir, FAST)
    assert "rendered.h5" in str(info.value)
    write_pose_file(workdir / "rendered.h5", 240, seed=1)
    with h5py.File(workdir / "rendered.h5", "a") as fh:
        r = fh["rotvec"][()]
        r[7] += 0.1
        fh["rotvec"][...] = r
    with pytest.raises(InputError, match="row 7: 'rotvec' and 'rotation' are different rotations"):
        execute_stage("dictionary", workdir, FAST)


def test_too_few_poses_for_k_names_the_class_or_reduces_k(workdir):
    write_pose_file(workdir / "rendered.h5", 240, seed=1, classes=("car",) * 3 + ("boat",))
    with h5py.File(workdir / "rendered.h5", "a") as fh:  # boat: 60 rows but only 3 distinct poses
        for name in ("rotation", "rotvec", "quat"):
            values = fh[name][()]
            boat = np.arange(3, 240, 4)
            values[boat] = values[np.array([3, 7, 11])[np.arange(len(boat)) % 3]]
            fh[name][...] = values
    values = {**FAST, "label": []}
    with pytest.raises(InputError, match="class 'boat' has 3 distinct training poses in rendered.h5, fewer than K = 6"):
        execute_stage("dictionary", workdir, values)
    lines = []
    result = execute_stage("dictionary", workdir, {**values, "reduce_k": True}, log=lines.append)
    assert any("'boat': K reduced from 6 to 3" in line for line in lines)
    with h5py.File(result.output, "r") as fh:
        assert fh["boat"].attrs["k"] == 3 and fh["boat"].attrs["k_requested"] == 6 and fh["car"].attrs["k"] == 6
        assert fh["boat"].attrs["floor_deg"] == pytest.approx(0.0, abs=1e-6)


def test_failed_run_keeps_the_previous_output(workdir):
    first = execute_stage("dictionary", workdir, FAST)
    digest = file_digest(first.output)
    with pytest.raises(InputError, match="fewer than K = 500"):
        execute_stage("dictionary", workdir, {**FAST, "k": 500})
    assert file_digest(first.output) == digest
    assert not [p for p in workdir.iterdir() if p.name.startswith(".posepipe-tmp")]


def test_no_training_crops_and_unlabelled_classes(workdir):
    write_pose_file(workdir / "crops.h5", 12, seed=2, extra={"split": ["val"] * 12})
    with pytest.raises(InputError, match="no training samples in crops.h5") as info:
        execute_stage("dictionary", workdir, {**FAST, "source": "crops", "label": []})
    assert "train_splits" in str(info.value)
    write_pose_file(workdir / "rendered.h5", 60, seed=1, classes=("car",))
    write_pose_file(workdir / "crops.h5", 96, seed=2, extra={"split": crops_split(96)})
    with pytest.raises(InputError, match="class 'boat' has training samples here but none in the fit source"):
        execute_stage("dictionary", workdir, {**FAST, "label": ["crops"]})


def test_jitter_rows_must_point_at_crops(workdir):
    with h5py.File(workdir / "jitter.h5", "a") as fh:
        crop = fh["crop"][()]
        crop[5] = 96
        fh["crop"][...] = crop
    with pytest.raises(InputError, match="row 5: crop 96 is not a row of crops.h5"):
        execute_stage("dictionary", workdir, {**FAST, "source": "real"})


@pytest.mark.parametrize("values, message", [
    ({"k": 1}, "must be >= 2"),
    ({"k": [8, 1]}, "must be >= 2"),
    ({"repr": "euler"}, "must be one of axis-angle, quaternion"),
    ({"label": ["crop"]}, "did you mean 'crops'"),
    ({"metric": "chordal"}, "must be one of euclidean, geodesic"),
])
def test_bad_manifest_values(workdir, values, message):
    with pytest.raises(ManifestError, match=message):
        execute_stage("dictionary", workdir, values)


def test_classes_are_checked_against_the_files_class_list(workdir):
    """``classes`` are the data's (Pascal3D+'s 12 where the files name no list of their own): an
    unknown one is one line naming the file, with the nearest class."""
    with pytest.raises(InputError, match=r"unknown class 'cars'.*did you mean 'car'"):
        execute_stage("dictionary", workdir, {**FAST, "classes": ["cars"]})


def test_output_key_keeps_dictionaries_of_several_k_side_by_side(workdir):
    default = execute_stage("dictionary", workdir, FAST)
    other = execute_stage("dictionary", workdir, {**FAST, "k": 4, "output": "dictionary-k4.h5"})
    assert default.output.name == "dictionary.h5" and other.output.name == "dictionary-k4.h5"
    assert execute_stage("dictionary", workdir, FAST).skipped  # the K = 4 file did not replace it
    with h5py.File(other.output, "r") as fh:
        assert all(fh[g]["centers"].shape[0] == 4 for g in json.loads(fh.attrs["groups"]))
