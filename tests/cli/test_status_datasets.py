"""``posepipe status`` and ``posepipe run`` on a work directory of ObjectNet3D: ``run`` follows its
chain (synth objectnet3d and prepare objectnet3d in place of Pascal3D+'s), the command that would
redo an output made with other keys names it, and Pascal3D+'s synth and prepare are another data
set's stages there."""

from __future__ import annotations

from click.testing import CliRunner

from posepipe.cli.app import dataset_chain, main, redo_command
from posepipe.core import registry
from posepipe.core.executor import execute_stage


def _line(output: str, start: str) -> str:
    return next(line for line in output.splitlines() if line.startswith(start))


def test_redo_command_follows_the_chain_posepipe_run_runs():
    entry = registry.default().entry
    crop, synth, synth_pascal = entry("crop"), entry("synth-objectnet3d"), entry("synth-pascal3d")
    assert redo_command(crop, "pascal3d") == "posepipe run" and redo_command(crop, None) == "posepipe run"
    assert redo_command(crop, "objectnet3d") == "posepipe run"
    assert redo_command(synth, "objectnet3d") == "posepipe run"
    assert redo_command(synth, None) == "posepipe synth objectnet3d"  # a new work directory runs Pascal3D+'s
    assert redo_command(synth_pascal, "objectnet3d") == "posepipe synth pascal3d"


def test_the_chain_of_each_data_set():
    pascal, objectnet3d = dataset_chain("pascal3d"), dataset_chain("objectnet3d")
    assert pascal[:2] == ["synth-pascal3d", "prepare-pascal3d"]
    assert objectnet3d[:2] == ["synth-objectnet3d", "prepare-objectnet3d"] and objectnet3d[2:] == pascal[2:]
    assert dataset_chain("objectnet3d", "prepare-objectnet3d") == ["synth-objectnet3d", "prepare-objectnet3d"]
    assert dataset_chain("objectnet3d", "crop")[-1] == "crop" and "prepare-pascal3d" not in dataset_chain(
        "objectnet3d", "crop")


def test_run_on_objectnet3d_runs_its_own_synth_and_prepare(tmp_path):
    workdir = tmp_path / "work"
    result = CliRunner().invoke(main, ["run", "--workdir", str(workdir), "--dataset", "objectnet3d", "--jobs", "1",
                                       "--until", "prepare-objectnet3d"])
    assert result.exit_code == 0, result.output
    assert "synth-objectnet3d" in result.output and "prepare-objectnet3d" in result.output
    assert (workdir / "data" / "objectnet3d").is_dir() and not (workdir / "data" / "pascal3d").exists()
    # the work directory's data set is then the default, and a rerun does nothing
    again = CliRunner().invoke(main, ["run", "--workdir", str(workdir), "--jobs", "1", "--until",
                                      "prepare-objectnet3d"])
    assert again.exit_code == 0 and again.output.count("up to date") == 2, again.output
    other = CliRunner().invoke(main, ["run", "--workdir", str(workdir), "--dataset", "pascal3d"])
    assert other.exit_code == 2 and "annotations.h5: holds objectnet3d, not pascal3d" in other.output, other.output
    pascal_stage = CliRunner().invoke(main, ["run", "--workdir", str(workdir), "--until", "prepare-pascal3d"])
    assert pascal_stage.exit_code == 2 and "name 'prepare-objectnet3d' instead" in pascal_stage.output
    assert not (workdir / "data" / "pascal3d").exists()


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
