"""The training loop of one trial: its phases, optimiser and learning-rate schedule, precision,
checkpoints and resume, in one process or several (torch.distributed).

A trial's settings come in as a :class:`~posepipe.training.config.TrainConfig` (in a
:class:`TrainSetup`, with what the run's trials share), its seeds from
:class:`~posepipe.training.seeds.TrialSeeds`. What each setting does, and what is tested of it
(determinism, resume, several processes): docs/train.md, "What training does".
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from posepipe.core.files import write_bytes_atomically
from posepipe.core.progress import progress
from posepipe.datasets.sampler import REAL, RENDERED, epoch_batches, rank_categories, steps_per_epoch
from posepipe.io.contracts import MODEL_FILE
from posepipe.io.runs import HISTORY_FILE, TRIAL_MANIFEST
from posepipe.models.heads import GroupedBatchNorm1d, GroupLayout
from posepipe.models.losses import per_sample_loss
from posepipe.models.network import PoseNetwork
from posepipe.training.augment import apply_augmentation, rows_of_categories, sample_augmentation
from posepipe.training.config import NetworkConfig, OptimConfig, TrainConfig
from posepipe.training.data import MemoryData, TrainDataset, TrainingData, preload_bytes
from posepipe.training.devices import ddp_options, host_to_device, loader_workers
from posepipe.training.monitor import Monitor, monitor_steps
from posepipe.training.seeds import TrialSeeds

MODEL_FORMAT = "posepipe-train-model"
# steps between two reads of the step losses and training errors kept on the device (and at
# every epoch's end): the only places a step waits for the GPU, the monitor's measurements aside
READ_EVERY = 32


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1

    @classmethod
    def current(cls) -> DistInfo:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return cls(dist.get_rank(), dist.get_world_size())
        return cls()

    @property
    def main(self) -> bool:
        return self.rank == 0


def bf16_native(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 matrix products natively (CUDA with bf16; a CPU with
    AMX tiles or AVX512-BF16)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        cpu = getattr(torch, "cpu", None)
        checks = [getattr(cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
        return any(bool(check()) for check in checks if check is not None)
    return False


def resolve_precision(name: str, device: torch.device, backbone: str) -> str:
    """``fp32`` or ``bf16`` for the manifest's ``precision``: ``auto`` is bf16 when the device
    computes it natively and the network is not one kept in fp32
    (:data:`posepipe.models.backbones.FP32_BY_DEFAULT`: the small CNN), else fp32; ``bf16`` on a
    device without native bf16 is an InputError (it would be emulated, slower than fp32)."""
    from posepipe.core.errors import InputError
    from posepipe.models.backbones import FP32_BY_DEFAULT

    if name == "fp32":
        return "fp32"
    native = bf16_native(device)
    if name == "bf16":
        if not native:
            raise InputError(f"precision bf16 but this {device.type} has no native bfloat16 "
                             "(CPU: AMX or AVX512-BF16; CUDA: compute capability 8.0+)", path="manifest",
                             hint="use --precision auto or fp32")
        return "bf16"
    return "bf16" if native and backbone not in FP32_BY_DEFAULT else "fp32"


def resolve_compile(setting: bool | str) -> bool:
    """Whether the training step runs through ``torch.compile`` (``compile`` of the manifest):
    ``auto`` is off. Measured (bench/train.py --compile, docs/train.md): the CPU recipe's compiled
    step is slower (0.85x), ResNet-50 on a CPU gains 1.24x after a compile of about 100 s, and
    neither bf16 nor a GPU has measured it yet."""
    return setting is True


def learning_rate(optim: OptimConfig, span: Phase, epoch: int, step: int, steps: int) -> float:
    """The learning rate of ``step`` (0-based) of global ``epoch`` (0-based), for a schedule that
    runs over ``span`` (its ``start`` epoch and ``epochs``: a phase, or the whole trial; see
    :func:`schedule_span`): ``epoch`` multiplies ``lr`` by ``lr_decay`` after every epoch;
    ``cosine`` warms up linearly over ``warmup_steps``, then falls as a cosine to 0 at the span's
    last step."""
    if optim.schedule == "epoch":
        return optim.lr * optim.lr_decay ** (epoch - span.start)
    t = (epoch - span.start) * steps + step
    total = span.epochs * steps
    warm = min(optim.warmup_steps, total - 1)
    if t < warm:
        return optim.lr * (t + 1) / (warm + 1)
    return optim.lr * 0.5 * (1.0 + math.cos(math.pi * (t - warm) / max(total - warm, 1)))


# --------------------------------------------------------------------------- files

def atomic_write_bytes(path: Path, data: bytes) -> None:
    """A run file written to a temporary file, fsynced and renamed, so that a kill -9 leaves only
    whole files (the one write the resume test stops)."""
    write_bytes_atomically(path, data, fsync=True)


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


def phases(config: TrainConfig) -> list[Phase]:
    """``loss.warmup_epochs`` epochs of ``loss.warmup_model`` (if any), then ``epochs`` epochs of
    the model's own loss."""
    loss = config.loss
    out = []
    if loss.warmup_model and loss.warmup_epochs > 0:
        out.append(Phase(loss.warmup_model, 0, loss.warmup_epochs))
    start = out[0].epochs if out else 0
    out.append(Phase(config.model, start, config.epochs))
    return out


