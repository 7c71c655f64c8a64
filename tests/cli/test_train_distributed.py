"""torch.distributed: torchrun with 2 CPU processes (gloo) matches one process.

Tolerance: the ranks train disjoint categories of each batch and DDP sums their gradients in
another order than one process does, so gradients agree to float32 rounding (~1e-7 relative).
Adam turns the sign of a near-zero gradient into a full step of size lr, so a few parameters may
differ by up to 2 * lr per step: we allow 2 * lr * steps on parameters and 1e-4 relative on
the losses (measured: ~1e-6). ``ms`` has a continuous loss (no argmax), so rounding cannot
flip a bin choice. At lr 1e-3 this tiny model is chaotic enough that even one process with 1
or 2 threads drifts by 0.1% in loss after 6 steps, so the test uses lr 1e-4.

BatchNorm: ``network.batch_statistics = "category"``, each category's statistics over its own
samples, which one rank holds whole; under the default ``batch`` every category's network
normalises over the rank's share of the batch, which no longer equals one process's batch
(docs/train.md, "What training does").
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from posepipe.core.executor import execute_stage
from posepipe.testing.train_fixtures import write_crops, write_fixture

SETS = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16], "epochs": 2,
        "data.steps_per_epoch": 3, "data.workers": 0, "device": "cpu", "loss.k": 4,
        "data.dictionary": "dictionary.h5", "optim.lr": 1e-4, "network.batch_statistics": "category"}
LR, STEPS = 1e-4, 6
# the monitor's MedErr (degrees), 2 processes against 1, measured on this 2-core machine: 6e-4
# (float rounding); measured before the ranks' BatchNorm statistics are merged (the bug): 0.29
MONITOR_TOLERANCE = 0.01


def agreeing_fraction(a: dict, b: dict, atol: float = LR / 100) -> float:
    """Share of the floating parameters' elements of two state dicts within ``atol`` (lr / 100)."""
    keys = [k for k in b if b[k].is_floating_point() and "running" not in k]
    close = sum(int((a[k] - b[k]).abs().le(atol).sum()) for k in keys)
    return close / sum(b[k].numel() for k in keys)


CLASSES = ("aeroplane", "car", "chair")


def train_in_one_and_in_two_processes(tmp_path: Path, sets: dict, crops: dict | None = None,
                                      **fixture) -> tuple[Path, Path, Path, str]:
    """``ms`` trained on two copies of one fixture (3 categories: the ranks get 2 and 1), in this
    process (1 torch thread) and by torchrun with 2 gloo processes; (single run, 2-process run,
    the 2-process work directory, its stdout). ``crops``: a crops.h5 too, of so many crops a
    class and split (the monitor's)."""
    one, two = tmp_path / "one", tmp_path / "two"
    for workdir in (one, two):
        write_fixture(workdir, classes=CLASSES, **fixture)
        if crops:
            write_crops(workdir, classes=CLASSES, per_split=crops, size=fixture.get("size", 32))
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single = Path(execute_stage("train", one, values={"model": "ms", **sets}).output)
    finally:
        torch.set_num_threads(torch_threads)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "posepipe.cli.train_distributed", "ms", "--workdir", str(two)]
    for key, value in sets.items():
        cmd += ["--set", f"{key}={','.join(map(str, value)) if isinstance(value, list) else value}"]
    env = {**os.environ, "POSEPIPE_PROGRESS": "0", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)  # a hang guard only
    assert done.returncode == 0, done.stderr[-3000:]
    return single, two / "runs" / "ms-axis-angle", two, done.stdout


@pytest.mark.skipif(shutil.which("torchrun", path=str(Path(sys.executable).parent)) is None and
                    shutil.which("torchrun") is None, reason="torchrun not installed")
def test_two_gloo_processes_match_one_process(tmp_path):
    single, multi, _, stdout = train_in_one_and_in_two_processes(tmp_path, SETS)
    assert "2 processes" in stdout
    h1 = json.loads((single / "trial-0/history.json").read_text())["epochs"]
    h2 = json.loads((multi / "trial-0/history.json").read_text())["epochs"]
    l1 = [v for e in h1 for v in e["step_losses"]]
    l2 = [v for e in h2 for v in e["step_losses"]]
    assert len(l1) == len(l2) == STEPS
    assert l2 == pytest.approx(l1, rel=1e-4)
    s1 = torch.load(single / "trial-0/model.pt", weights_only=False)["state_dict"]
    s2 = torch.load(multi / "trial-0/model.pt", weights_only=False)["state_dict"]
    assert s1.keys() == s2.keys()
    for key in s1:
        torch.testing.assert_close(s2[key], s1[key], atol=2 * LR * STEPS, rtol=0, msg=key)
    # The bound above alone also passes a run that differs (it passed an untrained one; the run
    # 3 steps shorter below differs by at most 3e-5). Share of parameter elements within lr / 100
    # (measured on this 2-core machine): 2 processes vs 1: 0.9986; the single run's epoch-1
    # checkpoint (3 steps shorter) vs its end: 0.105. Thresholds 0.99 and 0.5.
    s_short = torch.load(single / "trial-0/checkpoint-epoch1.pt", weights_only=False)["model"]
    assert agreeing_fraction(s2, s1) > 0.99
    assert agreeing_fraction(s_short, s1) < 0.5
    # per-category BatchNorm statistics: each from the rank that trained the category
    bn = "head.bin_net.norms.0.running_mean"
    torch.testing.assert_close(s2[bn], s1[bn], atol=1e-3, rtol=1e-3)


