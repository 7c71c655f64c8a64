"""posepipe.datasets.h5sets: targets against scipy, items, dictionary labels, lazy and materialised jitter, workers."""

from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from posepipe.datasets import CropsDataset, JitterDataset, RenderedDataset, open_workdir
from posepipe.io.images import resize_images


@pytest.mark.parametrize("convention", ["camera", "paper"])
def test_targets_of_every_representation_match_scipy(workdir, convention):
    suffix = "_paper" if convention == "paper" else ""
    with h5py.File(workdir / "crops.h5", "r") as fh:
        rotations = fh["rotation" + suffix][()]
    oracle = Rotation.from_matrix(rotations)
    for target, expected in (("rotation", rotations), ("axis-angle", oracle.as_rotvec()),
                             ("quaternion", oracle.as_quat()[:, [3, 0, 1, 2]])):
        ds = CropsDataset(workdir / "crops.h5", target=target, convention=convention)
        got = np.stack([ds[i]["target"].numpy() for i in range(len(ds))])
        if target == "quaternion":  # q and -q: the same rotation
            got = got * np.sign(np.sum(got * expected, axis=1, keepdims=True))
        np.testing.assert_allclose(got, expected, atol=1e-5, err_msg=target)
        np.testing.assert_allclose(ds[3]["rotation"].numpy(), rotations[3], atol=1e-6)


def test_items_images_classes_splits_and_transform(workdir):
    with h5py.File(workdir / "crops.h5", "r") as fh:
        images = fh["images"][()]
    ds = CropsDataset(workdir / "crops.h5", split="test", transform=lambda x: x.float() / 255)
    assert len(ds) == 6 and ds.classes == ["aeroplane", "car"]
    item = ds[1]  # the second test crop: file row 3
    assert item["index"] == 3 and item["split"] == "test" and item["object"] == 103
    assert item["class"] == "aeroplane" and item["category"] == 0
    torch.testing.assert_close(item["image"], torch.from_numpy(images[3]).permute(2, 0, 1).float() / 255)
    resized = CropsDataset(workdir / "crops.h5", image_size=16)[0]["image"]
    assert resized.shape == (3, 16, 16) and resized.dtype == torch.uint8
    rendered = RenderedDataset(workdir / "rendered.h5")[0]
    assert rendered["object"] == -1 and rendered["split"] == "train"


def test_dictionary_labels_and_soft_labels_are_the_files(workdir):
    ds = JitterDataset(workdir / "jitter.h5", dictionary=workdir / "dictionary.h5")
    with h5py.File(workdir / "dictionary.h5", "r") as fh:
        sub = fh["car/jitter"]
        index, labels, soft = sub["index"][()], sub["labels"][()], sub["soft_labels"][()]
    for j, row in enumerate(index):
        item = ds[int(row)]
        assert item["label"] == labels[j] and item["class"] == "car"
        np.testing.assert_allclose(item["soft_label"].numpy(), soft[j], rtol=1e-6)


def test_worker_processes_load_the_same_batches(workdir):
    wd = open_workdir(workdir, dictionary="dictionary.h5")
    sampler = wd.balanced_sampler(r=2)
    wd.rendered[0]  # an open handle in the parent must not reach the workers
    assert pickle.loads(pickle.dumps(wd.rendered))._fh is None
    serial = list(torch.utils.data.DataLoader(sampler.dataset, batch_sampler=sampler, num_workers=0))
    parallel = list(torch.utils.data.DataLoader(sampler.dataset, batch_sampler=sampler, num_workers=2))
    assert len(serial) == len(parallel) == len(sampler)
    for a, b in zip(serial, parallel):
        for key in ("image", "target", "category", "label", "soft_label"):
            torch.testing.assert_close(a[key], b[key])


def test_lazy_jitter_items_are_the_jitter_stages_patches(tmp_path):
    """A lazy jitter.h5 (no stored patches): the dataset's images are JitterSource's warps."""
    from posepipe.core.executor import execute_stage
    from posepipe.core.parallel import Runner
    from posepipe.jitter.dataset import JitterSource
    from posepipe.testing import jitter_fixture

    jitter_fixture.write_fixture(tmp_path, [jitter_fixture.FixtureObject()], crop_size=32)
    execute_stage("jitter", tmp_path, {"size": 32}, runner=Runner(jobs=1, show_progress=False))
    source = JitterSource(tmp_path / "jitter.h5", tmp_path / "annotations.h5")
    assert not source.stored
    wd = open_workdir(tmp_path)
    assert len(wd.jitter) == len(source) > 1
    assert not wd.jitter.pixels_stored and wd.crops.pixels_stored
    for i in (0, len(source) - 1):
        patch, row = source[i]
        item = wd.jitter[i]
        assert np.array_equal(item["image"].permute(1, 2, 0).numpy(), patch)
        np.testing.assert_allclose(item["target"].numpy(), row["rotvec"], atol=1e-6)