def phase_loss(config: TrainConfig, phase: Phase) -> dict:
    """The loss settings of ``phase``: the model's own ``loss.alpha``, or for a warm-up phase the
    warm-up model's (``loss.warmup_alpha``; 1 for M_S / M_S+, the paper's)."""
    warm = phase.model != config.model
    return {"alpha": float(config.loss.warmup_alpha if warm else config.loss.alpha)}


def schedule_span(optim: OptimConfig, plan: list[Phase], epoch: int) -> Phase:
    """The epochs one optimiser and one schedule run over at ``epoch``: the whole trial (default,
    the released code), or with ``optim.restart_per_phase`` the epoch's phase."""
    if optim.restart_per_phase:
        return phase_of(plan, epoch)
    return Phase(plan[-1].model, 0, plan[-1].start + plan[-1].epochs)


def phase_schedule(optim: OptimConfig, plan: list[Phase], epoch: int, steps: int = 1) -> tuple[bool, float]:
    """``(fresh_optimiser, lr at the epoch's first step)`` of ``epoch`` (see :func:`schedule_span`)."""
    span = schedule_span(optim, plan, epoch)
    return epoch == span.start, learning_rate(optim, span, epoch, 0, steps)


def phase_of(plan: list[Phase], epoch: int) -> Phase:
    for p in plan:
        if p.start <= epoch < p.start + p.epochs:
            return p
    raise IndexError(epoch)


# --------------------------------------------------------------------------- model

