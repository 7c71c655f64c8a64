"""``posepipe status`` on a work directory of ObjectNet3D: the command that would redo an output
made with other keys is its own (``posepipe run`` follows Pascal3D+'s chain), and Pascal3D+'s
synth and prepare are another data set's stages there."""

from __future__ import annotations

from click.testing import CliRunner

from posepipe.cli.app import main, redo_command
from posepipe.core import registry
from posepipe.core.executor import execute_stage


def _line(output: str, start: str) -> str:
    return next(line for line in output.splitlines() if line.startswith(start))


def test_redo_command_follows_the_chain_posepipe_run_runs():
    crop, synth = registry.default().entry("crop"), registry.default().entry("synth-objectnet3d")
    assert redo_command(crop, "pascal3d") == "posepipe run" and redo_command(crop, None) == "posepipe run"
    assert redo_command(crop, "objectnet3d") == "posepipe crop"
    assert redo_command(synth, "objectnet3d") == "posepipe synth objectnet3d"
    assert redo_command(synth, None) == "posepipe synth objectnet3d"  # not a stage of `posepipe run`


def test_status_on_an_objectnet3d_work_directory(tmp_path):
    workdir = tmp_path / "work"
    execute_stage("synth-objectnet3d", workdir, {"images": 3, "classes": ["bottle", "cup"]})
    before = CliRunner().invoke(main, ["status", "--workdir", str(workdir)])
    assert before.exit_code == 0, before.output
    line = _line(before.output, "synth objectnet3d")
    assert "`posepipe synth objectnet3d` would redo it" in line and "posepipe run" not in line
    assert "other data set" not in _line(before.output, "synth pascal3d")  # no annotations.h5 yet
    execute_stage("prepare-objectnet3d", workdir, {})
    status = CliRunner().invoke(main, ["status", "--workdir", str(workdir)])
    assert status.exit_code == 0, status.output
    for start in ("synth pascal3d", "prepare pascal3d"):
        line = _line(status.output, start)
        assert "other data set" in line and "annotations.h5 holds objectnet3d" in line, line
    assert "up to date" in _line(status.output, "prepare objectnet3d")
    assert "posepipe run" not in status.output
