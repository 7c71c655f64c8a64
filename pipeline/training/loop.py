"""The training loop of one trial: phases, Adam with per-epoch decay, checkpoints, resume.

Phases: ``loss.warmup_epochs`` epochs of ``loss.warmup_model`` (``mg``, ``mg+``, ``mr``,
``mr+`` start from one epoch of ``ms`` / ``ms+``, as the paper does), then ``epochs`` epochs
of the model's own loss. The warm-up uses its own model's alpha (``loss.warmup_alpha``: M_S and
M_S+ have alpha = 1), not the model's (:func:`phase_loss`). By default one Adam and one schedule
run across the phases (the released code): the learning rate is ``optim.lr`` times
``optim.lr_decay`` per epoch counted from the first epoch of the trial; ``optim.restart_per_phase``
= true starts a fresh Adam at ``optim.lr`` at every phase, decayed per epoch of the phase
(:func:`phase_schedule`).

Determinism: the network is initialised from a torch seed derived from (seed, trial); before
every step the global torch RNG is seeded from (seed, trial, epoch, step) (dropout of
``vgg13_bn``); batches depend on (seed, trial, epoch) only (:mod:`posepipe.training.data`). So a
run resumed from the checkpoint of epoch j redoes exactly the epochs an uninterrupted run does.

Checkpoints: ``<trial scratch>/checkpoint-epoch<j>.pt`` after epoch j (1-based), written to a
temporary file, fsynced and renamed, so a kill -9 leaves only whole checkpoints. A finished
trial leaves ``model.pt``, ``history.json`` and ``manifest.json`` there too.

Distributed (torch.distributed initialised by :mod:`posepipe.cli.train_distributed`): each rank
trains on the categories ``rank::world`` of every batch, with loss
``sum(rank's per-sample losses) * world / global batch size`` so that DDP's gradient average
is the gradient of the global batch mean. Per-category BatchNorm statistics are kept by the
rank owning the category and merged at every epoch end; other float buffers are averaged.
Rank 0 alone writes files.
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from posepipe.models.heads import GroupedBatchNorm1d
from posepipe.models.losses import per_sample_loss
from posepipe.models.network import PoseNetwork
from posepipe.core.progress import progress
from posepipe.training.data import TrainDataset, TrainingData, epoch_batches, rank_categories, steps_per_epoch

MODEL_FORMAT = "posepipe-train-model"


def derive_seed(*numbers: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence: independent streams per tuple)."""
    return int(np.random.SeedSequence([int(n) for n in numbers]).generate_state(2, dtype=np.uint32)
               .astype(np.uint64).dot([1 << 31, 1])) & ((1 << 63) - 1)


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1

    @classmethod
    def current(cls) -> "DistInfo":
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return cls(dist.get_rank(), dist.get_world_size())
        return cls()

    @property
    def main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str) -> torch.device:
    from posepipe.core.errors import InputError

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise InputError("--device cuda but torch sees no CUDA device", hint="use --device cpu or auto")
        local = int(os.environ.get("LOCAL_RANK", "0"))
        return torch.device("cuda", local % torch.cuda.device_count())
    return torch.device("cpu")


# --------------------------------------------------------------------------- files

