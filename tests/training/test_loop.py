"""The training step without needless waits for the GPU: nothing of a step is read back to the
host (tested on the CPU with tensors that stand for device ones), the step values are read every
``READ_EVERY`` steps without changing a byte of the history, and one DataLoader with
persistent workers serves a trial."""

from __future__ import annotations

import json

import pytest
import torch

from posepipe.testing.train_fixtures import write_fixture
from posepipe.training import loop

from helpers.device_reads import DeviceRead, DeviceTensor, on_device
from helpers.small_training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.fixture
def batches_on_the_device(monkeypatch):
    """Every tensor the loop copies to its device becomes a :class:`DeviceTensor`, and the one
    place meant to read (``StepValues.read``, every READ_EVERY steps and at an epoch's end) may."""
    monkeypatch.setattr(loop, "host_to_device", lambda tensor, device: on_device(tensor))
    read = loop.StepValues.read

    def allowed_read(self):
        assert all(isinstance(t, DeviceTensor) for t in self.loss_sums)  # the values did stay on the device
        with DeviceTensor.reading():
            return read(self)

    monkeypatch.setattr(loop.StepValues, "read", allowed_read)


@pytest.mark.parametrize("sets", [{"data.preload": True},
                                  {"data.preload": False, "augment.shift": 2, "augment.brightness": 0.2,
                                   "augment.contrast": 0.2, "augment.saturation": 0.2}],
                         ids=["preloaded", "streamed-augmented"])
def test_a_training_step_reads_nothing_back_from_the_device(tmp_path, batches_on_the_device, sets):
    """The whole step (layout, forward, losses, training error, backward, optimiser step) runs on
    tensors that raise on any read to the host; the run finishes and its history is whole."""
    write_fixture(tmp_path, classes=("aeroplane", "car", "chair"), size=16)
    out = train(tmp_path, **sets)
    epochs = json.loads((out / "trial-0/history.json").read_text())["epochs"]
    assert [len(e["step_losses"]) for e in epochs] == [3, 3]
    assert all(len(e["step_train_errors_deg"]) == 3 for e in epochs)


def test_the_trap_sees_a_read_in_the_step(tmp_path, batches_on_the_device, monkeypatch):
    """The check above fails where the step reads: a loss read at every step, as before."""
    write_fixture(tmp_path, classes=("aeroplane", "car"), size=16)
    add = loop.StepValues.add
    monkeypatch.setattr(loop.StepValues, "add", lambda self, loss, pred, true: (float(loss), add(self, loss, pred,
                                                                                                 true)))
    with pytest.raises(DeviceRead, match="__float__"):
        train(tmp_path)


def test_the_history_does_not_depend_on_how_often_the_step_values_are_read(tmp_path, monkeypatch):
    """Read after every step (as before the values stayed on the device) or every 2 steps and at
    the epoch's end: the same history.json and model.pt, byte for byte."""
    files = {}
    for every in (1, 2, loop.READ_EVERY):
        monkeypatch.setattr(loop, "READ_EVERY", every)
        work = tmp_path / str(every)
        write_fixture(work, classes=("aeroplane", "car"), size=16)
        out = train(work, **{"data.steps_per_epoch": 5})
        files[every] = [(out / name).read_bytes() for name in ("trial-0/history.json", "trial-0/model.pt")]
    assert files[1] == files[2] == files[loop.READ_EVERY]


def test_one_dataloader_with_persistent_workers_serves_every_epoch(tmp_path, monkeypatch):
    """Streamed batches: one DataLoader a trial, its workers persistent across epochs, each
    worker's OpenCV on one thread; the same model as reading in the training process."""
    import cv2

    made = []
    real = torch.utils.data.DataLoader

    def counting(*args, **kwargs):
        made.append(kwargs)
        return real(*args, **kwargs)

    write_fixture(tmp_path / "streamed", classes=("aeroplane", "car"), size=16)
    write_fixture(tmp_path / "in-process", classes=("aeroplane", "car"), size=16)
    monkeypatch.setattr(torch.utils.data, "DataLoader", counting)
    streamed = train(tmp_path / "streamed", **{"data.preload": False, "data.workers": 1, "epochs": 3})
    assert len(made) == 1 and made[0]["persistent_workers"] and made[0]["num_workers"] == 1
    assert made[0]["prefetch_factor"] == 2 and made[0]["pin_memory"] is False  # pinned only for CUDA
    in_process = train(tmp_path / "in-process", **{"data.preload": False, "data.workers": 0, "epochs": 3})
    assert (streamed / "trial-0/model.pt").read_bytes() == (in_process / "trial-0/model.pt").read_bytes()
    threads = cv2.getNumThreads()
    try:
        made[0]["worker_init_fn"](0)
        assert cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(threads)
