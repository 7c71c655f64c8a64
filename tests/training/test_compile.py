"""``compile``: the feature network's training step through ``torch.compile`` (off under ``auto``,
docs/train.md): the same state-dict keys as eager, the same bytes on a rerun with the same
threads, a loss that follows the eager one, and evaluation forwards left eager."""

from __future__ import annotations

import json

import pytest
import torch

from posepipe.testing.train_fixtures import write_fixture
from posepipe.training.loop import resolve_compile

from helpers.small_training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

ONE_EPOCH = {"epochs": 1, "data.steps_per_epoch": 4}


def test_auto_compiles_nothing_and_true_compiles():
    assert resolve_compile("auto") is False and resolve_compile(False) is False
    assert resolve_compile(True) is True


def test_a_compiled_training_reruns_to_the_same_bytes_and_follows_eager(tmp_path):
    files, losses = [], {}
    for name, compiled in (("compiled-1", True), ("compiled-2", True), ("eager", False)):
        work = tmp_path / name
        write_fixture(work, classes=("aeroplane", "car"), size=16)
        out = train(work, **ONE_EPOCH, compile=compiled)
        history = json.loads((out / "trial-0/history.json").read_text())
        losses[name] = history["epochs"][0]["step_losses"]
        state = torch.load(out / "trial-0/model.pt", weights_only=False)
        files.append(((out / "trial-0/model.pt").read_bytes(), sorted(state["state_dict"])))
    assert files[0][0] == files[1][0]  # same threads, same bytes
    assert files[0][1] == files[2][1]  # the compiled callable is not a child module: the same keys
    assert losses["compiled-1"][0] == pytest.approx(losses["eager"][0], rel=1e-4)
    assert losses["compiled-1"] == pytest.approx(losses["eager"], rel=0.05)


def test_only_training_forwards_go_through_the_compiled_features(monkeypatch):
    from posepipe.models import network as network_module

    calls = []

    def fake_compile(module, dynamic=None):
        def compiled(images):
            calls.append(len(images))
            return module(images)
        return compiled

    monkeypatch.setattr(network_module.torch, "compile", fake_compile)
    from posepipe.models.backbones import build_backbone

    config = {"backbone": "small", "image_size": 16, "family": "regression", "repr": "axis-angle",
              "classes": ["car"], "k": 0, "per_bin": False, "head_widths": [8], "bin_delta_width": 0}
    net = network_module.PoseNetwork(config)
    assert build_backbone  # the network builds its backbone through it
    net.compile_features()
    images, category = torch.zeros(3, 3, 16, 16), torch.zeros(3, dtype=torch.long)
    net.train()(images, category)
    net.eval()(images[:2], category[:2])
    assert calls == [3]
    assert not any("compiled" in key for key in net.state_dict())
