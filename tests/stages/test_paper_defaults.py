"""The paper's defaults: one shared dictionary, the paper's gamma rule for M_X / M_X+,
warm-up with M_S+'s own alpha, one Adam and one schedule across warm-up and the model's epochs."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.testing.train_fixtures import write_fixture

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

SMALL = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16],
         "network.bin_delta_width": 8, "epochs": 1, "data.steps_per_epoch": 2, "data.workers": 0,
         "device": "cpu", "loss.k": 4}


@pytest.fixture
def workdir(tmp_path):
    write_fixture(tmp_path, dictionary=False)
    return tmp_path


def _rule(centers) -> float:
    """0.5 / min_{i != j} ||z_i - z_j||^2, by brute force (the paper's formula)."""
    c = np.asarray(centers, dtype=np.float64)
    d2 = [np.sum((c[i] - c[j]) ** 2) for i in range(len(c)) for j in range(len(c)) if i != j]
    return 0.5 / min(d2)


def test_dictionary_default_is_one_shared_dictionary_with_the_rule_gamma(workdir):
    from posepipe.core.manifest import manifest_dir, read_toml

    assert read_toml(manifest_dir() / "dictionary.toml")["per_class"] is False
    result = execute_stage("dictionary", workdir, {"k": 4, "n_init": 1, "label": []})
    with h5py.File(result.output, "r") as fh:
        assert [k for k in fh if not k.startswith("_")] == ["shared"] and fh.attrs["per_class"] == False  # noqa: E712
        g = fh["shared"]
        assert g.attrs["gamma"] == pytest.approx(_rule(g["centers"][()]), rel=1e-9)
        assert g["rendered/index"].shape == (24,)  # both classes' samples in the one dictionary
    per_class = execute_stage("dictionary", workdir, {"k": 4, "n_init": 1, "label": [], "per_class": True})
    with h5py.File(per_class.output, "r") as fh:
        assert sorted(k for k in fh if not k.startswith("_")) == ["aeroplane", "car"]


def test_mx_defaults_are_the_papers():
    from posepipe.stages.train import defaults

    mx, mxp, mg = defaults({"model": "mx"}), defaults({"model": "mxp"}), defaults({"model": "mg+"})
    assert mx["loss"]["gamma"] == "dictionary" and mx["loss"]["k"] == 16
    assert defaults({"model": "mx+"})["loss"]["gamma"] == "dictionary"
    assert mxp["loss"]["gamma"] == 10.0 and mxp["loss"]["k"] == 100
    for model, warm in (("mx", "ms"), ("mx+", "ms+"), ("mxp", "ms"), ("mxp+", "ms+"), ("mg+", "ms+")):
        m = defaults({"model": model})
        assert (m["loss"]["warmup_model"], m["loss"]["warmup_epochs"], m["loss"]["warmup_alpha"]) == (warm, 1, 1.0)
    assert mg["loss"]["alpha"] == 10.0 and mg["optim"]["restart_per_phase"] is False


def test_train_takes_the_dictionarys_rule_gamma_and_refuses_another(workdir):
    execute_stage("dictionary", workdir, {"k": 4, "n_init": 1, "label": []})
    values = {"model": "mx", **SMALL, "data.sources": "rendered", "loss.gamma": "dictionary"}
    result = execute_stage("train", workdir, values=values)
    assert json.loads((Path(result.output) / "run.json").read_text())["manifest"]["loss"]["gamma"] == "dictionary"
    # a stored gamma that is not the rule of the stored centres is refused, naming both
    with h5py.File(workdir / "dictionary.h5", "a") as fh:
        rule = float(fh["shared"].attrs["gamma"])
        fh["shared"].attrs["gamma"] = 10.0
    with pytest.raises(InputError, match="not the paper's rule") as err:
        execute_stage("train", workdir, values={**values, "name": "again"})
    assert f"{rule:g}" in str(err.value)
    with pytest.raises(InputError, match="loss.gamma"):
        execute_stage("train", workdir, values={**values, "loss.gamma": "rule"})


def test_warmup_uses_its_own_alpha():
    from posepipe.stages.train import defaults
    from posepipe.training.config import TrainConfig
    from posepipe.training.loop import phase_loss, phases

    m = TrainConfig.from_manifest(defaults({"model": "mg+"}))
    plan = phases(m)
    assert [p.model for p in plan] == ["ms+", "mg+"]
    assert phase_loss(m, plan[0]) == {"alpha": 1.0} and phase_loss(m, plan[1]) == {"alpha": 10.0}


def test_one_adam_and_one_schedule_across_phases_by_default_restart_as_option():
    from dataclasses import replace

    from posepipe.stages.train import defaults
    from posepipe.training.config import TrainConfig
    from posepipe.training.loop import phase_schedule, phases

    m = replace(TrainConfig.from_manifest(defaults({"model": "mg+"})), epochs=2)
    plan = phases(m)
    got = [phase_schedule(m.optim, plan, e) for e in range(3)]
    assert [g[0] for g in got] == [True, False, False]  # one optimiser, made once
    assert [g[1] for g in got] == pytest.approx([1e-4, 1e-5, 1e-6])
    restart = replace(m.optim, restart_per_phase=True)
    got = [phase_schedule(restart, plan, e) for e in range(3)]
    assert [g[0] for g in got] == [True, True, False]
    assert [g[1] for g in got] == pytest.approx([1e-4, 1e-4, 1e-5])


def test_training_history_follows_one_schedule(workdir):
    """mg with its warm-up: lr decays across the phase boundary, warm-up loss with alpha 1."""
    execute_stage("dictionary", workdir, {"k": 4, "n_init": 1, "label": []})
    values = {"model": "mg", **SMALL, "data.sources": "rendered", "epochs": 2}
    run = Path(execute_stage("train", workdir, values=values).output)
    history = json.loads((run / "trial-0" / "history.json").read_text())["epochs"]
    assert [e["model"] for e in history] == ["ms", "mg", "mg"]
    assert [e["lr"] for e in history] == pytest.approx([1e-4, 1e-5, 1e-6])
    restart = Path(execute_stage("train", workdir, values={**values, "optim.restart_per_phase": True,
                                                           "name": "restart"}).output)
    history = json.loads((restart / "trial-0" / "history.json").read_text())["epochs"]
    assert [e["lr"] for e in history] == pytest.approx([1e-4, 1e-4, 1e-5])


def test_show_manifest_prints_the_effective_manifest_without_training(tmp_path):
    from click.testing import CliRunner

    from posepipe.cli.app import main

    result = CliRunner().invoke(main, ["train", "mx+", "--workdir", str(tmp_path), "--show-manifest", "--lr", "3e-4"])
    assert result.exit_code == 0, result.output
    text = result.output
    shown = json.loads(text[text.index("{"):text.rindex("}") + 1])
    assert shown["model"] == "mx+" and shown["optim"]["lr"] == 3e-4 and shown["loss"]["gamma"] == "dictionary"
    assert shown["loss"]["k"] == 16 and shown["loss"]["alpha"] == 10.0 and shown["network"]["pretrained"] == "auto"
    assert "torchvision weights IMAGENET1K_V1" in text
    assert text.strip().splitlines()[-1].endswith("runs/mx+-axis-angle")
    assert not (tmp_path / "runs").exists()


def test_evaluate_and_report_show_both_conventions_by_default(tmp_path, monkeypatch):
    from posepipe.stages import evaluate as evaluate_stage

    from helpers.evaluate_workdir import FakePredictor, make_workdir
    from helpers.markdown import table_rows

    monkeypatch.setattr(evaluate_stage, "PREDICTOR_LOADER", FakePredictor)
    workdir = make_workdir(tmp_path, trials=1)
    result = execute_stage("evaluate", workdir, {"run": "fake"})  # no --convention
    metrics = json.loads((Path(result.output) / "metrics.json").read_text())
    assert list(metrics["metrics"]) == ["camera", "paper"]
    # the terminal summary: one table, each metric in both conventions, next to each other
    lines = result.summary.splitlines()
    assert "camera and paper conventions side by side" in lines[0]
    rows = [line for line in lines if line.lstrip("| ").startswith(("MedErr", "Acc"))]
    assert [("camera" in r, "paper" in r) for r in rows[:2]] == [(True, False), (False, True)]
    execute_stage("report", workdir)
    md = (workdir / "report" / "report.md").read_text()
    both = table_rows(md, "MedErr, mean over categories: camera and paper's conventions side by side")
    mean = {c: metrics["metrics"][c]["mean"]["MedErr"]["mean"] for c in ("camera", "paper")}
    assert both["fake (M_G+)"][2:4] == [f"{mean['camera']:.2f}", f"{mean['paper']:.2f}"]
    assert mean["camera"] != mean["paper"]
    # the paper's numbers stand beside our paper-convention row, never a camera row alone
    start = md.index("**MedErr: measured here in both conventions")
    side = md[start:md.index("\n**", start + 10)]
    assert "camera convention (the truth)" in side and "paper's convention (comparable" in side
    assert "MedErr: measured here (camera" not in md


def test_cpu_recipe_flags_set_their_manifest_keys(tmp_path):
    from click.testing import CliRunner

    from posepipe.cli.app import main

    result = CliRunner().invoke(main, ["train", "mg+", "--workdir", str(tmp_path), "--show-manifest",
                                       "--optimizer", "adamw", "--weight-decay", "0.05", "--lr-decay", "0.5",
                                       "--warmup-steps", "7", "--warmup-epochs", "2"])
    assert result.exit_code == 0, result.output
    text = result.output
    shown = json.loads(text[text.index("{"):text.rindex("}") + 1])
    assert shown["optim"]["name"] == "adamw" and shown["optim"]["weight_decay"] == 0.05
    assert shown["optim"]["lr_decay"] == 0.5 and shown["optim"]["warmup_steps"] == 7
    assert shown["loss"]["warmup_epochs"] == 2
    bad = CliRunner().invoke(main, ["train", "mg+", "--workdir", str(tmp_path), "--optimizer", "sgd"])
    assert bad.exit_code != 0 and "sgd" in bad.output
