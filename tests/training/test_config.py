"""TrainConfig: the train manifest read once into typed, frozen fields, checked across keys, and
recording the manifest it was built from as it was."""

from __future__ import annotations

import dataclasses
import json

import pytest

from posepipe.core.errors import InputError
from posepipe.stages.train import defaults
from posepipe.training.config import TrainConfig

# keys of the manifest that are the stage's inputs (files), not settings of the computation
INPUT_PATHS = ("data.rendered", "data.jitter", "data.annotations", "data.dictionary", "monitor.crops")


def leaves(node: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in node.items():
        out.update(leaves(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def manifest(model: str = "mg+", **dotted) -> dict:
    m = defaults({"model": model})
    for key, value in dotted.items():
        *tables, last = key.split("__")
        node = m
        for table in tables:
            node = node[table]
        node[last] = value
    return m


# a valid value other than the default for each string setting of mg+
OTHER_TEXT = {"repr": "quaternion", "convention": "paper", "name": "again", "device": "cpu", "precision": "fp32",
              "data.sources": "real", "network.backbone": "small", "network.pretrained": "none",
              "network.weights": "w.pt", "network.batch_statistics": "category", "loss.gamma": "dictionary",
              "loss.warmup_model": "mg+",
              "optim.name": "adamw", "optim.schedule": "cosine", "data.workers": 47, "compile": True}
OTHER_LIST = {"data.classes": ["car"], "network.head_widths": [8, 4], "monitor.splits": ["train"]}
# numbers with a rule of their own: a width is a multiple of 8 (network.backbone is small here)
OTHER_NUMBER = {"network.width": 48}


def other(dotted: str, value):
    """A value of ``dotted`` other than its default ``value`` (and than every other number's)."""
    shift = sum(map(ord, dotted)) % 97  # a different number for each key
    if dotted in OTHER_NUMBER:
        return OTHER_NUMBER[dotted]
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 7 + shift
    if isinstance(value, float):
        return value * 1.5 + 0.25 + shift / 64
    if isinstance(value, list):
        return OTHER_LIST[dotted]
    return OTHER_TEXT.get(dotted, True if dotted == "data.preload" else value)


def test_every_setting_of_the_manifest_is_a_typed_field_with_its_value():
    m = defaults({"model": "mg+"})
    settings = {k: v for k, v in leaves(m).items() if k not in INPUT_PATHS and k != "model"}
    changed = {k.replace(".", "__"): other(k, v) for k, v in settings.items()}
    numbers = [v for v in changed.values() if not isinstance(v, (bool, str, list))]
    assert len(set(numbers)) == len(numbers)
    config = TrainConfig.from_manifest(manifest("mg+", **changed))
    for dotted, default in settings.items():
        value = other(dotted, default)
        assert value != default, dotted
        field = config
        for part in dotted.split("."):
            field = getattr(field, part)
        assert field == (tuple(value) if isinstance(value, list) else value), dotted
        assert type(field) is (tuple if isinstance(value, list) else type(value)), dotted
    assert config.model == "mg+"


def test_the_recorded_manifest_is_the_effective_one_and_the_config_is_frozen():
    m = manifest("mg+", optim__lr=3e-3, data__classes=["car"], monitor__splits=["val"])
    config = TrainConfig.from_manifest(m)
    assert json.dumps(config.recorded(), sort_keys=True) == json.dumps(m, sort_keys=True)
    config.recorded()["optim"]["lr"] = 1.0  # a fresh copy each time: the config keeps what it read
    assert config.recorded()["optim"]["lr"] == 3e-3 == config.optim.lr
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.optim.lr = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.epochs = 3  # type: ignore[misc]


@pytest.mark.parametrize("model, dotted, message", [
    ("mr", {"repr": "quaternion"}, r"model mr is defined for axis-angle only \(it uses the exponential map\)"),
    ("mg+", {"loss__warmup_model": "re"}, r"warm-up model re trains a regression network, model mg\+ a "
                                          r"bin-delta-per-bin one"),
    ("mx", {"loss__gamma": "rule"}, r"loss.gamma must be a number or \"dictionary\".*got 'rule'"),
    ("mg", {"network__head_widths": [16, 0]}, r"network.head_widths must be positive integers, got \[16, 0\]"),
    ("mg", {"network__width": 16}, r"network.width is a setting of the small and small_flat networks, not of "
                                   r"resnet50"),
    ("mg", {"network__backbone": "small_flat", "network__width": 20},
     r"network.width must be a multiple of 8 \(GroupNorm's groups\), got 20"),
    ("mg", {"monitor__splits": ["dev"]}, r"monitor.splits: unknown split 'dev'"),
    ("mg", {"loss__k": 1}, r"model mg needs loss.k >= 2 key poses"),
])
def test_rules_across_keys_are_one_line_errors_naming_the_manifest(model, dotted, message):
    with pytest.raises(InputError, match=message) as err:
        TrainConfig.from_manifest(manifest(model, **dotted))
    assert err.value.path == "manifest" and "\n" not in err.value.line()


def test_what_the_loop_derives_from_the_model():
    mg, rg, mx = (TrainConfig.from_manifest(defaults({"model": m})) for m in ("mg+", "rg", "mx"))
    assert (mg.key_poses, rg.key_poses) == (16, 0)
    assert TrainConfig.from_manifest(manifest("rg", loss__k=1)).key_poses == 0  # no dictionary: K unused
    assert mx.soft_labels and not mg.soft_labels and not rg.soft_labels
    # a warm-up model with soft labels makes the run read them too
    assert TrainConfig.from_manifest(manifest("mg", loss__warmup_model="mx", loss__warmup_epochs=1)).soft_labels
    small = TrainConfig.from_manifest(manifest("rg", network__backbone="small"))
    assert small.network.input_size == 64
    assert TrainConfig.from_manifest(manifest("rg", network__image_size=32)).network.input_size == 32
    assert mg.data.preloads(1 << 20) and not mg.data.preloads(mg.data.preload_max_mb * (1 << 20) + 1)
    assert not dataclasses.replace(mg.data, preload=False).preloads(0)