@pytest.mark.skipif(shutil.which("torchrun", path=str(Path(sys.executable).parent)) is None and
                    shutil.which("torchrun") is None, reason="torchrun not installed")
def test_two_gloo_processes_augment_every_sample_as_one_process(tmp_path):
    """With shifts and colour jitter on, each rank applies to its samples the parameters one
    process draws for them (drawn for the whole batch, the rank's rows taken): the same losses."""
    sets = {**SETS, "augment.shift": 2, "augment.brightness": 0.3, "augment.contrast": 0.3}
    single, multi, _, _ = train_in_one_and_in_two_processes(tmp_path, sets)
    l1 = [v for e in json.loads((single / "trial-0/history.json").read_text())["epochs"] for v in e["step_losses"]]
    l2 = [v for e in json.loads((multi / "trial-0/history.json").read_text())["epochs"] for v in e["step_losses"]]
    assert len(l1) == len(l2) == STEPS
    assert l2 == pytest.approx(l1, rel=1e-4)


@pytest.mark.skipif(shutil.which("torchrun", path=str(Path(sys.executable).parent)) is None and
                    shutil.which("torchrun") is None, reason="torchrun not installed")
def test_two_gloo_processes_monitor_the_held_out_error_of_one_process(tmp_path):
    """The monitor (rank 0) measures after the ranks' per-category BatchNorm statistics are
    merged, at every step, mid-epoch included: its val / test MedErr are those of one process."""
    sets = {**SETS, "monitor.every": 1, "monitor.splits": ["val", "test"]}
    single, multi, _, _ = train_in_one_and_in_two_processes(tmp_path, sets, crops={"val": 8, "test": 8})
    m1 = [p for e in json.loads((single / "trial-0/history.json").read_text())["epochs"] for p in e["monitor"]]
    m2 = [p for e in json.loads((multi / "trial-0/history.json").read_text())["epochs"] for p in e["monitor"]]
    assert [p["step"] for p in m1] == [p["step"] for p in m2] == list(range(STEPS + 1))
    worst = max(abs(a[split] - b[split]) for a, b in zip(m1, m2) for split in ("val", "test"))
    print(f"largest monitor difference, 2 processes vs 1: {worst:.2g} deg")
    assert worst < MONITOR_TOLERANCE


def test_launcher_reads_the_train_commands_own_flags_and_sets():
    from posepipe.cli.train_distributed import parse_sets, train_values
    from posepipe.core.errors import InputError

    assert train_values(["mg+", "--epochs", "2", "--backbone", "small"]) == \
        {"model": "mg+", "epochs": 2, "network.backbone": "small"}
    assert parse_sets(["epochs=3", "network.head_widths=32,16"]) == {"epochs": 3, "network.head_widths": [32, 16]}
    with pytest.raises(InputError, match="No such option '--bogus'"):
        train_values(["ms", "--bogus", "1"])


# --------------------------------------------------------------------------- BatchNorm backbone
# A backbone with BatchNorm (resnet18_s2, random weights) and the per-category BatchNorm of the
# heads, trained by 2 ranks at lr 0: the parameters stay the initial ones, so every rank's
# BatchNorm inputs can be recomputed here. The promise (pipeline/posepipe/training/loop.py, merge_buffers):
# at every epoch end, the backbone's running statistics are the average of the ranks' and each
# category's head statistics those of the rank that trained it. Oracle: the ranks' batches
# (epoch_batches with each rank's categories), images read from the files with h5py and resized
# with OpenCV, BatchNorm inputs caught by forward pre-hooks, means, unbiased variances and the
# momentum-0.1 running averages in NumPy (float64), merged in NumPy.
BN_SETS = {"network.backbone": "resnet18_s2", "network.pretrained": "none", "network.image_size": 16,
           "network.head_widths": [16, 8], "epochs": 2, "data.steps_per_epoch": 1, "data.workers": 0,
           "device": "cpu", "loss.k": 4,
          "data.dictionary": "dictionary.h5", "optim.lr": 0.0, "precision": "fp32"}


