"""posepipe.pascal3d.crops: which annotations.h5 objects are cut, and one job per image."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.io.h5 import write_strings
from posepipe.pascal3d.crops import (
    CropSelection,
    CropSettings,
    crop_tasks,
    image_jobs,
    read_crop_objects,
    select_rows,
)

# row: class, split, has_viewpoint, azimuth, truncated, occluded, difficult
ROWS = [("car", "train", True, 10.0, False, False, False),
        ("car", "val", True, 20.0, True, False, False),
        ("sofa", "test", True, 30.0, False, True, False),
        ("sofa", "", True, 40.0, False, False, True),
        ("car", "train", False, 50.0, False, False, False),  # coarse angles only
        ("car", "train", False, np.nan, False, False, False)]  # no angles at all
PAPER = CropSelection(require_viewpoint=True, require_angles=True, include_truncated=False, include_occluded=False,
                      include_difficult=True, splits=("train", "val", "test"))


def write_objects(path: Path, rows=ROWS) -> Path:
    n = len(rows)
    with h5py.File(path, "w") as fh:
        g = fh.create_group("objects")
        write_strings(g, "class", [r[0] for r in rows])
        write_strings(g, "split", [r[1] for r in rows])
        g["has_viewpoint"] = np.array([r[2] for r in rows])
        g["azimuth"] = np.array([r[3] for r in rows])
        for k, flag in enumerate(("truncated", "occluded", "difficult"), 4):
            g[flag] = np.array([r[k] for r in rows])
        write_strings(g, "image", ["Images/a.jpg", "Images/a.jpg", "Images/b.jpg", "Images/b.jpg", "Images/c.jpg",
                                   "Images/c.jpg"][:n])
        for name in ("elevation", "theta"):
            g[name] = np.zeros(n)
        g["bbox"] = g["bbox_clipped"] = np.tile([1.0, 2.0, 30.0, 40.0], (n, 1))
        g["focal"], g["viewport"] = np.ones(n), np.full(n, 3000.0)
        g["width"], g["height"] = np.full(n, 64), np.full(n, 48)
        g["record_width"], g["record_height"] = np.array([64, 64, 0, 0, 64, 64]), np.array([48, 48, 0, 0, 48, 48])
        g["quarter_turns"] = np.zeros(n, dtype=np.int8)
        g["rotation"] = np.tile(np.eye(3), (n, 1, 1))
    return path


@pytest.mark.parametrize("changes, rows", [
    ({}, [0]),  # the paper's protocol: fine viewpoint, no truncated or occluded object
    ({"include_truncated": True, "include_occluded": True}, [0, 1, 2]),
    ({"include_difficult": False, "include_occluded": True, "splits": ("test", "none")}, [2]),
    ({"splits": ("none",)}, [3]),
    ({"require_viewpoint": False}, [0, 4]),  # coarse angles are enough
    ({"require_viewpoint": False, "require_angles": False}, [0, 4, 5]),
    ({"include_truncated": True, "include_occluded": True, "classes": ("sofa",)}, [2]),
])
def test_the_selection_keeps_exactly_the_rows_its_table_asks_for(tmp_path, changes, rows):
    path = write_objects(tmp_path / "annotations.h5")
    with h5py.File(path, "r") as fh:
        assert select_rows(fh["objects"], replace(PAPER, **changes)).tolist() == rows


def test_an_empty_selection_is_one_line_naming_the_file(tmp_path):
    path = write_objects(tmp_path / "annotations.h5")
    with pytest.raises(InputError, match="no object matches the crop selection") as caught:
        read_crop_objects(path, replace(PAPER, classes=("bus",)), clip_boxes=True)
    assert caught.value.path == path


def test_one_job_an_image_holds_its_objects_in_row_order(tmp_path):
    path = write_objects(tmp_path / "annotations.h5")
    every = CropSelection(False, False, True, True, True, ("train", "val", "test", "none"))
    objects = read_crop_objects(path, every, clip_boxes=False)
    settings = CropSettings(size=32, mode="stretch", border="constant", fill=0, codec="none")
    jobs = image_jobs(objects, tmp_path / "root", settings)
    assert [Path(j.path).name for j in jobs] == ["a.jpg", "b.jpg", "c.jpg"]
    assert [[k for k, _, _ in j.jobs] for j in jobs] == [[0, 1], [2, 3], [4, 5]]
    assert [j.expected_size for j in jobs] == [(64, 48), None, (64, 48)]  # 0: the record has no imgsize
    assert all(j.size == (64, 48) and j.settings == settings for j in jobs)
    assert jobs[0].jobs[0][2] == 3000.0  # focal length in pixels: focal x viewport


def _numpy_values(value) -> list:
    """Every numpy array or numpy scalar inside ``value`` (tuples, lists, dataclasses)."""
    if isinstance(value, (np.ndarray, np.generic)):
        return [value]
    if isinstance(value, (tuple, list)):
        return [v for item in value for v in _numpy_values(item)]
    if hasattr(value, "__dataclass_fields__"):
        return [v for name in value.__dataclass_fields__ for v in _numpy_values(getattr(value, name))]
    return []


def test_a_work_item_holds_plain_python_values_only(tmp_path):
    """The boxes and focal lengths of a work item are Python floats, the same float64 values as
    the file's: a work item pickles to a worker process without one numpy reducer an object."""
    path = write_objects(tmp_path / "annotations.h5")
    every = CropSelection(False, False, True, True, True, ("train", "val", "test", "none"))
    objects = read_crop_objects(path, every, clip_boxes=False)
    objects.boxes = objects.boxes + np.array([0.1, 0.2, 0.3, 1 / 3])  # values that are no short decimals
    settings = CropSettings(size=32, mode="stretch", border="constant", fill=0, codec="none")
    tasks = crop_tasks(image_jobs(objects, tmp_path / "root", settings), offsets=np.arange(6) * 4096)
    assert _numpy_values(tasks) == []
    boxes = [box for task in tasks for job in task.images for _, box, _ in job.jobs]
    assert all(type(v) is float for box in boxes for v in box)
    assert np.array_equal(np.array(boxes), objects.boxes)  # bit for bit


