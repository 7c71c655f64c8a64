"""What reaches the loss during a real `train` run: balanced batches, and each sample's image,
category, target, label, soft label and key poses equal to the rows of the files it came from.

The oracle is the files themselves, read here with h5py: every target vector of the fixture is
unique, so a batch row's target names its (source, row); the expected label / soft label are
the dictionary's ``labels`` / ``soft_labels`` at the position of that row in ``index``, the
expected key poses its class's ``centers``, the expected image the file's image (matched by
nearest neighbour after per-channel standardisation, which the network's normalisation
cannot change). The loss and the network's forward are wrapped, not replaced, so the run is the
product's own (paper, docs/train.md: "per category r rendered + r real ... 2 r from the one
source").
"""

from collections import Counter

import cv2
import h5py
import numpy as np
import pytest
import torch

from posepipe.core.executor import execute_stage
from posepipe.testing.train_fixtures import write_fixture

CLASSES = ("aeroplane", "car", "chair")
SMALL = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [16, 8],
         "network.bin_delta_width": 8, "epochs": 1, "data.workers": 0, "device": "cpu", "loss.k": 4,
         "data.dictionary": "dictionary.h5"}
SUB = {"rendered": "rendered", "real": "jitter"}
IMAGES = {"rendered": "images", "real": "patches"}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def capture(monkeypatch):
    """Record the arguments of every loss call and the inputs of every network forward."""
    import posepipe.models.losses as losses
    import posepipe.training.loop as loop
    from posepipe.models.network import PoseNetwork

    calls, forwards = [], []
    original = losses.per_sample_loss

    def recording_loss(model, repr, outputs, target, label=None, soft_label=None, centers=None, **kw):
        calls.append({"model": model, "target": target.detach().cpu().double().numpy(),
                      "label": None if label is None else label.cpu().numpy(),
                      "soft": None if soft_label is None else soft_label.cpu().double().numpy(),
                      "centers": None if centers is None else centers.detach().cpu().double().numpy()})
        return original(model, repr, outputs, target, label, soft_label, centers, **kw)

    monkeypatch.setattr(losses, "per_sample_loss", recording_loss)
    monkeypatch.setattr(loop, "per_sample_loss", recording_loss, raising=False)
    forward = PoseNetwork.forward

    def recording_forward(self, images, category, *a, **kw):
        forwards.append((images.detach().cpu().double().numpy(), category.cpu().numpy()))
        return forward(self, images, category, *a, **kw)

    monkeypatch.setattr(PoseNetwork, "forward", recording_forward)
    return calls, forwards


def read_files(workdir, column="rotvec"):
    """Per source: class, target, image (resized to 16 px) of every row; the dictionary rows."""
    rows = {}
    for source, name in (("rendered", "rendered.h5"), ("real", "jitter.h5")):
        with h5py.File(workdir / name, "r") as fh:
            cls = [c.decode() if isinstance(c, bytes) else str(c) for c in fh["class"][()]]
            images = fh[IMAGES[source]][()]
            rows[source] = {"class": np.array(cls), "target": fh[column][()],
                            "image": np.stack([cv2.resize(im, (16, 16), interpolation=cv2.INTER_AREA)
                                               for im in images]).astype(np.float64)}
    with h5py.File(workdir / "dictionary.h5", "r") as fh:
        dictionary = {c: {"centers": fh[c]["centers"][()],
                          **{s: {key: fh[c][SUB[s]][key][()] for key in ("index", "labels", "soft_labels")}
                             for s in SUB}} for c in CLASSES}
    return rows, dictionary


def standardise(images):
    """(N, S, S, 3) or (N, 3, S, S) -> per-image, per-channel z-scores, channels last, flattened."""
    if images.shape[1] == 3:
        images = images.transpose(0, 2, 3, 1)
    m = images.mean(axis=(1, 2), keepdims=True)
    s = images.std(axis=(1, 2), keepdims=True) + 1e-9
    return ((images - m) / s).reshape(len(images), -1)


def identify(rows, target):
    """(source, row) of each target vector: the unique file row with that target."""
    found = []
    for t in target:
        hits = [(s, int(i)) for s in rows for i in np.flatnonzero(np.abs(rows[s]["target"] - t).max(1) < 1e-5)]
        assert len(hits) == 1, f"target {t} matches {hits}"
        found.append(hits[0])
    return found


