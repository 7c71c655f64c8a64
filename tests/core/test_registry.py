"""posepipe.core.registry: the default chain of the ten stages; a registry swapped in for a test and restored."""

from __future__ import annotations

import pytest

from posepipe.core import registry
from posepipe.core.errors import InputError


def test_registry_is_swapped_and_restored(toy):
    assert "toy-source" in registry.current() and "toy-source" not in registry.default()
    assert registry.load("toy-source") is toy.TOY_SOURCE  # an in-memory stage, no import
    only = toy.toy_registry(only=True)
    with registry.use_registry(only):
        assert registry.chain() == ["toy-source", "toy-square"]
        assert registry.chain("toy-source") == ["toy-source"]
        with pytest.raises(InputError, match="did you mean 'toy-square'"):
            registry.entry("toy-squar")
    assert registry.chain()[:len(registry.default().chain())] == registry.default().chain()
    with pytest.raises(ValueError, match="twice"):
        registry.default().with_entries(registry.default().entries[0])


def test_default_registry_is_the_chain_of_the_ten_stages():
    assert registry.default().chain() == ["synth-pascal3d", "prepare-pascal3d", "synth-renderforcnn",
                                        "prepare-renderforcnn", "crop", "jitter", "dictionary", "train",
                                        "evaluate", "report"]
    assert registry.current() is registry.default()