def test_work_items_in_place_are_larger_than_encoded_ones(tmp_path, monkeypatch):
    """Written in place, a work item's result is a few numbers a crop: items hold at least
    IN_PLACE_TASK_BYTES of raw pixels (each costs the pool's process its own time); encoded
    ones, whose chunks come back in the result, TASK_BYTES."""
    from posepipe.pascal3d import cutting

    path = write_objects(tmp_path / "annotations.h5")
    every = CropSelection(False, False, True, True, True, ("train", "val", "test", "none"))
    objects = read_crop_objects(path, every, clip_boxes=False)
    settings = CropSettings(size=32, mode="stretch", border="constant", fill=0, codec="none")
    jobs = image_jobs(objects, tmp_path / "root", settings)  # 3 images of 2 crops: 6 KiB of pixels each
    monkeypatch.setattr(cutting, "TASK_BYTES", 1)
    monkeypatch.setattr(cutting, "IN_PLACE_TASK_BYTES", 12 * 1024)
    assert [len(t) for t in crop_tasks(jobs)] == [1, 1, 1]
    assert [len(t) for t in crop_tasks(jobs, offsets=np.arange(6) * 4096)] == [2, 1]
    assert [len(t) for t in crop_tasks(jobs, task_bytes=1, offsets=np.arange(6) * 4096)] == [1, 1, 1]


@pytest.mark.parametrize("enabled", [True, False])
def test_image_jobs_run_with_the_collector_paused_and_leave_it_as_it_was(tmp_path, enabled):
    """Thousands of objects make no collection while their jobs are made (gc.callbacks sees at
    most the one that the collector starts as it comes back), against dozens for as many small
    objects made with it on; and the collector is on or off afterwards as it was before."""
    import gc

    rows = [ROWS[0]] * 6
    path = write_objects(tmp_path / "annotations.h5", rows)
    every = CropSelection(False, False, True, True, True, ("train", "val", "test", "none"))
    objects = read_crop_objects(path, every, clip_boxes=False)
    n = 20_000  # objects enough for dozens of collections: 3 images an object of a 2-object image
    for name in ("rows", "image", "classes", "splits", "focal", "size", "expected", "turns"):
        setattr(objects, name, np.resize(getattr(objects, name), (n,) + getattr(objects, name).shape[1:]))
    objects.image = np.array([f"Images/{k // 2}.jpg" for k in range(n)], dtype=object)
    objects.boxes = np.resize(objects.boxes, (n, 4))
    settings = CropSettings(size=32, mode="stretch", border="constant", fill=0, codec="none")
    collections = []

    def noting(phase, info):
        if phase == "start":
            collections.append(info["generation"])

    (gc.enable if enabled else gc.disable)()
    gc.collect()  # the counts start from nothing: a collection now would be the block's
    gc.callbacks.append(noting)
    try:
        jobs = image_jobs(objects, tmp_path / "root", settings)
        after, during = gc.isenabled(), list(collections)
        gc.enable()
        control = [(k, (1.0, 2.0, 3.0, 4.0), [k]) for k in range(n)]  # as many small objects, collector on
    finally:
        gc.callbacks.remove(noting)
        gc.enable()
    assert len(jobs) == n // 2 and after == enabled
    assert len(during) <= 1
    assert len(collections) - len(during) >= 10 and len(control) == n  # the control started it, often


def test_a_worker_hands_each_images_crops_over_before_it_cuts_the_next(tmp_path, monkeypatch):
    """crop_images hands each image's crops to the writer as soon as they are cut (written in
    place at once), not the work item's all at its end: a worker holds one image's crops."""
    from posepipe.io import handover as H
    from posepipe.pascal3d import cutting

    settings = CropSettings(size=4, mode="stretch", border="constant", fill=0, codec="none")
    jobs = [cutting.ImageJob(path=f"photo{i}.jpg", expected_size=None, quarter_turns=0, size=(8, 8),
                             settings=settings, jobs=tuple((2 * i + j, (1.0, 1.0, 8.0, 8.0), 0.0) for j in range(2)))
            for i in range(3)]
    events = []

    def cut(job, raw=False):
        events.append(("cut", job.path))
        return [(k, np.full((4, 4, 3), k, np.uint8), np.eye(3), np.eye(3)) for k, _, _ in job.jobs]

    added = H.ChunkStream.add

    def noted(self, chunk):
        events.append(("handed", int(np.asarray(chunk).flat[0])))
        return added(self, chunk)

    monkeypatch.setattr(cutting, "crop_image_objects", cut)
    monkeypatch.setattr(H.ChunkStream, "add", noted)
    result = cutting.crop_images(cutting.CropTask(0, tuple(jobs)))
    assert events == [("cut", "photo0.jpg"), ("handed", 0), ("handed", 1), ("cut", "photo1.jpg"), ("handed", 2),
                      ("handed", 3), ("cut", "photo2.jpg"), ("handed", 4), ("handed", 5)]
    assert result.rows == tuple(range(6)) and len(result.chunks) == 6