def batchnorm_oracle(model, manifest, paths, world):
    import cv2
    import h5py

    from posepipe.datasets.sampler import epoch_batches, rank_categories, steps_per_epoch
    from posepipe.models.heads import GroupedBatchNorm1d
    from posepipe.training.config import TrainConfig
    from posepipe.training.run import prepare

    data, _ = prepare(TrainConfig.from_manifest(manifest), paths, log=lambda line: None)
    size = manifest["network"]["image_size"]
    images, classes = {}, {}
    for source, (name, key) in enumerate((("rendered", "images"), ("jitter", "patches"))):
        with h5py.File(paths[name], "r") as fh:
            images[source] = np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
                                       for im in fh[key][()]])
            names = [c.decode() if isinstance(c, bytes) else str(c) for c in fh["class"][()]]
            classes[source] = np.array([data.classes.index(c) for c in names])
    norms = {name: m for name, m in model.named_modules()
             if isinstance(m, (torch.nn.BatchNorm2d, GroupedBatchNorm1d))}
    grouped = {name for name, m in norms.items() if isinstance(m, GroupedBatchNorm1d)}
    seen = {}

    def hook(name):
        def catch(module, args):
            x = args[0].detach().double().numpy()
            if name in grouped:  # (U, M, F) padded per category present; mask marks real rows
                layout = args[1]
                seen[name] = [(int(g), x[u][layout.mask[u].numpy()]) for u, g in enumerate(layout.present)]
            else:  # (N, C, H, W): per channel over N, H, W
                seen[name] = x.transpose(1, 0, 2, 3).reshape(x.shape[1], -1).T
        return catch

    handles = [m.register_forward_pre_hook(hook(name)) for name, m in norms.items()]
    merged = {name: (np.zeros(tuple(m.running_mean.shape)), np.ones(tuple(m.running_var.shape)))
              for name, m in norms.items()}
    r, seed = manifest["data"]["per_category"], manifest["seed"]
    steps = steps_per_epoch(data, r, manifest["data"]["steps_per_epoch"])
    model.train()
    try:
        for epoch in range(manifest["epochs"]):
            ranks = []
            for rank in range(world):
                stats = {name: (mean.copy(), var.copy()) for name, (mean, var) in merged.items()}
                rank_classes = rank_categories(len(data.classes), rank, world)
                for items in epoch_batches(data, r, steps, seed, 0, epoch, rank_classes):
                    batch = np.stack([images[s][row] for s, row in items])
                    category = torch.tensor([classes[s][row] for s, row in items])
                    x = (torch.from_numpy(batch).permute(0, 3, 1, 2).float() / 255.0 - model.mean) / model.std
                    with torch.no_grad():
                        model(x, category)
                    for name, (mean, var) in stats.items():
                        parts = seen[name] if name in grouped else [(slice(None), seen[name])]
                        for where, rows in parts:
                            mean[where] = 0.9 * mean[where] + 0.1 * rows.mean(0)
                            var[where] = 0.9 * var[where] + 0.1 * rows.var(0, ddof=1)
                ranks.append(stats)
            for name in merged:
                if name in grouped:  # each category from its own rank
                    mean, var = merged[name][0].copy(), merged[name][1].copy()
                    for rank, stats in enumerate(ranks):
                        own = rank_categories(len(data.classes), rank, world)
                        mean[own], var[own] = stats[name][0][own], stats[name][1][own]
                    merged[name] = (mean, var)
                else:
                    merged[name] = tuple(np.mean([stats[name][i] for stats in ranks], axis=0) for i in (0, 1))
    finally:
        for handle in handles:
            handle.remove()
    return merged


def buffer_error(state: dict, oracle: dict) -> float:
    """Largest absolute difference of a running mean or variance from the oracle's."""
    return max(float(np.abs(state[f"{name}.running_{what}"].double().numpy() - oracle[name][i]).max())
               for name in oracle for i, what in enumerate(("mean", "var")))


@pytest.mark.skipif(shutil.which("torchrun", path=str(Path(sys.executable).parent)) is None and
                    shutil.which("torchrun") is None, reason="torchrun not installed")
