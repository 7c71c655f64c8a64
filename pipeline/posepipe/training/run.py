"""All trials of one train run: data, devices, scratch checkpoints, the output folder.

Called by ``stages/train.py`` (``run``) on the main process, and by
:mod:`posepipe.cli.train_distributed` on the other ranks (``train_all(..., write=False)``), each
with the run's :class:`~posepipe.training.config.TrainConfig`.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.io.contracts import RUN_JSON
from posepipe.training.config import TrainConfig
from posepipe.training.devices import resolve_device
from posepipe.training.loop import DistInfo, TrainSetup, atomic_write_bytes, json_bytes, train_trial


def network_config(config: TrainConfig, classes: list[str], k: int) -> dict:
    """The config of ``PoseNetwork`` (stored in ``model.pt``): the run's model, representation,
    convention and network shape (``weights`` / ``pretrained`` only initialise it; a saved model
    does not need them)."""
    net, kind = config.network, config.kind
    return {
        "model": config.model, "repr": config.repr, "convention": config.convention,
        "family": kind.family, "per_bin": kind.per_bin, "classes": list(classes), "k": int(k),
        "backbone": net.backbone, "image_size": net.input_size, "width": int(net.width),
        "head_widths": list(net.head_widths), "bin_delta_width": int(net.bin_delta_width),
        "batch_statistics": net.batch_statistics,
    }


def prepare(config: TrainConfig, paths: dict, log=print):
    """The training data and the network config of this run."""
    from posepipe.training.data import load_training_data

    data = load_training_data(paths, repr=config.repr, convention=config.convention, sources=config.data.sources,
                              image_size=config.network.input_size, classes=config.data.classes,
                              k=config.key_poses, needs_dictionary=config.kind.uses_dictionary,
                              soft_labels=config.soft_labels, gamma=config.loss.gamma, log=log)
    return data, network_config(config, data.classes, config.key_poses)


def check_distributed_launch() -> None:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and DistInfo.current().world == 1:
        raise InputError("started by torchrun with WORLD_SIZE > 1 but torch.distributed is not initialised",
                         hint="launch `torchrun ... -m posepipe.cli.train_distributed MODEL ...` instead of "
                              "`posepipe train`")


def train_all(config: TrainConfig, inputs, write: bool = True, stop_after_steps: int | None = None) -> dict:
    """Train every trial into ``inputs.scratch`` and (``write``) assemble ``inputs.output``."""
    import torch

    check_distributed_launch()
    threads = torch.get_num_threads()
    # a fixed thread count: CPU float reductions are split by thread, so the result depends on it
    torch.set_num_threads(config.threads)
    try:
        return _train_all(config, inputs, write, stop_after_steps)
    finally:
        torch.set_num_threads(threads)


def _train_all(config: TrainConfig, inputs, write: bool, stop_after_steps: int | None) -> dict:
    setup = _setup(config, inputs)
    scratch = Path(inputs.scratch)
    histories = [train_trial(setup, trial, scratch / f"trial-{trial}", stop_after_steps)
                 for trial in range(config.trials)]
    if not (write and setup.info.main):
        return {}
    out = Path(inputs.output)
    _install_trials(scratch, out, config.trials)
    atomic_write_bytes(out / RUN_JSON, json_bytes(run_record(config, setup.network_config)))
    return {"summary": trials_summary(histories), "attrs": {"model": config.model, "repr": config.repr}}


def _setup(config: TrainConfig, inputs) -> TrainSetup:
    """The data, network config, device, processes and monitor every trial shares."""
    info = DistInfo.current()
    device = resolve_device(config.device)
    data, network = prepare(config, inputs.paths, inputs.log)
    if len(data.classes) < info.world:
        raise InputError(f"{info.world} processes but only {len(data.classes)} categories to share among them",
                         hint="use at most one process per category")
    log = inputs.log if info.main else (lambda line: None)
    if info.main:
        log(f"train {config.model} ({config.repr}, {config.convention}): {len(data.classes)} "
            f"categories, backbone {network['backbone']} at {network['image_size']} px, device {device}"
            + (f", {info.world} processes" if info.world > 1 else ""))
    monitor = None
    if config.monitor.every > 0 and info.main:
        from posepipe.training.monitor import Monitor

        monitor = Monitor(inputs.paths["crops"], data.classes, config.convention, network["image_size"],
                          config.monitor.splits, config.monitor.objects, config.seed)
    return TrainSetup(config, data, network, device, info, log, monitor)


def _install_trials(scratch: Path, out: Path, trials: int) -> None:
    """Every trial's files from the scratch folder into the output folder."""
    for trial in range(trials):
        src, dst = scratch / f"trial-{trial}", out / f"trial-{trial}"
        dst.mkdir(parents=True, exist_ok=True)
        for f in sorted(src.iterdir()):
            if f.name.startswith("."):
                continue  # a temporary file of an interrupted write
            # a hard link (a copy across file systems): the scratch folder must stay whole until the
            # executor has installed the output, and checkpoints are large
            try:
                os.link(f, dst / f.name)
            except OSError:
                shutil.copyfile(f, dst / f.name)


def run_record(config: TrainConfig, network: dict) -> dict:
    """``run.json``: what the run trained, and its effective manifest."""
    return {"model": config.model, "repr": config.repr, "convention": config.convention,
            "backbone": network["backbone"], "trials": config.trials, "image_size": network["image_size"],
            "classes": network["classes"], "k": network["k"], "manifest": config.recorded()}


def trials_summary(histories: list[list[dict]]) -> str:
    lines = [f"{'trial':>5}  {'epochs':>6}  {'final loss':>10}"]
    for trial, history in enumerate(histories):
        lines.append(f"{trial:>5}  {len(history):>6}  {history[-1]['loss'] if history else float('nan'):>10.4f}")
    return "\n".join(lines)