def train_and_capture(tmp_path, monkeypatch, model, **extra):
    write_fixture(tmp_path, classes=CLASSES)
    calls, forwards = capture(monkeypatch)
    execute_stage("train", tmp_path, values={"model": model, **SMALL, **extra})
    return calls, forwards, *read_files(tmp_path)


@pytest.mark.parametrize("sources,per_source", [("both", {"rendered": 4, "real": 4}),
                                                ("rendered", {"rendered": 8}), ("real", {"real": 8})])
def test_each_batch_holds_r_rendered_and_r_real_per_category(tmp_path, monkeypatch, sources, per_source):
    calls, _, rows, _ = train_and_capture(tmp_path, monkeypatch, "mg", **{"data.sources": sources,
                                                                          "data.steps_per_epoch": 2,
                                                                          "loss.warmup_epochs": 0})
    assert len(calls) == 2
    for call in calls:
        items = identify(rows, call["target"])
        counts = Counter((rows[s]["class"][i], s) for s, i in items)
        assert counts == {(c, s): n for c in CLASSES for s, n in per_source.items()}


def test_an_epoch_draws_every_real_sample_once(tmp_path, monkeypatch):
    """docs/train.md: epoch length is enough steps to draw the largest category's real samples once."""
    calls, _, rows, _ = train_and_capture(tmp_path, monkeypatch, "c", **{"data.steps_per_epoch": 0})
    real = [item for call in calls for item in identify(rows, call["target"]) if item[0] == "real"]
    assert len(calls) == 2  # 8 real samples per class, r = 4
    assert sorted(i for _, i in real) == list(range(len(rows["real"]["class"])))


@pytest.mark.parametrize("model,preload", [("mxp", True), ("mg+", True), ("mxp", False)])
def test_each_sample_reaches_the_loss_with_its_own_dictionary_rows(tmp_path, monkeypatch, model, preload):
    """Label, soft label (mxp), key poses, network category and image of every batch row, from
    preloaded memory (the default for small data) and streamed through the DataLoader."""
    calls, forwards, rows, dictionary = train_and_capture(tmp_path, monkeypatch, model,
                                                          **{"data.steps_per_epoch": 2, "loss.warmup_epochs": 0,
                                                             "data.preload": preload})
    assert len(calls) == 2 and len(forwards) == 2
    images = {s: standardise(rows[s]["image"]) for s in rows}
    for call, (batch_images, category) in zip(calls, forwards):
        assert call["model"] == model
        seen = standardise(batch_images)
        for n, (s, i) in enumerate(identify(rows, call["target"])):
            cls = rows[s]["class"][i]
            d = dictionary[cls]
            at = int(np.flatnonzero(d[s]["index"] == i)[0])
            assert call["label"][n] == d[s]["labels"][at], (s, i)
            np.testing.assert_allclose(call["centers"][n], d["centers"], atol=1e-6, err_msg=f"{s} {i}")
            if model == "mxp":
                np.testing.assert_allclose(call["soft"][n], d[s]["soft_labels"][at], atol=1e-6)
            assert CLASSES[category[n]] == cls
            nearest = np.argmin(((images[s] - seen[n]) ** 2).sum(1))
            assert nearest == i, (s, i, nearest)


