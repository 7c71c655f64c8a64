"""The train stage on tiny synthetic inputs: every model, cache, determinism, bad input, CLI."""

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage, plan_stage
from posepipe.core.registry import load
from posepipe.models.losses import MODELS
from posepipe.testing.train_fixtures import write_fixture

SMALL = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16],
         "network.bin_delta_width": 8, "epochs": 1, "data.steps_per_epoch": 2, "data.workers": 0,
         "device": "cpu", "loss.k": 4}


def values(model, **extra):
    v = {"model": model, **SMALL}
    v.update({k.replace("__", "."): val for k, val in extra.items()})
    return v


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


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


def test_rg_can_start_from_re_which_trains_the_same_network(workdir):
    run = Path(execute_stage("train", workdir, values=values("rg", loss__warmup_model="re",
                                                            loss__warmup_epochs=1)).output)
    history = json.loads((run / "trial-0" / "history.json").read_text())["epochs"]
    assert [e["model"] for e in history] == ["re", "rg"]
    # the warm-up epoch is the first half of re's run of the whole budget (one epoch of twice the
    # steps): same network, seeds, batches, learning rate and loss, step by step
    re_run = Path(execute_stage("train", workdir, values=values("re", data__steps_per_epoch=4)).output)
    re_steps = json.loads((re_run / "trial-0" / "history.json").read_text())["epochs"][0]["step_losses"]
    assert history[0]["step_losses"] == re_steps[:2]
    assert history[1]["step_losses"] != re_steps[2:]


@pytest.mark.parametrize("warm, model", [("ms", "rg"), ("re", "mg"), ("ms", "mg+"), ("ms+", "mg"), ("c", "mg")])
def test_a_warm_up_model_must_train_the_same_network(workdir, warm, model):
    message = rf"warm-up model {re.escape(warm)} trains a .* network, model {re.escape(model)} a"
    with pytest.raises(InputError, match=message):
        execute_stage("train", workdir, values=values(model, loss__warmup_model=warm, loss__warmup_epochs=1))


def test_warmup_model_flag_sets_the_manifest_and_another_network_is_one_line(workdir):
    from click.testing import CliRunner

    from posepipe.cli.app import main

    args = ["train", "rg", "--workdir", str(workdir), "--backbone", "small", "--image-size", "16", "--device", "cpu",
            "--warmup-epochs", "1", "--show-manifest"]
    shown = CliRunner().invoke(main, args + ["--warmup-model", "re"])
    assert shown.exit_code == 0, shown.output
    assert '"warmup_model": "re"' in shown.output and '"warmup_epochs": 1' in shown.output
    bad = CliRunner().invoke(main, args + ["--warmup-model", "ms"])
    assert bad.exit_code != 0 and "Traceback" not in bad.output
    assert bad.output.strip().splitlines()[-1].startswith(
        "posepipe: error: manifest: warm-up model ms trains a bin-delta network, model rg a regression one")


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
    from posepipe.training.config import TrainConfig
    from posepipe.training.loop import build_network
    from posepipe.training.run import prepare

    torch.manual_seed(5)
    saved = small_cnn().state_dict()
    path = workdir / "small.pt"
    torch.save(saved, path)
    stage = load("train")
    plan = plan_stage(stage, workdir, values("rg", network__weights=str(path)))
    assert "weights" in plan.inputs
    config = TrainConfig.from_manifest(plan.manifest)
    data, network = prepare(config, plan.inputs)
    net = build_network(config.network, network, data, trial_seed=0)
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


# --------------------------------------------------------------------------- CPU recipe: schedule, data, precision

def test_cosine_schedule_matches_torchs_linear_warmup_and_cosine_annealing():
    from dataclasses import replace

    from posepipe.stages.train import defaults
    from posepipe.training.config import TrainConfig
    from posepipe.training.loop import Phase, learning_rate

    optim = replace(TrainConfig.from_manifest(defaults({})).optim, lr=2e-3, lr_decay=0.1, schedule="cosine",
                    warmup_steps=5)
    phase, steps, epochs = Phase("mg+", 1, 3), 10, 3
    ours = [learning_rate(optim, phase, e, s, steps) for e in range(1, 1 + epochs) for s in range(steps)]
    # oracle: torch's LinearLR for the warm-up, then CosineAnnealingLR over the remaining steps
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=2e-3)
    warm = torch.optim.lr_scheduler.LinearLR(opt, start_factor=1 / 6, end_factor=5 / 6, total_iters=4)
    cos = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs * steps - 5, eta_min=0.0)
    sched = torch.optim.lr_scheduler.SequentialLR(opt, [warm, cos], milestones=[5])
    theirs = []
    for _ in range(epochs * steps):
        theirs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert ours == pytest.approx(theirs, rel=1e-9, abs=1e-12)
    assert ours[5] == pytest.approx(2e-3) and ours[-1] < 2e-3 * 0.01
    epoch = replace(optim, schedule="epoch")
    assert [learning_rate(epoch, phase, e, 3, steps) for e in (1, 2, 3)] == pytest.approx([2e-3, 2e-4, 2e-5])


