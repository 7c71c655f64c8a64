"""ReportConfig: the report manifest read once into typed, frozen fields."""

from __future__ import annotations

import dataclasses

import pytest

from posepipe.core.manifest import effective_manifest
from posepipe.core.registry import load
from posepipe.report.config import ReportConfig


def test_every_key_of_the_manifest_is_a_typed_field_with_its_value():
    m = effective_manifest(load("report"), {"runs": ["a", "b"], "convention": "paper", "dpi": 80, "gallery": False})
    config = ReportConfig.from_manifest(m)
    for key, value in m.items():
        assert getattr(config, key) == (tuple(value) if isinstance(value, list) else value), key
    assert config.runs == ("a", "b") and config.conventions == ["paper"] and config.dpi == 80
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.dpi = 100  # type: ignore[misc]
