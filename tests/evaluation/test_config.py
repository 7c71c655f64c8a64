"""EvaluateConfig: the evaluate manifest read once into typed, frozen fields."""

from __future__ import annotations

import dataclasses

import pytest

from posepipe.core.manifest import effective_manifest
from posepipe.core.registry import load
from posepipe.evaluation.config import EvaluateConfig


def leaves(node: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in node.items():
        out.update(leaves(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def test_every_key_of_the_manifest_is_a_typed_field_with_its_value():
    m = effective_manifest(load("evaluate"), {"run": "mg+-axis-angle", "detections.avp_bins": [8, 4]})
    config = EvaluateConfig.from_manifest(m)
    for dotted, value in leaves(m).items():
        field = config
        for part in dotted.split("."):
            field = getattr(field, part)
        assert field == (tuple(value) if isinstance(value, list) else value), dotted
    assert config.detections.avp_bins == (8, 4) and config.run == "mg+-axis-angle"
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.split = "val"  # type: ignore[misc]


@pytest.mark.parametrize("choice, conventions", [("both", ["camera", "paper"]), ("paper", ["paper"]),
                                                 ("camera", ["camera"])])
def test_the_conventions_scored(choice, conventions):
    m = effective_manifest(load("evaluate"), {"convention": choice})
    assert EvaluateConfig.from_manifest(m).conventions == conventions