def test_cosine_run_records_per_step_lr_and_training_error(workdir):
    v = values("mg+", epochs=2, data__steps_per_epoch=4, optim__schedule="cosine", optim__warmup_steps=2,
               optim__name="adamw", optim__lr=1e-3, loss__warmup_epochs=0)
    run = Path(execute_stage("train", workdir, values=v).output)
    history = json.loads((run / "trial-0" / "history.json").read_text())["epochs"]
    assert [e["model"] for e in history] == ["mg+", "mg+"]
    assert [e["lr"] for e in history] == pytest.approx([1e-3 / 3, 1e-3 * 0.5 * (1 + np.cos(np.pi * 2 / 6))])
    errors = [x for e in history for x in e["step_train_errors_deg"]]
    assert len(errors) == 8 and all(0 <= x <= 180 for x in errors)
    assert history[0]["precision"] == "fp32" and history[0]["channels_last"] is False  # small: auto -> fp32


def test_preloaded_and_streamed_batches_train_the_same_model(tmp_path):
    models = []
    for preload, workers in ((True, 0), (False, 0), (False, 2)):
        work = tmp_path / f"{preload}-{workers}"
        write_fixture(work)
        v = values("mxp", data__preload=preload, data__workers=workers)  # soft labels too
        models.append((Path(execute_stage("train", work, values=v).output) / "trial-0" / "model.pt").read_bytes())
    assert models[0] == models[1] == models[2]


def test_memory_data_batches_equal_the_dataset_items(workdir):
    from posepipe.training.data import MemoryData, TrainDataset, load_training_data

    paths = {n: workdir / f"{n}.h5" for n in ("rendered", "jitter", "dictionary")}
    data = load_training_data(paths, repr="axis-angle", convention="camera", sources="both", image_size=16, k=4,
                              needs_dictionary=True, soft_labels=True, gamma=10.0)
    memory, dataset = MemoryData(data), TrainDataset(data)
    items = [(0, 3), (1, 5), (1, 0), (0, 11)]
    batch = memory.batch(items)
    for i, item in enumerate(items):
        one = dataset[item]
        for key in ("image", "category", "target", "label", "soft_label"):
            assert np.array_equal(batch[key][i].numpy(), one[key]), key


def test_precision_auto_picks_bf16_only_where_native_and_useful(monkeypatch):
    from posepipe.training import loop

    cpu = torch.device("cpu")
    monkeypatch.setattr(loop, "bf16_native", lambda device: True)
    assert loop.resolve_precision("auto", cpu, "resnet18_s2") == "bf16"
    assert loop.resolve_precision("auto", cpu, "small_flat") == "bf16"
    assert loop.resolve_precision("auto", cpu, "small") == "fp32"
    assert loop.resolve_precision("fp32", cpu, "resnet18_s2") == "fp32"
    monkeypatch.setattr(loop, "bf16_native", lambda device: False)
    assert loop.resolve_precision("auto", cpu, "resnet18_s2") == "fp32"
    with pytest.raises(InputError, match="no native bfloat16"):
        loop.resolve_precision("bf16", cpu, "resnet18_s2")


def test_bf16_training_has_finite_gradients_at_identity_and_half_turn_targets(workdir):
    from posepipe.training.loop import bf16_native

    if not bf16_native(torch.device("cpu")):
        pytest.skip("no native bfloat16 on this CPU")
    with h5py.File(workdir / "jitter.h5", "a") as fh:  # targets exactly at 0 and at pi
        rv = fh["rotvec"][()]
        rv[::2] = 0.0
        rv[1::2] = [np.pi, 0.0, 0.0]
        fh["rotvec"][...] = rv
    for model in ("mg+", "mr", "rg"):
        v = values(model, precision="bf16", data__sources="real", name="bf16", optim__lr=1e-3, loss__warmup_epochs=0)
        run = Path(execute_stage("train", workdir, values=v).output)
        state = torch.load(run / "trial-0" / "model.pt", weights_only=False)["state_dict"]
        assert all(torch.isfinite(t).all() for t in state.values() if t.is_floating_point()), model
        history = json.loads((run / "trial-0" / "history.json").read_text())["epochs"]
        assert all(np.isfinite(e["loss"]) for e in history) and history[-1]["precision"] == "bf16"


def test_training_batch_error_is_the_median_geodesic_angle_in_degrees():
    """train_error_deg (the convergence figure's training curve) against scipy: the median over
    the batch of the angle of R_pred^T R_true, in degrees, for a regression and a Bin & Delta model."""
    from scipy.spatial.transform import Rotation

    from posepipe.training.loop import train_error_deg

    rng = np.random.default_rng(4)
    true, pred = Rotation.random(9, random_state=1), Rotation.random(9, random_state=2)
    target = torch.tensor(true.as_rotvec())
    expected = np.degrees(np.median((pred.inv() * true).magnitude()))
    got = train_error_deg("re", "axis-angle", {"pose": torch.tensor(pred.as_rotvec())}, target, None)
    assert got == pytest.approx(expected, abs=1e-9)
    # mg: the argmax bin's centre composed with its Delta; zero Deltas predict the centre
    centers = torch.tensor(Rotation.random(4, random_state=3).as_rotvec())
    logits = torch.tensor(rng.normal(size=(9, 4)))
    best = logits.argmax(-1)
    outputs = {"logits": logits, "delta": torch.zeros(9, 3)}  # mg: one Delta network for every bin
    expected = np.degrees(np.median((Rotation.from_rotvec(centers[best].numpy()).inv() * true).magnitude()))
    per_sample = centers[None].expand(9, 4, 3)  # each sample's class's centres, as the loop passes them
    assert train_error_deg("mg", "axis-angle", outputs, target, per_sample) == pytest.approx(expected, abs=1e-9)
