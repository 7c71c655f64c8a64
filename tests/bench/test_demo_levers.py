"""bench/demo_levers.py's ``--paper-k``: each dictionary model with its model file's K, on a
dictionary of that K made beside the demo's one."""

from __future__ import annotations

import tomllib
from pathlib import Path

from helpers.bench_scripts import load_bench_script

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    return load_bench_script("demo_levers")


def _model_file_k(model: str) -> int:
    with open(ROOT / "manifests" / "models" / f"{model}.toml", "rb") as fh:
        return int(tomllib.load(fh)["loss"]["k"])


def test_model_k_is_the_model_files():
    bench = _bench()
    for model in ("c", "mg", "mg+", "ms", "mx"):
        assert bench.model_k(model) == _model_file_k(model)


def test_paper_k_makes_one_dictionary_for_each_other_k():
    bench = _bench()
    values = {"k": 16, "reduce_k": True}
    made = bench.paper_k_dictionaries(["re", "rg", "c", "mg", "mg+"], values, 16)
    assert made == [{"k": 200, "reduce_k": True, "output": "dictionary-k200.h5"}]
    assert values == {"k": 16, "reduce_k": True}  # the demo's own dictionary is left as it is
    assert bench.paper_k_dictionaries(["rg", "mg+"], values, 16) == []


def test_paper_k_trains_each_model_on_its_dictionary():
    bench = _bench()
    assert bench.paper_k_values("mg", 16) == {"loss.k": 200, "data.dictionary": "dictionary-k200.h5"}
    assert bench.paper_k_values("c", 16) == {"loss.k": 200, "data.dictionary": "dictionary-k200.h5"}
    assert bench.paper_k_values("mg+", 16) == {}  # its model file's K is the demo's
    assert bench.paper_k_values("rg", 16) == {}  # no dictionary
    assert bench.paper_k_values("mg+", 8) == {"loss.k": 16, "data.dictionary": "dictionary-k16.h5"}
