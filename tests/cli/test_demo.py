"""`posepipe demo`: a second run does no stage work (README: "Running the demo again does nothing").

The demo's own chain (manifests/demo.toml's [quick] table, every stage from synth to report)
with a smaller override through `--manifest` (the demo's documented way to change its values):
one class, one model, two training steps. The second `posepipe demo --quick` must report every
step up to date and leave every file of the work directory with its bytes and mtime.
"""


import pytest

from helpers.digests import file_digest
from helpers.small_chain import cli

TINY = """[quick]
classes = ["car"]
pascal_per_class = 8
rendered_per_class = 12
size = 32
k = 4
models = ["rg"]
steps_per_epoch = 2
warmup_steps = 0
"""


def snapshot(workdir):
    """Every file below the work directory except posepipe's own bookkeeping: (mtime_ns, SHA-256)."""
    return {p.relative_to(workdir).as_posix(): (p.stat().st_mtime_ns, file_digest(p))
            for p in sorted(workdir.rglob("*")) if p.is_file() and ".posepipe" not in p.relative_to(workdir).parts}


def test_second_demo_run_does_no_stage_work(tmp_path):
    override = tmp_path / "tiny.toml"
    override.write_text(TINY)
    workdir = tmp_path / "work"
    first = cli(workdir, "demo", "--quick", "--manifest", str(override))
    assert first.exit_code == 0, first.output
    steps = [line for line in first.output.splitlines() if line.startswith("[") and ": done in" in line]
    assert len(steps) == 10, first.output  # synth x2, prepare x2, crop, jitter, dictionary, train, evaluate, report
    before = snapshot(workdir)
    assert any(name.endswith("index.html") for name in before)
    second = cli(workdir, "demo", "--quick", "--manifest", str(override))
    assert second.exit_code == 0, second.output
    ends = [line for line in second.output.splitlines() if line.startswith("[") and "]" in line and ": " in line]
    assert len(ends) == 10 and all(line.endswith(": up to date") for line in ends), second.output
    assert snapshot(workdir) == before


def test_trainings_at_once_sets_the_training_groups_width(tmp_path, monkeypatch):
    """``trainings_at_once`` of manifests/demo.toml reaches the chain as the train steps'
    ``group_jobs`` (and no other step's); the shipped [full] table trains its five models at once."""
    from posepipe.cli import demo
    from posepipe.core.parallel import Runner

    seen = []
    monkeypatch.setattr(demo, "run_chain", lambda steps, *a, **k: seen.extend(steps) or [])
    override = tmp_path / "demo.toml"
    override.write_text("[quick]\ntrainings_at_once = 3\n")
    demo.run_demo(tmp_path, True, Runner(jobs=2), lambda line: None, manifest_file=override)
    assert {s.group_jobs for s in seen if s.name == "train"} == {3} and len([s for s in seen if s.name == "train"]) == 2
    assert {s.group_jobs for s in seen if s.name != "train"} == {0}
    full = demo.demo_settings(False)
    assert full["trainings_at_once"] == len(full["models"]) == 5


def test_negative_trainings_at_once_is_one_error_line_before_any_stage(tmp_path):
    (tmp_path / "bad.toml").write_text("[quick]\ntrainings_at_once = -1\n")
    result = cli(tmp_path / "work", "demo", "--quick", "--jobs", "2", "--manifest", str(tmp_path / "bad.toml"))
    assert result.exit_code != 0
    assert result.output.strip().splitlines()[-1].startswith("posepipe: error:") and "bad.toml" in result.output
    assert "trainings_at_once must be 0" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "work" / "annotations.h5").exists()  # refused before the chain started


@pytest.mark.parametrize("table, message", [
    ("{ rg = \"ms\" }", "warm-up model ms trains a bin-delta network, model rg"),
    ("{ rg = \"rx\" }", "unknown model 'rx'"),
    ("\"re\"", "warmup_models must be a table")])
