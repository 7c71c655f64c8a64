"""posepipe.cli.flags: command-line values take the manifest's types (lists, --set KEY=VALUE)."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from posepipe.cli.app import main
from posepipe.core import registry
from posepipe.core.errors import InputError, ManifestError


def test_flag_of_wrong_type(toy, workdir):
    result = CliRunner().invoke(main, ["toy", "source", "--workdir", str(workdir), "--count", "many"])
    assert result.exit_code == 2
    assert "--count expects a int" in result.output


def test_list_flags_take_the_element_type():
    from posepipe.cli.flags import convert_flag

    assert convert_flag("1,2", [0.5], "--x") == [1.0, 2.0]
    assert convert_flag("32,16", [], "--w") == [32, 16]
    assert convert_flag("car,chair", [], "--c") == ["car", "chair"]
    assert convert_flag("0.5", 1.0, "--f") == 0.5
    with pytest.raises(ManifestError):
        convert_flag("x", 1, "--n")


def test_set_flags_take_the_train_defaults_types():
    from posepipe.cli.flags import parse_sets

    values = parse_sets(registry.load("train"), ["epochs=3", "network.backbone=small", "network.head_widths=32,16"])
    assert values == {"epochs": 3, "network.backbone": "small", "network.head_widths": [32, 16]}
    # a key that takes a word or a bool: true / false in any case are bools, other words stay words
    for text, value in (("false", False), ("True", True), ("auto", "auto")):
        assert parse_sets(registry.load("train"), [f"data.preload={text}"]) == {"data.preload": value}
    # a key that takes a word or a number (data.workers = "auto" | N): digits are a number
    for text, value in (("8", 8), ("0", 0), ("auto", "auto")):
        assert parse_sets(registry.load("train"), [f"data.workers={text}"]) == {"data.workers": value}
    with pytest.raises(InputError, match="KEY=VALUE"):
        parse_sets(registry.load("train"), ["epochs"])


def test_the_workers_flag_is_a_count_or_auto(tmp_path):
    """``--workers 8`` is the number 8 in the manifest, ``--workers auto`` the word; another word
    is one error line."""
    import json

    args = ["train", "mg", "--workdir", str(tmp_path), "--show-manifest"]
    for text, value in (("8", 8), ("auto", "auto")):
        shown = CliRunner().invoke(main, args + ["--workers", text])
        assert shown.exit_code == 0, shown.output
        manifest = json.loads(shown.output[:shown.output.rindex("}") + 1][shown.output.index("{"):])
        assert manifest["data"]["workers"] == value
    bad = CliRunner().invoke(main, args + ["--workers", "many"])
    assert bad.exit_code == 2
    assert bad.output.strip().splitlines()[-1] == \
        'posepipe: error: manifest: data.workers must be a number of processes or "auto", got \'many\''