def test_two_processes_merge_batchnorm_statistics_as_promised(tmp_path):
    from posepipe.models.network import PoseNetwork

    single, multi, two, _ = train_in_one_and_in_two_processes(tmp_path, BN_SETS, size=16)
    run = json.loads((multi / "run.json").read_text())
    paths = {name: two / f"{name}.h5" for name in ("rendered", "jitter", "dictionary")}
    s1 = torch.load(single / "trial-0/model.pt", weights_only=False)["state_dict"]
    saved = torch.load(multi / "trial-0/model.pt", weights_only=False)
    s2 = saved["state_dict"]
    model = PoseNetwork(saved["config"], pretrained="none")
    model.load_state_dict(s2)
    for key, value in s1.items():  # lr 0: both runs kept the initial parameters
        if "running" not in key and value.is_floating_point():
            torch.testing.assert_close(s2[key], value, atol=0, rtol=0, msg=key)
    oracle = batchnorm_oracle(model, run["manifest"], paths, world=2)
    assert any(".bn" in name for name in oracle) and any("head" in name for name in oracle)
    # Largest difference of a running mean / variance from the oracle, measured on this 2-core
    # machine: 2 processes 4e-6 (float32 rounding); the single-process run (BatchNorm over the whole
    # batch: the run that differs) 0.11. Bounds 1e-4 and 1e-2. fp32: "auto" is bf16 autocast for
    # this backbone on CPU, whose rounding (1e-3) would blur the margin.
    two_error, one_error = buffer_error(s2, oracle), buffer_error(s1, oracle)
    print(f"BatchNorm buffers vs oracle: 2 processes {two_error:.2g}, 1 process {one_error:.2g}")
    assert two_error < 1e-4
    assert one_error > 100 * 1e-4


# --------------------------------------------------------------------------- backend and GPU of each rank
# CUDA's presence mocked; the process group's calls recorded instead of made.

@pytest.fixture
def launch(monkeypatch, tmp_path):
    """``launch(gpus, argv, local_rank, local_world)``: main() as torchrun would start it, with torch
    seeing ``gpus`` GPUs; returns (exit code, calls made)."""
    import torch.distributed as dist

    import posepipe.cli.train_distributed as td

    def run(gpus: int, argv: list[str], local_rank: int = 0, local_world: int = 1):
        calls = []
        monkeypatch.setattr(torch.cuda, "is_available", lambda: gpus > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)
        monkeypatch.setattr(torch.cuda, "set_device", lambda device: calls.append(("set_device", device)))
        monkeypatch.setattr(dist, "init_process_group", lambda **kw: calls.append(("init", kw)))
        monkeypatch.setattr(dist, "destroy_process_group", lambda: calls.append(("destroy",)))
        monkeypatch.setattr(td, "_run", lambda args, values: calls.append(("run", values)) or 0)
        monkeypatch.setenv("LOCAL_RANK", str(local_rank))
        monkeypatch.setenv("LOCAL_WORLD_SIZE", str(local_world))
        return td.main(["mg+", "--workdir", str(tmp_path), *argv]), calls
    return run


def test_each_rank_binds_its_gpu_and_nccl_when_the_device_resolves_to_cuda(launch, tmp_path):
    """device auto (the default) on a GPU machine, --set device=cuda, or a --manifest that sets it:
    set_device(cuda:LOCAL_RANK) and init_process_group(nccl, device_id=cuda:LOCAL_RANK)."""
    cuda2 = torch.device("cuda", 2)
    manifest = tmp_path / "gpu.toml"
    manifest.write_text('device = "cuda"\n')
    for argv in ([], ["--set", "device=cuda"], ["--manifest", str(manifest)], ["--device", "cuda"]):
        code, calls = launch(4, argv, local_rank=2, local_world=4)
        assert code == 0
        assert calls[:2] == [("set_device", cuda2), ("init", {"backend": "nccl", "device_id": cuda2})], argv
    code, calls = launch(4, ["--set", "device=cpu"], local_rank=2, local_world=4)
    assert calls[0] == ("init", {"backend": "gloo"}) and not any(c[0] == "set_device" for c in calls)
    code, calls = launch(0, [], local_rank=1, local_world=2)  # auto without a GPU: the CPU
    assert calls[0] == ("init", {"backend": "gloo"})


def test_more_nccl_ranks_than_gpus_on_a_node_is_one_line(launch, capsys):
    code, calls = launch(4, [], local_rank=5, local_world=8)
    assert code == 2 and calls == []  # no process group formed
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["posepipe: error: torchrun starts 8 processes on this node but torch sees 4 GPUs: training on "
                   "CUDA takes one GPU a process (--nproc-per-node 4, or --set device=cpu (gloo))"]
    code, calls = launch(0, ["--set", "device=cuda"], local_world=2)
    assert code == 2 and calls == []
    assert "device cuda but torch sees no CUDA device" in capsys.readouterr().err