@pytest.mark.parametrize("preload", [True, False])
def test_train_stage_batches_are_the_public_samplers_items(tmp_path, monkeypatch, preload):
    """One loader: the (source, row) batches of a real `train` run (warm-up epoch + own epoch,
    preloaded or streamed) are `BalancedBatchSampler.batches` for the same seed, and the uint8
    images, categories, targets, labels and soft labels reaching the network and the loss are
    the public datasets' items of those rows."""
    import posepipe.training.loop as loop
    from posepipe.datasets import open_workdir
    from posepipe.models.network import PoseNetwork

    seed, r, steps = 7, 2, 3
    write_fixture(tmp_path, classes=CLASSES)
    calls, forwards = capture(monkeypatch)
    drawn, images = [], []
    epoch_batches = loop.epoch_batches

    def recording_batches(*args, **kwargs):
        drawn.append(epoch_batches(*args, **kwargs))
        return drawn[-1]

    unit_float = PoseNetwork.unit_float  # the loop's first step from the uint8 batch

    def recording_unit_float(self, x):
        images.append(x.detach().cpu().numpy().copy())
        return unit_float(self, x)

    monkeypatch.setattr(loop, "epoch_batches", recording_batches)
    monkeypatch.setattr(PoseNetwork, "unit_float", recording_unit_float)
    execute_stage("train", tmp_path, values={"model": "mxp", **SMALL, "seed": seed, "data.per_category": r,
                                             "data.steps_per_epoch": steps, "data.preload": preload,
                                             "loss.warmup_model": "ms", "loss.warmup_epochs": 1})
    assert len(drawn) == 2 and len(calls) == len(images) == 2 * steps  # ms warm-up epoch, then mxp

    wd = open_workdir(tmp_path, dictionary="dictionary.h5", image_size=16)
    sampler = wd.balanced_sampler(r=r, steps=steps, seed=seed)
    loader = torch.utils.data.DataLoader(sampler.dataset, batch_sampler=sampler, num_workers=0)
    for epoch in (0, 1):
        assert drawn[epoch] == sampler.batches(epoch)
        sampler.set_epoch(epoch)
        for step, batch in enumerate(loader):
            n = epoch * steps + step
            assert np.array_equal(images[n], batch["image"].permute(0, 2, 3, 1).numpy()), (epoch, step)
            assert np.array_equal(calls[n]["target"], batch["target"].double().numpy())
            assert np.array_equal(calls[n]["label"], batch["label"].numpy())
            assert np.array_equal(calls[n]["soft"], batch["soft_label"].double().numpy())
            assert np.array_equal(forwards[n][1], batch["category"].numpy())
    assert drawn[0] != drawn[1]


def test_each_epoch_draws_other_batches_reproducibly(tmp_path, monkeypatch):
    """The sampling seed holds the epoch: epoch 2's batches are not epoch 1's, and a second run
    with the same seed draws the same batches epoch by epoch."""
    runs = []
    for name in ("a", "b"):
        calls, _, rows, _ = train_and_capture(tmp_path / name, monkeypatch, "c",
                                              **{"data.steps_per_epoch": 2, "epochs": 2})
        assert len(calls) == 4
        runs.append([identify(rows, call["target"]) for call in calls])
        monkeypatch.undo()
    first, second = runs
    assert first == second  # reproducible, step by step
    assert first[:2] != first[2:]  # epoch 2 differs from epoch 1 ...
    for a, b in zip(first[:2], first[2:]):  # ... in the order of each (category, source) stream
        assert a != b