def build_network(settings: NetworkConfig, network_config: dict, data: TrainingData, trial_seed: int) -> PoseNetwork:
    """The trial's network (``network_config``: :func:`posepipe.training.run.network_config`),
    initialised from ``trial_seed`` without touching the global RNG, with the dictionary's key
    poses."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(trial_seed)
        model = PoseNetwork(network_config, pretrained=settings.pretrained, weights=settings.weights,
                            freeze=settings.freeze)
    if data.dictionary is not None:
        model.centers.copy_(torch.from_numpy(data.dictionary.centers))
    return model


def make_optimizer(model: torch.nn.Module, optim: OptimConfig) -> torch.optim.Optimizer:
    """Adam (``weight_decay`` added to the gradient, the paper's) or AdamW (decoupled decay),
    with multi-tensor ``foreach`` steps (one kernel over every tensor, not a loop)."""
    params = [p for p in model.parameters() if p.requires_grad]
    cls = torch.optim.AdamW if optim.name == "adamw" else torch.optim.Adam
    return cls(params, lr=optim.lr, betas=(optim.beta1, optim.beta2), eps=optim.eps,
               weight_decay=optim.weight_decay, foreach=True)


def error_rotations(model_name: str, repr: str, outputs: dict, target: torch.Tensor,
                    centers: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's predicted and true rotation matrices (N, 3, 3) in float64, on the outputs'
    device (nothing is read back: :func:`median_error_deg` reads them later)."""
    from posepipe.models.losses import predict_rotmat, to_rotmat

    with torch.no_grad():
        out64 = {key: v.detach().double() for key, v in outputs.items()}
        pred = predict_rotmat(model_name, repr, out64, None if centers is None else centers.double())
        true = to_rotmat(repr, target.double())
    return pred, true


def median_error_deg(pred: torch.Tensor, true: torch.Tensor) -> float:
    """Median geodesic error (degrees) between rotation matrices (N, 3, 3) (read to the host)."""
    from posepipe.geometry.so3 import rotmat_geodesic_distance

    return float(np.degrees(np.median(rotmat_geodesic_distance(pred.cpu().numpy(), true.cpu().numpy()))))


def train_error_deg(model_name: str, repr: str, outputs: dict, target: torch.Tensor,
                    centers: torch.Tensor | None) -> float:
    """Median geodesic error (degrees) of the batch's predictions against its targets (the
    training-split error of one step, before the step's update)."""
    return median_error_deg(*error_rotations(model_name, repr, outputs, target, centers))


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


def _loader_worker_init(worker_id: int) -> None:
    """Each DataLoader worker decodes and warps with one OpenCV thread (OpenCV would start one a
    core in every worker; the workers are the parallelism)."""
    import cv2

    cv2.setNumThreads(1)


class _EpochBatches:
    """The batch sampler of a trial's one DataLoader: the batches of the epoch being read (set
    before each epoch), so that persistent workers, with their decoded-photo caches, serve
    every epoch."""

    def __init__(self) -> None:
        self.batches: list[list[tuple[int, int]]] = []

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


class StepValues:
    """The step losses and training errors of the steps since the last read, kept on the device.

    A step queues its loss sum and its predicted and true rotations (:func:`error_rotations`);
    :meth:`read` waits for the GPU once, sums the losses over the processes (one all-reduce) and
    gives the numbers the history records, the same values a read at every step gives."""

    def __init__(self, info: DistInfo, global_batch: int):
        self.info, self.global_batch = info, global_batch
        self.loss_sums: list[torch.Tensor] = []
        self.rotations: list[tuple[torch.Tensor, torch.Tensor]] = []

    def __len__(self) -> int:
        return len(self.loss_sums)

    def add(self, loss_sum: torch.Tensor, pred: torch.Tensor, true: torch.Tensor) -> None:
        self.loss_sums.append(loss_sum)
        self.rotations.append((pred, true))

    def read(self) -> tuple[list[float], list[float]]:
        """``(losses, errors)`` of the queued steps: each step's mean loss over the global batch
        and its median training error (degrees); the queue is emptied."""
        if not self.loss_sums:
            return [], []
        sums = torch.stack(self.loss_sums)
        if self.info.world > 1:
            import torch.distributed as dist

            dist.all_reduce(sums)
        losses = [value / self.global_batch for value in sums.tolist()]
        errors = [median_error_deg(pred, true) for pred, true in self.rotations]
        self.loss_sums, self.rotations = [], []
        return losses, errors


def _no_log(line: str) -> None:
    pass


@dataclass
class TrainSetup:
    """What every trial of a run shares: its settings, data, the network's config
    (:func:`posepipe.training.run.network_config`), device, process group, log and held-out
    monitor (:class:`posepipe.training.monitor.Monitor`, main process only; None: off)."""

    config: TrainConfig
    data: TrainingData
    network_config: dict
    device: torch.device
    info: DistInfo = field(default_factory=DistInfo)
    log: Callable[[str], None] = print
    monitor: Monitor | None = None

    @property
    def per_category(self) -> int:
        return self.config.data.per_category

    @property
    def steps(self) -> int:
        """Steps an epoch."""
        return steps_per_epoch(self.data, self.per_category, self.config.data.steps_per_epoch)

    @property
    def global_batch(self) -> int:
        """Samples of a step over every process: 2 r a category."""
        return len(self.data.classes) * self.per_category * 2

    @property
    def categories(self) -> list[int]:
        """The categories this process trains (``rank::world``)."""
        return rank_categories(len(self.data.classes), self.info.rank, self.info.world)


def _from_main(info: DistInfo, value):
    """``value`` of the main process, on every process."""
    if info.world == 1:
        return value
    import torch.distributed as dist

    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def train_trial(setup: TrainSetup, trial: int, folder: Path, stop_after_steps: int | None = None) -> list[dict]:
    """Train (or resume, or skip if finished) trial ``trial``; returns the epoch history.

    ``folder`` is the trial's scratch folder: ``checkpoint-epoch<j>.pt`` after epoch j, then
    ``history.json``, ``manifest.json`` and last ``model.pt`` (its presence marks the trial
    finished). ``stop_after_steps`` (tests) raises KeyboardInterrupt after that many steps of this
    call, like an interruption. With a monitor, each epoch's ``monitor`` list holds the held-out
    MedErr at the steps of :func:`posepipe.training.monitor.monitor_steps`.
    """
    info = setup.info
    if info.main:
        folder.mkdir(parents=True, exist_ok=True)
    if _from_main(info, info.main and (folder / MODEL_FILE).exists()):
        return json.loads((folder / HISTORY_FILE).read_text())["epochs"] if info.main else []
    return _Trial(setup, trial, folder).run(stop_after_steps)


class _Trial:
    """One trial in training: its network (resumed from the newest checkpoint, if any), optimiser
    and history; :meth:`run` trains the epochs it has left."""

    def __init__(self, setup: TrainSetup, trial: int, folder: Path):
        config, info = setup.config, setup.info
        self.setup, self.config, self.info, self.trial, self.folder = setup, config, info, trial, folder
        self.log = setup.log
        self.plan = phases(config)
        self.total = self.plan[-1].start + self.plan[-1].epochs
        self.seeds = TrialSeeds(config.seed, trial)
        self.model = build_network(config.network, setup.network_config, setup.data, self.seeds.network)
        self.model = self.model.to(setup.device)
        self.precision = resolve_precision(config.precision, setup.device, config.network.backbone)
        self.channels_last = self.precision == "bf16"
        self.memory_format = torch.channels_last if self.channels_last else torch.contiguous_format
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        if resolve_compile(config.compile):
            self.model.compile_features()
        self.steps, self.global_batch = setup.steps, setup.global_batch
        self.history: list[dict] = []
        self.start = 0
        self.state = self.resume()
        self.train_model = self.model
        if info.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            device = setup.device
            self.train_model = DistributedDataParallel(self.model, **ddp_options(),
                                                       device_ids=[device.index] if device.type == "cuda" else None)
        self.optimizer: torch.optim.Optimizer | None = None
        self.memory = None
        if config.data.preloads(preload_bytes(setup.data)):
            log = self.log if info.main else _no_log
            self.memory = MemoryData(setup.data, log=log)
            self.memory.place(setup.device, log=log)
        self.dataset = TrainDataset(setup.data)
        self.data_loader: torch.utils.data.DataLoader | None = None
        self.epoch_batches = _EpochBatches()
        self.centers = self.model.centers
        self.augment_rows = rows_of_categories(setup.categories, self.global_batch // len(setup.data.classes))
        self.layout_key: bytes | None = None
        self.layout_of_batch: GroupLayout | None = None
        self.values = StepValues(info, self.global_batch)
        self.last_loss: float | None = None
        self.done_steps = 0
        self.merged_at = 0  # done_steps when the ranks' buffers were last made equal (equal at the start)
        # every rank knows the measuring steps: the BatchNorm statistics are merged on all before one
        self.measure_at = monitor_steps(config.monitor.every, self.steps, self.total)

    def resume(self) -> dict | None:
        """The newest checkpoint of the main process (on every process), its network, history and
        epoch taken over; None when the trial starts afresh."""
        info = self.info
        state = _from_main(info, latest_checkpoint(self.folder, self.total) if info.main else None)
        if state is not None:
            self.model.load_state_dict(state["model"])
            self.history, self.start = state["history"], state["epoch"]
            if info.main:
                self.log(f"trial {self.trial}: resuming after epoch {self.start} from "
                         f"{checkpoint_path(self.folder, self.start)}")
        return state

    def autocast(self):
        """The forward's precision context: bf16 autocast, or none (fp32)."""
        if self.precision == "bf16":
            return torch.autocast(self.setup.device.type, dtype=torch.bfloat16)
        return nullcontext()

    def run(self, stop_after_steps: int | None) -> list[dict]:
        try:
            for epoch in range(self.start, self.total):
                self.history.append(self.train_epoch(epoch, stop_after_steps))
                if self.info.main:
                    self.write_checkpoint(epoch)
        finally:
            self.data_loader = None  # its persistent workers end with it
        if self.info.main:
            self.write_finished()
        if self.info.world > 1:
            import torch.distributed as dist

            dist.barrier()
        return self.history

    # ------------------------------------------------------------------ one epoch

    def train_epoch(self, epoch: int, stop_after_steps: int | None) -> dict:
        """Train global ``epoch`` (0-based); its history record."""
        phase = phase_of(self.plan, epoch)
        span = schedule_span(self.config.optim, self.plan, epoch)
        fresh, lr = phase_schedule(self.config.optim, self.plan, epoch, self.steps)
        self.prepare_optimizer(epoch, fresh)
        loader = self.loader(epoch)
        self.model.train()
        bar = progress(total=self.steps, desc=f"trial {self.trial} epoch {epoch + 1}/{self.total} ({phase.model})",
                       unit="step", disable=not self.info.main)
        step_losses: list[float] = []
        step_errors: list[float] = []
        monitored: list[dict] = []
        if epoch == 0:
            self.measure(0, phase, monitored)
        tic = time.monotonic()
        samples = 0
        with bar:
            for step, batch in enumerate(loader):
                self.train_step(batch, phase, span, epoch, step)
                samples += self.global_batch
                self.done_steps += 1
                if len(self.values) >= READ_EVERY:
                    self.read_values(step_losses, step_errors)
                rate = samples / max(time.monotonic() - tic, 1e-9)
                shown = "" if self.last_loss is None else f" loss {self.last_loss:.4f}"
                bar.set_postfix_str(f"epoch {epoch + 1} step {step + 1}/{self.steps}{shown} {rate:.1f} samples/s",
                                    refresh=False)
                bar.update(1)
                self.measure(epoch * self.steps + step + 1, phase, monitored)
                if stop_after_steps is not None and self.done_steps >= stop_after_steps:
                    raise KeyboardInterrupt(f"stopped after {self.done_steps} steps (test)")
        self.read_values(step_losses, step_errors)
        self.merge_buffers()
        seconds = time.monotonic() - tic
        record = {"epoch": epoch + 1, "model": phase.model, "lr": lr, "steps": self.steps, "samples": samples,
                  "loss": float(np.mean(step_losses)), "step_losses": step_losses,
                  "step_train_errors_deg": step_errors, "precision": self.precision,
                  "channels_last": self.channels_last}
        if self.setup.monitor is not None:
            record["monitor"] = monitored
        if self.info.main:
            self.log(f"trial {self.trial} epoch {epoch + 1}/{self.total} ({phase.model}): loss {record['loss']:.4f}, "
                     f"{samples / max(seconds, 1e-9):.1f} samples/s")
        return record

    def read_values(self, losses: list[float], errors: list[float]) -> None:
        """Read the queued steps' losses and errors from the device into ``losses`` / ``errors``."""
        new_losses, new_errors = self.values.read()
        losses += new_losses
        errors += new_errors
        if new_losses:
            self.last_loss = new_losses[-1]

    def merge_buffers(self) -> None:
        """Make the ranks' buffers equal (:func:`merge_buffers`) unless no step ran since they were."""
        if self.merged_at != self.done_steps:
            merge_buffers(self.model, self.info)
            self.merged_at = self.done_steps

    def prepare_optimizer(self, epoch: int, fresh: bool) -> None:
        """A new optimiser at the first epoch and where a schedule span starts; a resumed trial's
        from its checkpoint when it resumes within a span."""
        if self.optimizer is None or fresh:
            self.optimizer = make_optimizer(self.model, self.config.optim)
            state = self.state
            if state is not None and epoch == self.start and not fresh and state.get("optimizer"):
                self.optimizer.load_state_dict(state["optimizer"])

    def loader(self, epoch: int):
        """The epoch's batches: index gathers of the preloaded images, or the trial's DataLoader
        (its workers persistent across epochs when ``data.persistent``)."""
        batches = epoch_batches(self.setup.data, self.setup.per_category, self.steps, self.seeds.seed,
                                self.seeds.trial, epoch, self.setup.categories)
        if self.memory is not None:
            return (self.memory.batch(items) for items in batches)
        self.epoch_batches.batches = batches
        if self.data_loader is None:
            data, device = self.config.data, self.setup.device
            workers = loader_workers(data.workers, device)
            if self.info.main and workers:
                self.log(f"reading batches with {workers} DataLoader workers")
            self.data_loader = torch.utils.data.DataLoader(
                self.dataset, batch_sampler=self.epoch_batches, num_workers=workers, collate_fn=_collate,
                pin_memory=data.pin_memory and device.type == "cuda", worker_init_fn=_loader_worker_init,
                persistent_workers=data.persistent and workers > 0, prefetch_factor=data.prefetch if workers else None)
        return self.data_loader

    def train_step(self, batch: dict, phase: Phase, span: Phase, epoch: int, step: int) -> None:
        """One optimiser step. Its loss (summed over this process's samples) and training-batch
        rotations (before the update) stay on the device, queued in :attr:`values`: the step reads
        nothing back from the GPU."""
        device, optimizer = self.setup.device, self.optimizer
        torch.manual_seed(self.seeds.step(epoch, step))
        step_lr = learning_rate(self.config.optim, span, epoch, step, self.steps)
        for group in optimizer.param_groups:
            group["lr"] = step_lr
        images = self.images(batch, epoch, step)
        layout = self.layout(batch["category"])
        category, target, label, soft_label = (host_to_device(batch[key], device)
                                               for key in ("category", "target", "label", "soft_label"))
        with self.autocast():
            outputs = self.train_model(images, category, layout=layout, passes=self.passes(batch["source"]))
        # losses, geodesic distances and log / exp maps in float32 whatever the precision
        outputs = {key: v.float() for key, v in outputs.items()}
        sample_centers = self.centers[category] if self.centers.shape[1] else None
        repr = self.config.repr
        losses = per_sample_loss(phase.model, repr, outputs, target, label, soft_label, sample_centers,
                                 **phase_loss(self.config, phase))
        pred, true = error_rotations(phase.model, repr, outputs, target, sample_centers)
        # each process holds its categories' samples of the global batch: scaled so, DDP's average of
        # the processes' gradients is the gradient of the global batch's mean loss
        loss = losses.sum() * (self.info.world / self.global_batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        self.values.add(losses.detach().sum(), pred, true)

    def layout(self, category: torch.Tensor) -> GroupLayout:
        """The per-category layout of a batch, from its categories on the host (the same for every
        balanced batch of a trial: made once, its index tensors copied to the device once)."""
        key = category.numpy().tobytes()
        if key != self.layout_key:
            self.layout_of_batch = GroupLayout(category, self.model.head.categories, self.setup.device)
            self.layout_key = key
        assert self.layout_of_batch is not None
        return self.layout_of_batch

    def passes(self, source: torch.Tensor) -> list[torch.Tensor] | None:
        """The forward passes of a batch (``network.batch_statistics``): with ``source`` one a
        training source present (rendered, then real; index tensors made on the host from the
        batch's ``source``), else None (one pass)."""
        if self.config.network.batch_statistics != "source":
            return None
        rows = [torch.nonzero(source == value).squeeze(1) for value in (RENDERED, REAL)]
        return [r.to(self.setup.device, non_blocking=True) for r in rows if len(r)]

    def images(self, batch: dict, epoch: int, step: int) -> torch.Tensor:
        """The batch's images as the network's input: augmented (``[augment]``) in [0, 1], then
        standardised, in the precision's memory format."""
        model, augment = self.model, self.config.augment
        images = model.unit_float(host_to_device(batch["image"], self.setup.device))
        if augment.active:
            draws = torch.Generator().manual_seed(self.seeds.augment(epoch, step))
            params = sample_augmentation(augment, self.global_batch, draws)
            images = apply_augmentation(images, params.select(self.augment_rows))
        images = model.standardise(images)
        return images.contiguous(memory_format=self.memory_format)

    def measure(self, global_step: int, phase: Phase, into: list) -> None:
        """The monitor's held-out MedErr after ``global_step`` steps, where it measures: every
        rank first merges its BatchNorm statistics (each category's from the rank that trains
        it), so the main process measures the network the ranks train together."""
        if global_step not in self.measure_at:
            return
        self.merge_buffers()
        if self.setup.monitor is not None:
            errors = self.setup.monitor.errors(self.model, phase.model, self.config.repr, self.autocast,
                                               self.memory_format)
            into.append({"step": global_step, **errors})
            self.log(f"trial {self.trial} step {global_step}: held-out MedErr " +
                     ", ".join(f"{split} {value:.1f} deg" for split, value in errors.items()))

    # ------------------------------------------------------------------ files

    def write_checkpoint(self, epoch: int) -> None:
        # the history through JSON: fresh objects, so pickle's memo (shared floats) is the same
        # whether the history was built in this process or loaded from a checkpoint
        atomic_write_bytes(checkpoint_path(self.folder, epoch + 1), torch_bytes(
            {"epoch": epoch + 1, "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
             "history": json.loads(json.dumps(self.history))}))

    def write_finished(self) -> None:
        seed = self.seeds.network
        atomic_write_bytes(self.folder / HISTORY_FILE, json_bytes({"trial": self.trial, "seed": seed,
                                                                   "epochs": self.history}))
        atomic_write_bytes(self.folder / TRIAL_MANIFEST, json_bytes({**self.config.recorded(), "trial": self.trial,
                                                                     "trial_seed": seed}))
        # model.pt last: its presence marks the trial finished
        atomic_write_bytes(self.folder / MODEL_FILE, torch_bytes(model_file(self.model.config,
                                                                            self.model.state_dict())))