def test_bad_warmup_models_are_one_error_line_before_any_stage(tmp_path, table, message):
    (tmp_path / "bad.toml").write_text(f"[quick]\nwarmup_models = {table}\n")
    result = cli(tmp_path / "work", "demo", "--quick", "--manifest", str(tmp_path / "bad.toml"))
    assert result.exit_code != 0
    assert result.output.strip().splitlines()[-1].startswith("posepipe: error:") and "bad.toml" in result.output
    assert message in result.output and "Traceback" not in result.output
    assert not (tmp_path / "work" / "annotations.h5").exists()  # refused before the chain started


def test_a_manifest_file_replaces_the_warmup_models_table(tmp_path):
    """``warmup_models`` in a ``--manifest`` file is the whole table: it can name any model, or
    none (``{}``: the model files' warm-ups only, rg's own re epoch among them), instead of merging
    into the default's ``rg = "re"``."""
    from posepipe.cli import demo

    def rg_warmup(text):
        (tmp_path / "m.toml").write_text(f"[full]\n{text}\n")
        settings = demo.demo_settings(False, tmp_path / "m.toml")
        demo.check_settings(settings, tmp_path / "m.toml")
        trains = {v["model"]: v for name, v in demo.demo_plan(settings) if name == "train"}
        return settings["warmup_models"], trains["rg"]["loss.warmup_epochs"], trains["mg+"].get("loss.warmup_model")

    assert rg_warmup("seed = 0") == ({"rg": "re"}, 1, "ms+")
    assert rg_warmup("warmup_models = {}") == ({}, 1, "ms+")  # rg.toml: one epoch of re first
    assert rg_warmup('warmup_models = { "mg+" = "ms+", rg = "" }') == ({"mg+": "ms+", "rg": ""}, 1, "ms+")


def test_model_warmup_spends_half_the_budget_on_the_warmup_loss(tmp_path):
    """``model_warmup``: mg and mg+ train their model files' warm-up epoch (ms / ms+) first, rg
    the warm-up of ``warmup_models`` (re), in the same step budget (two epochs of half the
    steps); models without a warm-up keep one epoch of the whole budget; off, every model trains
    the budget without a warm-up."""
    from posepipe.cli import demo

    full = demo.demo_settings(False)
    assert full["warmup_models"] == {"rg": "re"}
    trains = {v["model"]: v for name, v in demo.demo_plan(full) if name == "train"}
    budget = full["steps_per_epoch"]
    for model, warm in (("mg", "ms"), ("mg+", "ms+"), ("rg", "re")):
        v = trains[model]
        assert (v["loss.warmup_model"], v["loss.warmup_epochs"], v["data.steps_per_epoch"]) == (warm, 1, budget // 2)
        assert (v["loss.warmup_epochs"] + v["epochs"]) * v["data.steps_per_epoch"] == budget
    for model in ("re", "c"):
        assert (trains[model]["loss.warmup_epochs"], trains[model]["data.steps_per_epoch"]) == (0, budget)
        assert "loss.warmup_model" not in trains[model]
    off = {v["model"]: v for name, v in demo.demo_plan({**full, "model_warmup": False}) if name == "train"}
    assert all((v["loss.warmup_epochs"], v["data.steps_per_epoch"]) == (0, budget) for v in off.values())
    # the warm-up the plan asks for is what the train stage trains: re's epoch, then rg's
    from posepipe.core.manifest import effective_manifest
    from posepipe.core.registry import load

    manifest = effective_manifest(load("train"), values=trains["rg"])
    assert (manifest["loss"]["warmup_model"], manifest["loss"]["warmup_epochs"]) == ("re", 1)


def test_every_training_of_the_demo_is_the_network_its_manifest_names():
    """The demo's backbone, its width and its input size reach every training's manifest, as
    the train stage reads them (the full demo's small_flat is narrower than its own 32)."""
    from posepipe.cli import demo
    from posepipe.core.manifest import effective_manifest
    from posepipe.core.registry import load

    full = demo.demo_settings(False)
    assert full["width"] not in (0, 32)
    for name, values in demo.demo_plan(full):
        if name == "train":
            network = effective_manifest(load("train"), values=values)["network"]
            assert (network["backbone"], network["width"], network["image_size"]) == \
                (full["backbone"], full["width"], full["size"]), values["model"]