def test_rows_the_dictionary_leaves_unlabelled_never_reach_a_batch(tmp_path, monkeypatch):
    """Rows missing from the dictionary's ``index`` (unlabelled) are not drawn by a dictionary
    model, whichever source; the labelled ones still are."""
    import h5py

    write_fixture(tmp_path, classes=CLASSES)
    dropped = {}
    with h5py.File(tmp_path / "dictionary.h5", "r+") as fh:
        for sub, source in (("rendered", "rendered"), ("jitter", "real")):
            group = fh["car"][sub]
            keep = slice(0, len(group["index"]) // 2)  # the second half of car's rows: unlabelled
            dropped[source] = set(group["index"][()][keep.stop:].tolist())
            for key in ("index", "labels", "soft_labels", "targets"):
                value = group[key][()][keep]
                del group[key]
                group.create_dataset(key, data=value)
    calls, forwards = capture(monkeypatch)
    execute_stage("train", tmp_path, values={"model": "mg", **SMALL, "data.steps_per_epoch": 4,
                                             "loss.warmup_epochs": 0})
    rows, _ = read_files(tmp_path)
    seen = {(s, i) for call in calls for s, i in identify(rows, call["target"])}
    assert all(dropped.values())
    assert not {(s, i) for s in dropped for i in dropped[s]} & seen
    car_real = {i for s, i in seen if s == "real" and rows["real"]["class"][i] == "car"}
    assert car_real == set(range(len(rows["real"]["class"]))) - dropped["real"] - \
        {i for i, c in enumerate(rows["real"]["class"]) if c != "car"}


def preloaded(workdir):
    """The MemoryData of an mg+ run on a small fixture (images at 16 px), and its batches' items."""
    from posepipe.core.registry import load
    from posepipe.datasets.sampler import epoch_batches
    from posepipe.training.config import TrainConfig
    from posepipe.training.data import MemoryData
    from posepipe.training.run import prepare

    write_fixture(workdir, classes=CLASSES, size=16)
    manifest = load("train").defaults({"model": "mg+"})
    manifest["network"].update({"backbone": "small", "image_size": 16, "pretrained": "none"})
    manifest["loss"].update({"k": 4})
    manifest.update({"device": "cpu"})
    config = TrainConfig.from_manifest(manifest)
    data, _ = prepare(config, {name: workdir / f"{name}.h5" for name in ("rendered", "jitter", "dictionary")},
                      log=lambda line: None)
    items = epoch_batches(data, 2, 3, 0, 0, 0, list(range(len(data.classes))))
    return MemoryData(data, log=lambda line: None), items


@pytest.mark.parametrize("spare, where", [(0, "device"), (-4, "pinned")])
def test_a_preload_goes_onto_the_gpu_when_it_fits_else_into_page_locked_memory(tmp_path, monkeypatch, spare, where):
    """CUDA mocked (its free memory; copies to the GPU and page locking recorded, the tensors kept
    on the CPU): a preload of at most a quarter of the GPU's free memory goes onto it, a larger
    one into page-locked host memory, and a batch holds the same values either way, its
    categories on the host (where the layout is made)."""
    from posepipe.training import data as train_data

    memory, items = preloaded(tmp_path)
    expected = [memory.batch(batch) for batch in items]
    gpu = torch.device("cuda", 0)
    moved, pinned = [], []
    free = 4 * memory.nbytes() + spare  # the preload takes exactly a quarter of it, or a little more
    assert train_data.DEVICE_SHARE == 0.25
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device: (free, 80 << 30))
    monkeypatch.setattr(torch.Tensor, "to", lambda self, *args, **kwargs: moved.append(args) or self)
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda self: pinned.append(self.shape) or self)
    monkeypatch.setattr(torch.Tensor, "is_pinned", lambda self: False)
    made = []  # tensors made for a batch: (where, page-locked)

    def recorded(real):
        def new(*args, device=None, pin_memory=False, **kwargs):
            made.append((torch.device(device or "cpu"), pin_memory))
            return real(*args, **kwargs)
        return new

    for name in ("empty", "zeros"):
        monkeypatch.setattr(torch, name, recorded(getattr(torch, name)))
    lines: list[str] = []
    memory.place(gpu, log=lines.append)
    if where == "device":
        assert (memory.device, memory.pinned) == (gpu, False) and not pinned
        assert len(moved) == 3 + (memory.soft is not None) and all(args == (gpu,) for args in moved)
        assert lines[0].startswith("preloaded images on cuda:0")
    else:
        assert (memory.device, memory.pinned) == (torch.device("cpu"), True) and not moved
        assert len(pinned) == 3 + (memory.soft is not None)
        assert lines[0].startswith("preloaded images in page-locked host memory")
    for batch, want in zip((memory.batch(batch) for batch in items), expected):
        assert batch.keys() == want.keys()
        assert all(torch.equal(batch[key], want[key]) for key in want)
    columns = len(items) * 4  # image, target, label, soft label; the categories stay on the host
    if where == "pinned":  # gathered into page-locked memory (or made there: no soft labels)
        assert made == [(torch.device("cpu"), True)] * columns
    else:  # gathered on the device by indexing; soft labels, where there are none, made there
        assert made == [(gpu, False)] * (len(items) if memory.soft is None else 0)


def test_the_classes_to_train_are_the_files_own(tmp_path):
    """Classes outside Pascal3D+'s 12 train (every class in all sources, in the files' order);
    ``data.classes`` outside the files' classes is one line with the nearest class."""
    from posepipe.core.errors import InputError
    from posepipe.training.data import load_training_data

    paths = write_fixture(tmp_path, classes=("washing_machine", "can", "cup"), dictionary=False)
    data = load_training_data(paths, repr="axis-angle", convention="camera", sources="both", image_size=32, log=None)
    assert data.classes == ["can", "cup", "washing_machine"]
    only = load_training_data(paths, repr="axis-angle", convention="camera", sources="real", image_size=32,
                              classes=("cup",), log=None)
    assert only.classes == ["cup"]
    with pytest.raises(InputError, match=r"data.classes: unknown class 'cupp'.*did you mean 'cup'"):
        load_training_data(paths, repr="axis-angle", convention="camera", sources="both", image_size=32,
                           classes=("cupp",), log=None)
