"""torch.distributed: torchrun with 2 CPU processes (gloo) matches one process.

Tolerance: the ranks train disjoint categories of each batch and DDP sums their gradients in
another order than one process does, so gradients agree to float32 rounding (~1e-7 relative).
Adam turns the sign of a near-zero gradient into a full step of size lr, so a few parameters may
differ by up to 2 * lr per step: we allow 2 * lr * steps on parameters and 1e-4 relative on
the losses (measured: ~1e-6). ``ms`` has a continuous loss (no argmax), so rounding cannot
flip a bin choice. At lr 1e-3 this tiny model is chaotic enough that even one process with 1
or 2 threads drifts by 0.1% in loss after 6 steps, so the test uses lr 1e-4.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from posepipe.core.executor import execute_stage
from posepipe.testing.train_fixtures import write_fixture

SETS = {"network.backbone": "small", "network.image_size": 16, "network.head_widths": [32, 16], "epochs": 2,
        "data.steps_per_epoch": 3, "data.workers": 0, "device": "cpu", "loss.k": 4, "optim.lr": 1e-4}
LR, STEPS = 1e-4, 6


def agreeing_fraction(a: dict, b: dict, atol: float = LR / 100) -> float:
    """Share of the floating parameters' elements of two state dicts within ``atol`` (lr / 100)."""
    keys = [k for k in b if b[k].is_floating_point() and "running" not in k]
    close = sum(int((a[k] - b[k]).abs().le(atol).sum()) for k in keys)
    return close / sum(b[k].numel() for k in keys)


@pytest.mark.skipif(shutil.which("torchrun", path=str(Path(sys.executable).parent)) is None and
                    shutil.which("torchrun") is None, reason="torchrun not installed")
def test_two_gloo_processes_match_one_process(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    write_fixture(one, classes=("aeroplane", "car", "chair"))  # 3 categories: ranks get 2 and 1
    write_fixture(two, classes=("aeroplane", "car", "chair"))
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single = Path(execute_stage("train", one, values={"model": "ms", **SETS}).output)
    finally:
        torch.set_num_threads(torch_threads)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "posepipe.cli.train_distributed", "ms", "--workdir", str(two)]
    for key, value in SETS.items():
        cmd += ["--set", f"{key}={','.join(map(str, value)) if isinstance(value, list) else value}"]
    env = {**os.environ, "POSEPIPE_PROGRESS": "0", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)  # a hang guard only
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 processes" in done.stdout
    multi = two / "runs" / "ms-axis-angle"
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


def test_launcher_reads_the_train_commands_own_flags_and_sets():
    from posepipe.cli.train_distributed import parse_sets, train_values
    from posepipe.core.errors import InputError

    assert train_values(["mg+", "--epochs", "2", "--backbone", "small"]) == \
        {"model": "mg+", "epochs": 2, "network.backbone": "small"}
    assert parse_sets(["epochs=3", "network.head_widths=32,16"]) == {"epochs": 3, "network.head_widths": [32, 16]}
    with pytest.raises(InputError, match="No such option '--bogus'"):
        train_values(["ms", "--bogus", "1"])
