"""posepipe.stages.registry: the application's stage table, its chain order and its summaries."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from posepipe.cli.app import main
from posepipe.core import registry
from posepipe.core.registry import chain_order
from posepipe.stages.registry import REGISTRY

# the order `posepipe run` and `posepipe status` follow, written out: the oracle for the derived one
CHAIN = ["synth-pascal3d", "prepare-pascal3d", "synth-renderforcnn", "prepare-renderforcnn", "crop", "jitter",
         "dictionary", "train", "evaluate", "report"]


def test_the_default_registry_is_the_application_table():
    assert registry.default() is REGISTRY


def test_the_chain_is_the_order_of_the_declared_upstream_graph_and_the_rows():
    graph = {e.name: REGISTRY.load(e.name).upstream for e in REGISTRY if e.in_chain}
    assert REGISTRY.chain() == chain_order(graph) == CHAIN
    assert [e.name for e in REGISTRY if e.in_chain] == CHAIN  # the rows (the --help listing) are in chain order too
    assert REGISTRY.chain("crop") == CHAIN[:CHAIN.index("crop") + 1]


def test_the_objectnet3d_stages_are_outside_the_chain_of_posepipe_run():
    outside = [e.name for e in REGISTRY if not e.in_chain]
    assert outside == ["synth-objectnet3d", "prepare-objectnet3d"]
    result = CliRunner().invoke(main, ["run", "--until", "prepare-objectnet3d", "--workdir", "unused"])
    assert result.exit_code == 2 and "not in the chain of `posepipe run`" in result.output
    assert "posepipe prepare objectnet3d" in result.output and "Traceback" not in result.output


def test_each_row_loads_the_stage_it_names_from_its_module():
    for e in REGISTRY:
        stage = REGISTRY.load(e.name)
        assert stage.name == e.name and e.module == f"posepipe.stages.{e.name.replace('-', '_')}"
        assert not hasattr(stage, "summary")  # written once: in the row


def test_posepipe_run_follows_the_chain(tmp_path):
    from posepipe.core import executor

    seen = []

    def record(steps, workdir, **kwargs):
        seen.extend(step.name for step in steps)
        return []

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(executor, "run_chain", record)
        result = CliRunner().invoke(main, ["run", "--workdir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert seen == CHAIN


def test_posepipe_status_lists_the_stages_in_chain_order(tmp_path):
    result = CliRunner().invoke(main, ["status", "--workdir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    first_rows = [next(i for i, line in enumerate(lines) if line.startswith(" ".join(REGISTRY.entry(name).command)))
                  for name in CHAIN]
    assert first_rows == sorted(first_rows)


def test_help_shows_each_stage_summary_from_its_row():
    listing = " ".join(CliRunner().invoke(main, ["--help"], terminal_width=400).output.split())
    for e in REGISTRY:
        assert e.summary.rstrip(".") in listing, e.name
        own = CliRunner().invoke(main, [*e.command, "--help"], terminal_width=400).output
        assert e.summary in " ".join(own.split()), e.name
