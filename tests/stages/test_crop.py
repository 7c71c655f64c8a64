"""crop on a small release written by the tests: values, modes, selection, bad input, determinism, rerun."""


import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner
from posepipe.geometry.crops import crop_image, perspective_crop_homography
from posepipe.io.h5 import read_strings
from posepipe.io.image_stacks import row_offsets
from posepipe.io.images import read_image_rgb

from helpers.digests import file_digest
from helpers.handover import note_handed
from helpers.pascal3d_release import small_release


@pytest.fixture
def work(tmp_path):
    root = tmp_path / "release"
    small_release(root)
    work = tmp_path / "work"
    execute_stage("prepare-pascal3d", work, values={"root": str(root)})
    return work


def _read(path):
    with h5py.File(path, "r") as fh:
        return {k: (read_strings(fh[k]) if h5py.check_string_dtype(fh[k].dtype) else fh[k][()])
                for k in fh if k != "_posepipe"}


def test_default_selection_and_pixels(work):
    result = execute_stage("crop", work, values={"size": 32})
    c = _read(result.output)
    with h5py.File(work / "annotations.h5", "r") as fh:
        o = fh["objects"]
        fine = o["has_viewpoint"][()] & ~o["truncated"][()] & ~o["occluded"][()]
        rows = np.flatnonzero(fine)
        images = read_strings(o["image"])
        root = fh.attrs["root"]
        boxes = o["bbox_clipped"][()]
    assert c["object"].tolist() == rows.tolist()
    assert c["images"].shape == (len(rows), 32, 32, 3) and c["images"].dtype == np.uint8
    for k, row in enumerate(rows):
        ref = crop_image(read_image_rgb(f"{root}/{images[row]}"), boxes[row], 32, "stretch")
        assert np.array_equal(c["images"][k], ref)
    # targets: both conventions, axis-angle and quaternions agree with scipy
    for k in range(len(rows)):
        az, el, th = c["azimuth"][k], c["elevation"][k], c["theta"][k]
        cam = Rotation.from_euler("ZXZ", [-th, 90 + el, -az], degrees=True)
        paper = Rotation.from_euler("ZXZ", [th, el, az], degrees=True)
        np.testing.assert_allclose(c["rotation"][k], cam.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(c["rotation_paper"][k], paper.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(Rotation.from_rotvec(c["rotvec"][k]).as_matrix(), cam.as_matrix(), atol=1e-9)
        q = c["quat_paper"][k]
        assert q[0] >= 0
        np.testing.assert_allclose(Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), paper.as_matrix(), atol=1e-9)


def test_pad_and_selection_keys(work):
    c = _read(execute_stage("crop", work, values={"size": 24, "mode": "pad", "select.include_truncated": True,
                                                  "select.include_occluded": True, "select.splits": ["test"]}).output)
    assert set(c["split"]) == {"test"} and len(c["object"]) == 2
    assert np.all(c["homography"][:, 0, 0] == c["homography"][:, 1, 1])  # one scale factor


def test_perspective_labels_are_turned(work):
    c = _read(execute_stage("crop", work, values={"size": 32, "mode": "perspective"}).output)
    with h5py.File(work / "annotations.h5", "r") as fh:
        o = fh["objects"]
        rows = c["object"]
        rotation = o["rotation"][()][rows]
        boxes = o["bbox_clipped"][()][rows]
        focal = (o["focal"][()] * o["viewport"][()])[rows]
        size = np.stack([o["width"][()], o["height"][()]], -1)[rows]
    for k in range(len(rows)):
        principal = (size[k] - 1) / 2.0
        h, turn = perspective_crop_homography(boxes[k], 32, focal[k], principal)
        np.testing.assert_allclose(c["homography"][k], h, atol=1e-12)
        np.testing.assert_allclose(c["rotation"][k], turn @ rotation[k], atol=1e-12)
        az, el, th = c["azimuth"][k], c["elevation"][k], c["theta"][k]
        np.testing.assert_allclose(Rotation.from_euler("ZXZ", [-th, 90 + el, -az], degrees=True).as_matrix(),
                                   c["rotation"][k], atol=1e-9)
        assert not np.allclose(turn, np.eye(3))  # every test box is off-centre


def test_same_bytes_for_one_and_two_jobs_and_rerun_does_nothing(work, tmp_path):
    a = execute_stage("crop", work, values={"size": 32})
    assert execute_stage("crop", work, values={"size": 32}).skipped
    first = file_digest(a.output)
    b = execute_stage("crop", work, values={"size": 32}, force=True, runner=Runner(jobs=2, show_progress=False))
    assert file_digest(b.output) == first  # the file, not only its datasets
    c = execute_stage("crop", work, values={"size": 32}, force=True,
                      runner=Runner(jobs=2, backend="threading", show_progress=False))
    assert file_digest(c.output) == first
    with h5py.File(a.output, "r") as fh:
        assert fh["images"].attrs["codec"] == "none" and not fh["images"]._filters  # the default codec


def _spy_on_the_work(monkeypatch):
    """The backends ``Runner.map`` ran crop's work on and the chunks the writer took."""
    seen = []
    map_of = Runner.map

    def spying_map(self, fn, items, **kwargs):
        seen.append(self.backend)
        return map_of(self, fn, items, **kwargs)

    monkeypatch.setattr(Runner, "map", spying_map)
    return seen, note_handed(monkeypatch)


def test_uncompressed_crops_are_written_in_place_by_worker_processes(work, monkeypatch):
    """With the default codec (none) two jobs are two worker processes, and each writes its crops
    into the output itself: every result the writer takes holds no image, only the lengths of
    the rows already stored; the file is the one process's, byte for byte."""
    from posepipe.io import handover
    from posepipe.pascal3d import cutting

    first = file_digest(execute_stage("crop", work, values={"size": 32}).output)
    monkeypatch.setattr(cutting, "IN_PLACE_TASK_BYTES", 1)  # a work item an image: many items
    seen, taken = _spy_on_the_work(monkeypatch)
    again = execute_stage("crop", work, values={"size": 32}, force=True, runner=Runner(jobs=2, show_progress=False))
    assert seen == ["loky"]
    assert len(taken) > 1 and all(h.stored and not h.chunks and not h.path for h in taken)
    assert sum(len(h) for h in taken) == h5py.File(again.output, "r")["images"].shape[0]
    assert all(length == 32 * 32 * 3 for h in taken for length in h.lengths)
    assert file_digest(again.output) == first
    assert not [p for p in work.iterdir() if handover.SUFFIX in p.name]
    with h5py.File(again.output, "r") as fh:
        offsets = row_offsets(fh["images"])
    assert (offsets % 4096 == 0).all()  # each row on pages of its own: no two workers write one page


def test_two_jobs_compress_in_threads_of_the_stage_process(work, monkeypatch):
    """A compressed codec: on one machine the crops are cut and encoded by threads of the stage's
    own process, whose chunks come back in the results: no worker process is asked for anything,
    no handover file is written."""
    from posepipe.io import handover
    from posepipe.pascal3d import cutting

    monkeypatch.setattr(cutting, "TASK_BYTES", 1)
    seen, taken = _spy_on_the_work(monkeypatch)
    execute_stage("crop", work, values={"size": 32, "codec": "lz4"}, force=True,
                  runner=Runner(jobs=2, show_progress=False))
    assert seen == ["threading"]
    assert len(taken) > 1 and all(h.chunks and not h.stored for h in taken)
    assert not [p for p in work.iterdir() if handover.SUFFIX in p.name]


def test_same_bytes_through_shard_files_from_worker_processes(work, monkeypatch):
    """Compressed crops from worker processes (as on a dask cluster) are handed over in shard
    files, an item an image; the writer stores them: the one process's file, byte for byte, and
    no shard is left."""
    from posepipe.io import handover
    from posepipe.pascal3d import cutting

    lz4 = {"size": 32, "codec": "lz4"}
    first = file_digest(execute_stage("crop", work, values=lz4).output)
    monkeypatch.setattr(cutting, "TASK_BYTES", 1)
    monkeypatch.setattr(Runner, "in_threads", lambda self: self)  # keep the loky worker processes
    seen, taken = _spy_on_the_work(monkeypatch)
    again = execute_stage("crop", work, values=lz4, force=True, runner=Runner(jobs=2, show_progress=False))
    assert file_digest(again.output) == first
    assert len(taken) > 1 and all(h.path.endswith(".chunks") for h in taken)  # every item through a shard
    assert not [p for p in work.iterdir() if handover.SUFFIX in p.name]


def test_changed_image_reruns(work):
    execute_stage("crop", work, values={"size": 32})
    root = h5py.File(work / "annotations.h5", "r").attrs["root"]
    path = f"{root}/Images/car_imagenet/n1_1.JPEG"
    import cv2

    cv2.imwrite(path, np.zeros((80, 100, 3), np.uint8))
    again = execute_stage("crop", work, values={"size": 32})
    assert not again.skipped and any("images" in r for r in again.reasons)
    assert _read(again.output)["images"][0].max() == 0


@pytest.mark.parametrize("jobs", [1, 2])
def test_missing_image_is_an_input_error_and_nothing_is_written(work, jobs):
    root = h5py.File(work / "annotations.h5", "r").attrs["root"]
    import os

    os.remove(f"{root}/Images/car_pascal/2008_000002.jpg")
    with pytest.raises(InputError, match="2008_000002.jpg"):
        execute_stage("crop", work, values={"size": 32}, runner=Runner(jobs=jobs, show_progress=False))
    assert not (work / "crops.h5").exists()
    assert not [p.name for p in work.iterdir() if "crops.h5" in p.name]  # no temporary output, no shard folder


def test_resized_image_since_prepare_is_an_input_error(work):
    root = h5py.File(work / "annotations.h5", "r").attrs["root"]
    import cv2

    cv2.imwrite(f"{root}/Images/car_imagenet/n1_1.JPEG", np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="prepare pascal3d"):
        execute_stage("crop", work, values={"size": 32})


def test_empty_selection_and_missing_annotations(work, tmp_path):
    with pytest.raises(InputError, match="no object"):
        execute_stage("crop", work, values={"select.classes": ["boat"]})
    with pytest.raises(InputError, match="annotations"):
        execute_stage("crop", tmp_path / "elsewhere")


@pytest.mark.parametrize("codec", ["lz4", "zstd", "gzip"])
def test_every_codec_holds_the_same_pixels(work, codec):
    a = _read(execute_stage("crop", work, values={"size": 32}).output)  # the default, none (in place)
    out = execute_stage("crop", work, values={"size": 32, "codec": codec}).output
    b = _read(out)
    assert np.array_equal(a["images"], b["images"])
    with h5py.File(out, "r") as fh:
        ds = fh["images"]
        assert ds.chunks == (1, 32, 32, 3) and ds.attrs["codec"] == codec
        assert (ds.compression == "gzip") == (codec == "gzip")
        assert len(ds._filters) == 1


def test_exif_rotated_image_follows_the_record(tmp_path):
    """A JPEG whose EXIF says 'turn 90' and whose record imgsize is the turned size is cut turned."""
    from PIL import Image

    from helpers.pascal3d_release import obj, viewpoint, write_lists, write_record

    root = tmp_path / "release"
    pixels = (np.random.default_rng(0).random((30, 40, 3)) * 255).astype(np.uint8)  # stored 40 wide, 30 high
    im = Image.fromarray(pixels)
    exif = im.getexif()
    exif[0x0112] = 6
    (root / "Images" / "car_imagenet").mkdir(parents=True)
    im.save(root / "Images" / "car_imagenet" / "n1.JPEG", quality=100, exif=exif)
    write_record(root / "Annotations" / "car_imagenet" / "n1.mat", "n1.JPEG", [30, 40, 3],
                 [obj("car", [1, 1, 30, 40], viewpoint(10, 10, 0))])
    write_lists(root, "car", imagenet_train=["n1"])
    work = tmp_path / "work"
    execute_stage("prepare-pascal3d", work, values={"root": str(root)})
    with h5py.File(work / "annotations.h5", "r") as fh:
        assert (fh["objects/width"][0], fh["objects/height"][0]) == (30, 40)
    c = _read(execute_stage("crop", work, values={"size": 8, "select.splits": ["train"]}).output)
    turned = read_image_rgb(root / "Images" / "car_imagenet" / "n1.JPEG", expected_size=(30, 40))
    assert turned.shape == (40, 30, 3)
    assert np.array_equal(c["images"][0], crop_image(turned, [1, 1, 30, 40], 8))


def test_classes_come_from_the_annotations_files_list(work):
    """``--classes`` are checked against annotations.h5's own list (ObjectNet3D's where it names
    one), the summary lists every class cropped, and crops.h5 carries the data set's attrs."""
    import json

    with h5py.File(work / "annotations.h5", "a") as fh:
        classes = sorted(set(read_strings(fh["objects"]["class"])))
        own = [*classes, "washing_machine"]
        fh.attrs["dataset"] = "objectnet3d"
        fh.attrs["dataset_classes"] = json.dumps(own)
    with pytest.raises(InputError, match="unknown class 'washing_machin'"):
        execute_stage("crop", work, values={"select.classes": ["washing_machin"]})
    with pytest.raises(InputError, match="no object"):  # in the list, no object of it
        execute_stage("crop", work, values={"select.classes": ["washing_machine"]})
    result = execute_stage("crop", work, force=True)
    with h5py.File(result.output, "r") as fh:
        assert fh.attrs["dataset"] == "objectnet3d" and json.loads(fh.attrs["dataset_classes"]) == own
    assert all(c in result.summary for c in classes)
