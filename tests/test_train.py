"""The train stage on tiny synthetic inputs: every model, cache, determinism, bad input, CLI."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage, plan_stage
from posepipe.core.registry import load
from posepipe.testing.train_fixtures import write_fixture

from posepipe.models.losses import AXIS_ANGLE_ONLY, MODELS

SMALL = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16],
         "network.bin_delta_width": 8, "epochs": 1, "data.steps_per_epoch": 2, "data.workers": 0,
         "device": "cpu", "loss.k": 4}


def values(model, **extra):
    v = {"model": model, **SMALL}
    v.update({k.replace("__", "."): val for k, val in extra.items()})
    return v


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest.py


@pytest.fixture
def workdir(tmp_path):
    write_fixture(tmp_path)
    return tmp_path


@pytest.mark.parametrize("model", MODELS)
def test_every_model_trains_and_writes_its_run(workdir, model):
    # the fixture's dictionary has gamma 10, not the rule gamma mx / mx+ take by default
    result = execute_stage("train", workdir, values=values(model, **({"loss__gamma": 10.0} if model in ("mx", "mx+")
                                                                     else {})))
    run = Path(result.output)
    assert run == workdir / "runs" / f"{model}-axis-angle"
    info = json.loads((run / "run.json").read_text())
    assert info["model"] == model and info["convention"] == "camera" and info["classes"] == ["aeroplane", "car"]
    assert info["image_size"] == 16 and info["backbone"] == "small"
    history = json.loads((run / "trial-0" / "history.json").read_text())["epochs"]
    warm = {"mg": "ms", "mg+": "ms+", "mr": "ms", "mr+": "ms+", "mx": "ms", "mx+": "ms+", "mxp": "ms", "mxp+": "ms+"}
    assert [e["model"] for e in history] == ([warm[model]] if model in warm else []) + [model]
    assert all(np.isfinite(e["loss"]) for e in history)
    # one Adam, one schedule across warm-up and the model's epochs (the released code)
    assert [e["lr"] for e in history] == pytest.approx([1e-4 * 0.1 ** i for i in range(len(history))])
    for name in ("model.pt", "manifest.json", f"checkpoint-epoch{len(history)}.pt"):
        assert (run / "trial-0" / name).is_file()


def test_quaternion_models_train(workdir):
    for model in ("re", "rg", "mg", "mg+"):
        write_fixture(workdir, repr="quaternion")
        result = execute_stage("train", workdir, values=values(model, repr="quaternion", data__steps_per_epoch=1))
        assert result.output.name == f"{model}-quaternion"


def test_rerun_does_nothing_and_changes_rerun(workdir):
    v = values("mg")
    assert not execute_stage("train", workdir, values=v).skipped
    again = execute_stage("train", workdir, values=v)
    assert again.skipped
    plan = plan_stage("train", workdir, {**v, "optim.lr": 1e-3})
    assert "changed manifest key optim.lr" in plan.reasons


def test_same_seed_same_bytes_other_seed_other_model(tmp_path):
    outputs = []
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        write_fixture(tmp_path / name)
        v = values("mg+", seed=seed, trials=2, epochs=1)
        outputs.append(Path(execute_stage("train", tmp_path / name, values=v).output))
    a, b, c = outputs
    for rel in ("run.json", "trial-0/model.pt", "trial-1/model.pt", "trial-0/history.json",
                "trial-1/checkpoint-epoch2.pt", "trial-0/manifest.json"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "trial-0/model.pt").read_bytes() != (c / "trial-0/model.pt").read_bytes()
    assert (a / "trial-0/model.pt").read_bytes() != (a / "trial-1/model.pt").read_bytes()  # trials differ


def test_run_name_and_instances(workdir):
    stage = load("train")
    execute_stage("train", workdir, values=values("rg", name="small"))
    assert (workdir / "runs" / "rg-axis-angle-small" / "run.json").is_file()
    listed = stage.instances(workdir)
    assert listed and listed[0]["model"] == "rg" and listed[0]["name"] == "small"
    assert plan_stage(stage, workdir, listed[0]).up_to_date


def test_model_manifests_hold_the_papers_hyper_parameters():
    defaults = load("train").defaults
    assert defaults({"model": "mg"})["loss"]["k"] == 200 and defaults({"model": "mg"})["loss"]["alpha"] == 1.0
    mgp = defaults({"model": "mg+"})
    assert (mgp["loss"]["k"], mgp["loss"]["alpha"], mgp["data"]["per_category"]) == (16, 10.0, 3)
    assert (mgp["loss"]["warmup_model"], mgp["loss"]["warmup_epochs"]) == ("ms+", 1)
    mxp = defaults({"model": "mxp"})
    assert (mxp["loss"]["k"], mxp["loss"]["gamma"]) == (100, 10.0)
    assert defaults({"model": "mxp+"})["loss"]["alpha"] == 1.0
    assert defaults({"model": "ms"})["loss"]["k"] == 100 and defaults({"model": "mle+"})["loss"]["k"] == 16
    m = defaults({})
    assert m["optim"]["lr"] == 1e-4 and m["optim"]["lr_decay"] == 0.1 and m["network"]["backbone"] == "resnet50"


def test_learning_rate_decays_every_epoch(workdir):
    run = Path(execute_stage("train", workdir, values=values("c", epochs=3)).output)
    history = json.loads((run / "trial-0" / "history.json").read_text())["epochs"]
    assert [e["lr"] for e in history] == pytest.approx([1e-4, 1e-5, 1e-6])


def test_sources_switch_uses_one_file_only(workdir):
    (workdir / "jitter.h5").unlink()
    run = Path(execute_stage("train", workdir, values=values("rg", data__sources="rendered")).output)
    history = json.loads((run / "trial-0" / "history.json").read_text())["epochs"]
    assert history[0]["samples"] == 2 * 2 * 4 * 2  # steps x categories x 2 r
    with pytest.raises(InputError, match="jitter"):
        execute_stage("train", workdir, values=values("rg"))


def test_a_few_steps_lower_the_loss(workdir):
    v = values("rg", data__steps_per_epoch=20, optim__lr=3e-3, optim__lr_decay=1.0, network__image_size=32)
    run = Path(execute_stage("train", workdir, values=v).output)
    losses = json.loads((run / "trial-0" / "history.json").read_text())["epochs"][0]["step_losses"]
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])


# --------------------------------------------------------------------------- bad input

def test_bad_inputs_are_one_line_input_errors(workdir):
    with pytest.raises(InputError, match="unknown model 'mgg'.*did you mean 'mg'"):
        execute_stage("train", workdir, values=values("mgg"))
    with pytest.raises(InputError, match="axis-angle only"):
        execute_stage("train", workdir, values=values("mr", repr="quaternion"))
    with pytest.raises(InputError, match="K = 4 but this model uses K = 16"):
        execute_stage("train", workdir, values={**values("mg+"), "loss.k": 16})
    with pytest.raises(InputError, match="weights file not found|not found"):
        execute_stage("train", workdir, values=values("rg", network__weights=str(workdir / "none.pt")))
    (workdir / "dictionary.h5").unlink()
    with pytest.raises(InputError, match="dictionary"):
        execute_stage("train", workdir, values=values("mg"))
    (workdir / "rendered.h5").write_bytes(b"truncated")
    with pytest.raises(InputError, match="rendered.h5"):
        execute_stage("train", workdir, values=values("rg"))
    assert not (workdir / "runs").exists() or not any((workdir / "runs").iterdir())


def test_missing_target_column_names_the_file(workdir):
    with h5py.File(workdir / "jitter.h5", "a") as fh:
        del fh["rotvec_paper"]
    with pytest.raises(InputError, match="jitter.h5.*rotvec_paper"):
        execute_stage("train", workdir, values=values("rg", convention="paper"))


def test_weights_option_initialises_the_feature_network(workdir):
    from posepipe.models.backbones import small_cnn
    from posepipe.training.loop import build_network
    from posepipe.training.run import prepare

    torch.manual_seed(5)
    saved = small_cnn().state_dict()
    path = workdir / "small.pt"
    torch.save(saved, path)
    stage = load("train")
    plan = plan_stage(stage, workdir, values("rg", network__weights=str(path)))
    assert "weights" in plan.inputs
    data, config = prepare(plan.manifest, plan.inputs)
    net = build_network(plan.manifest, config, data, trial_seed=0)
    for name, value in saved.items():
        assert torch.equal(net.backbone.state_dict()[name], value)
    assert not execute_stage(stage, workdir, values=values("rg", network__weights=str(path))).skipped


# --------------------------------------------------------------------------- CLI

def test_cli_help_shows_models_and_examples():
    from click.testing import CliRunner

    from posepipe.cli.app import main

    result = CliRunner().invoke(main, ["train", "--help"])
    assert result.exit_code == 0, result.output
    assert "--resume" in result.output and "posepipe train mg+" in result.output and "--weights" in result.output


def test_cli_trains_and_resume_refuses_without_checkpoint(workdir):
    from click.testing import CliRunner

    from posepipe.cli.app import main

    args = ["train", "rg", "--workdir", str(workdir), "--backbone", "small", "--image-size", "32", "--epochs", "1",
            "--steps-per-epoch", "2", "--workers", "0", "--device", "cpu", "--seed", "3"]
    result = CliRunner().invoke(main, args + ["--resume"])
    assert result.exit_code == 2 and "no checkpoint" in result.output
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert result.output.strip().splitlines()[-1].endswith("runs/rg-axis-angle")