def test_bulk_images_and_soft_labels_are_the_items(workdir):
    """``images(rows)`` and ``soft_labels(rows)`` (what the train stage preloads) give the bytes
    of the single-row reads, for unsorted rows, repeats and rows across read blocks."""
    rows = np.array([7, 0, 19, 7, 3, 12, 1, 4, 8])
    for ds in (RenderedDataset(workdir / "rendered.h5", image_size=16, dictionary=workdir / "dictionary.h5"),
               JitterDataset(workdir / "jitter.h5", image_size=16, dictionary=workdir / "dictionary.h5")):
        rows = rows[rows < len(ds)]
        bulk = ds.images(rows, block=4)
        assert bulk.shape == (len(rows), 16, 16, 3) and bulk.dtype == np.uint8
        for n, row in enumerate(rows):
            assert np.array_equal(bulk[n], ds.image(int(row)))
            assert np.array_equal(bulk[n], ds[int(row)]["image"].permute(1, 2, 0).numpy())
        soft = ds.dictionary.soft_labels(rows)
        assert np.array_equal(soft, np.stack([ds.dictionary.soft_label(int(row)) for row in rows]))
        assert soft.shape == (len(rows), 4) and np.allclose(soft.sum(1), 1, atol=1e-5)


def test_materialised_jitter_items_are_the_lazy_warps_one_image_a_flip_pair(tmp_path):
    """A materialised jitter.h5 stores one image a flip pair; the dataset's single and bulk
    reads (resized or not, rows in any order, across read blocks) give every sample the pixels
    of the lazy file's warp, flipped samples included."""
    from posepipe.core.executor import execute_stage
    from posepipe.core.parallel import Runner
    from posepipe.jitter.dataset import JitterSource, read_sample_patches
    from posepipe.testing import jitter_fixture

    one = Runner(jobs=1, show_progress=False)
    jitter_fixture.write_fixture(
        tmp_path, [jitter_fixture.FixtureObject(), jitter_fixture.FixtureObject(azimuth=200.0)], crop_size=32)
    grid = {"size": 32, "grid.azimuth": [-1.0, 0.0], "grid.elevation": [0.0], "grid.theta": [-2.0, 0.0]}
    lazy = JitterSource(execute_stage("jitter", tmp_path, grid, runner=one).output, tmp_path / "annotations.h5")
    warps = np.stack([lazy[i][0] for i in range(len(lazy))])
    lazy.close()
    out = execute_stage("jitter", tmp_path, {**grid, "materialize": True}, runner=one).output
    with h5py.File(out, "r") as fh:
        flip = fh["flip"][()]
        assert flip.any() and fh["patches"].shape[0] == (~flip).sum() < len(flip)
    assert np.array_equal(read_sample_patches(out), warps)
    rows = np.array([len(warps) - 1, 0, 5, 1, 5, 2, 9, 3])
    for size in (None, 16):
        ds = JitterDataset(out, image_size=size)
        assert ds.pixels_stored and len(ds) == len(warps)
        expected = warps if size is None else resize_images(warps, size)
        assert np.array_equal(ds.images(rows, block=4), expected[rows])
        for row in rows:
            assert np.array_equal(ds.image(int(row)), expected[row])


def test_default_classes_follow_the_files_data_set(tmp_path):
    """The classes of a data file and of a work directory's training files come from the files
    (their own list's order where they name one), not from Pascal3D+'s 12."""
    import json

    from posepipe.datasets.h5sets import default_classes

    own = ["zebra", "cup", "can"]  # a list that is not alphabetical: its order decides
    _write_crops_like(tmp_path / "jitter.h5", ["can", "zebra", "cup", "can"], own)
    _write_crops_like(tmp_path / "rendered.h5", ["cup", "zebra", "can", "mug"], None)
    assert default_classes({"jitter.h5": tmp_path / "jitter.h5", "rendered.h5": tmp_path / "rendered.h5"}) == own
    with h5py.File(tmp_path / "jitter.h5", "r") as fh:
        assert json.loads(fh.attrs["dataset_classes"]) == own


def _write_crops_like(path, classes, own):
    import json

    from posepipe.io.h5 import write_strings

    with h5py.File(path, "w") as fh:
        write_strings(fh, "class", classes)
        if own is not None:
            fh.attrs["dataset_classes"] = json.dumps(own)