def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def torch_bytes(obj) -> bytes:
    """``torch.save`` into memory: the bytes do not depend on the file name (a file target
    would name the archive after it)."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode()


def checkpoint_path(folder: Path, epoch: int) -> Path:
    return folder / f"checkpoint-epoch{epoch}.pt"


def latest_checkpoint(folder: Path, total_epochs: int) -> dict | None:
    """The newest whole checkpoint (unreadable ones, e.g. from a full disk, are skipped)."""
    for epoch in range(total_epochs, 0, -1):
        path = checkpoint_path(folder, epoch)
        if path.exists():
            try:
                return torch.load(path, map_location="cpu", weights_only=False)
            except Exception:
                continue
    return None


def model_file(config: dict, state_dict: dict) -> dict:
    return {"format": MODEL_FORMAT, "version": 1, "config": config,
            "state_dict": {k: v.detach().cpu() for k, v in state_dict.items()}}


# --------------------------------------------------------------------------- phases

@dataclass(frozen=True)
class Phase:
    model: str
    start: int  # first global epoch (0-based)
    epochs: int


def phases(manifest: dict) -> list[Phase]:
    loss = manifest["loss"]
    out = []
    if loss["warmup_model"] and loss["warmup_epochs"] > 0:
        out.append(Phase(loss["warmup_model"], 0, loss["warmup_epochs"]))
    start = out[0].epochs if out else 0
    out.append(Phase(manifest["model"], start, manifest["epochs"]))
    return out


def phase_loss(manifest: dict, phase: Phase) -> dict:
    """The loss settings of ``phase``: the model's own ``loss.alpha``, or for a warm-up phase the
    warm-up model's (``loss.warmup_alpha``; 1 for M_S / M_S+, the paper's)."""
    loss = manifest["loss"]
    warm = phase.model != manifest["model"]
    return {"alpha": float(loss.get("warmup_alpha", loss["alpha"]) if warm else loss["alpha"])}


def phase_schedule(manifest: dict, plan: list[Phase], epoch: int) -> tuple[bool, float]:
    """``(fresh_optimiser, lr)`` of ``epoch``: one Adam and one per-epoch decay across all phases
    (default, the released code), or with ``optim.restart_per_phase`` a fresh Adam at ``optim.lr``
    at each phase start, decayed per epoch of the phase."""
    o = manifest["optim"]
    phase = phase_of(plan, epoch)
    restart = bool(o.get("restart_per_phase", False))
    first = phase.start if restart else 0
    return epoch == first, o["lr"] * o["lr_decay"] ** (epoch - first)


def phase_of(plan: list[Phase], epoch: int) -> Phase:
    for p in plan:
        if p.start <= epoch < p.start + p.epochs:
            return p
    raise IndexError(epoch)


# --------------------------------------------------------------------------- model

def build_network(manifest: dict, config: dict, data: TrainingData, trial_seed: int) -> PoseNetwork:
    net = manifest["network"]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(trial_seed)
        model = PoseNetwork(config, pretrained=net["pretrained"], weights=net["weights"], freeze=net["freeze"])
    if data.dictionary is not None:
        model.centers.copy_(torch.from_numpy(data.dictionary.centers))
    return model


def make_optimizer(model: torch.nn.Module, manifest: dict) -> torch.optim.Adam:
    o = manifest["optim"]
    params = [p for p in model.parameters() if p.requires_grad]
    return torch.optim.Adam(params, lr=o["lr"], betas=(o["beta1"], o["beta2"]), eps=o["eps"],
                            weight_decay=o["weight_decay"])


def merge_buffers(model: torch.nn.Module, info: DistInfo) -> None:
    """Make every rank's buffers equal: per-category BatchNorm statistics from the owner rank,
    other float buffers averaged."""
    import torch.distributed as dist

    if info.world == 1:
        return
    grouped = set()
    for module in model.modules():
        if isinstance(module, GroupedBatchNorm1d):
            groups = module.running_mean.shape[0]
            own = torch.zeros(groups, 1, device=module.running_mean.device)
            own[rank_categories(groups, info.rank, info.world)] = 1.0
            for buf in (module.running_mean, module.running_var):
                merged = buf * own
                dist.all_reduce(merged)
                buf.copy_(merged)
                grouped.add(id(buf))
    for name, buf in model.named_buffers():
        if id(buf) in grouped or not buf.is_floating_point() or name in ("centers", "mean", "std"):
            continue
        dist.all_reduce(buf)
        buf.div_(info.world)


# --------------------------------------------------------------------------- one trial

def _collate(items: list[dict]) -> dict:
    return {key: torch.from_numpy(np.stack([it[key] for it in items])) for key in items[0]}


def train_trial(manifest: dict, config: dict, data: TrainingData, trial: int, folder: Path, device: torch.device,
                log=print, info: DistInfo | None = None, stop_after_steps: int | None = None) -> list[dict]:
    """Train (or resume, or skip if finished) trial ``trial``; returns the epoch history.

    ``folder`` is the trial's scratch folder. ``stop_after_steps`` (tests) raises
    KeyboardInterrupt after that many steps of this call, like an interruption.
    """
    import torch.distributed as dist

    info = info or DistInfo()
    if info.main:
        folder.mkdir(parents=True, exist_ok=True)
    plan = phases(manifest)
    total = plan[-1].start + plan[-1].epochs
    finished = info.main and (folder / "model.pt").exists()
    if info.world > 1:
        box = [finished]
        dist.broadcast_object_list(box, src=0)
        finished = box[0]
    if finished:
        return json.loads((folder / "history.json").read_text())["epochs"] if info.main else []
    seed = manifest["seed"]
    trial_seed = derive_seed(seed, trial)
    model = build_network(manifest, config, data, trial_seed).to(device)
    r = manifest["data"]["per_category"]
    steps = steps_per_epoch(data, r, manifest["data"]["steps_per_epoch"])
    categories = rank_categories(len(data.classes), info.rank, info.world)
    global_batch = len(data.classes) * r * 2

    state = latest_checkpoint(folder, total) if info.main else None
    if info.world > 1:
        box = [state]
        dist.broadcast_object_list(box, src=0)
        state = box[0]
    history: list[dict] = []
    start = 0
    if state is not None:
        model.load_state_dict(state["model"])
        history, start = state["history"], state["epoch"]
        if info.main:
            log(f"trial {trial}: resuming after epoch {start} from {checkpoint_path(folder, start)}")
    train_model = model
    if info.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        train_model = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                              forward_sync_buffers=False)
    optimizer = None
    dataset = TrainDataset(data)
    workers = manifest["data"]["workers"]
    centers = model.centers
    done_steps = 0
    for epoch in range(start, total):
        phase = phase_of(plan, epoch)
        fresh, lr = phase_schedule(manifest, plan, epoch)
        if optimizer is None or fresh:
            optimizer = make_optimizer(model, manifest)
            if state is not None and epoch == start and not fresh and state.get("optimizer"):
                optimizer.load_state_dict(state["optimizer"])
        for group in optimizer.param_groups:
            group["lr"] = lr
        batches = epoch_batches(data, r, steps, seed, trial, epoch, categories)
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=batches, num_workers=workers,
                                             collate_fn=_collate, pin_memory=device.type == "cuda",
                                             persistent_workers=False, prefetch_factor=4 if workers else None)
        model.train()
        bar = progress(total=steps, desc=f"trial {trial} epoch {epoch + 1}/{total} ({phase.model})", unit="step",
                       disable=not info.main)
        step_losses = []
        tic = time.monotonic()
        samples = 0
        with bar:
            for step, batch in enumerate(loader):
                torch.manual_seed(derive_seed(seed, trial, epoch, step))
                images = model.normalise(batch["image"].to(device, non_blocking=True))
                category = batch["category"].to(device)
                outputs = train_model(images, category)
                losses = per_sample_loss(phase.model, manifest["repr"], outputs, batch["target"].to(device),
                                         batch["label"].to(device), batch["soft_label"].to(device),
                                         centers[category] if centers.shape[1] else None,
                                         **phase_loss(manifest, phase))
                loss = losses.sum() * (info.world / global_batch)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                total_loss = losses.detach().sum()
                if info.world > 1:
                    dist.all_reduce(total_loss)
                value = float(total_loss) / global_batch
                step_losses.append(value)
                samples += global_batch
                rate = samples / max(time.monotonic() - tic, 1e-9)
                bar.set_postfix_str(f"epoch {epoch + 1} step {step + 1}/{steps} loss {value:.4f} "
                                    f"{rate:.1f} samples/s", refresh=False)
                bar.update(1)
                done_steps += 1
                if stop_after_steps is not None and done_steps >= stop_after_steps:
                    raise KeyboardInterrupt(f"stopped after {done_steps} steps (test)")
        merge_buffers(model, info)
        seconds = time.monotonic() - tic
        history.append({"epoch": epoch + 1, "model": phase.model, "lr": lr, "steps": steps,
                        "samples": samples, "loss": float(np.mean(step_losses)), "step_losses": step_losses})
        if info.main:
            log(f"trial {trial} epoch {epoch + 1}/{total} ({phase.model}): loss {history[-1]['loss']:.4f}, "
                f"{samples / max(seconds, 1e-9):.1f} samples/s")
            # the history through JSON: fresh objects, so pickle's memo (shared floats) is the same
            # whether the history was built in this process or loaded from a checkpoint
            atomic_write_bytes(checkpoint_path(folder, epoch + 1), torch_bytes(
                {"epoch": epoch + 1, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                 "history": json.loads(json.dumps(history))}))
    if info.main:
        atomic_write_bytes(folder / "history.json", json_bytes({"trial": trial, "seed": trial_seed,
                                                                "epochs": history}))
        atomic_write_bytes(folder / "manifest.json", json_bytes({**manifest, "trial": trial,
                                                                 "trial_seed": trial_seed}))
        # model.pt last: its presence marks the trial finished
        atomic_write_bytes(folder / "model.pt", torch_bytes(model_file(model.config, model.state_dict())))
    if info.world > 1:
        dist.barrier()
    return history
