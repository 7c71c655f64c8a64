"""Where training and prediction run: the device a name means, the process group of a torchrun
launch, copies to the device that do not block, and the torch APIs that changed between the
releases posepipe accepts.

Device names (the manifests' ``device``): ``auto`` (the GPU of this process where torch sees
one, else the CPU), ``cpu``, ``cuda`` (the GPU of this process: ``LOCAL_RANK`` under torchrun,
else GPU 0) and ``cuda:N`` (GPU N). A name torch cannot honour is one
:class:`~posepipe.core.errors.InputError` line, never a silent CPU or another GPU.

Several processes (torchrun): one GPU a process on a node, ``cuda:LOCAL_RANK``; the backend
follows the device the manifest resolves to (``nccl`` for CUDA, ``gloo`` for the CPU), and more
processes on a node than it has GPUs is refused before any process group is formed
(:func:`process_group_plan`).
"""

from __future__ import annotations

import inspect
import os
from dataclasses import dataclass

import torch

from posepipe.core.errors import InputError


def local_rank() -> int:
    """This process's index on its node (torchrun's ``LOCAL_RANK``; 0 without torchrun)."""
    return int(os.environ.get("LOCAL_RANK", "0"))


def local_world() -> int:
    """Processes on this node (torchrun's ``LOCAL_WORLD_SIZE``; 1 without torchrun)."""
    return int(os.environ.get("LOCAL_WORLD_SIZE", "1"))


def resolve_device(name: str) -> torch.device:
    """The torch device of a device name (see the module's docstring); an InputError line for a
    name torch cannot honour here (no CUDA, or no GPU of that index)."""
    text = str(name).strip()
    if text == "auto":
        text = "cuda" if torch.cuda.is_available() else "cpu"
    if text == "cpu":
        return torch.device("cpu")
    kind, _, index = text.partition(":")
    if kind != "cuda" or (index and not index.isdigit()):
        raise InputError(f"unknown device {name!r}", hint="auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise InputError(f"device {name} but torch sees no CUDA device", hint="use device cpu or auto")
    count = torch.cuda.device_count()
    gpu = int(index) if index else local_rank()
    if gpu >= count:
        which = f"GPU {gpu}" if index else f"GPU {gpu} (LOCAL_RANK {gpu})"
        raise InputError(f"device {name}: no {which}, torch sees {count} GPU{'s' if count != 1 else ''} "
                         f"(0..{count - 1})", hint=f"use cuda:0 .. cuda:{count - 1}, or at most {count} "
                                                   "processes a node")
    return torch.device("cuda", gpu)


@dataclass(frozen=True)
class ProcessGroupPlan:
    """How one torchrun process joins the others: the backend, and for NCCL the GPU it binds
    (``torch.cuda.set_device`` and ``init_process_group(device_id=...)``)."""

    backend: str  # nccl | gloo
    device: torch.device

    @property
    def device_id(self) -> torch.device | None:
        return self.device if self.backend == "nccl" else None


def process_group_plan(device_name: str) -> ProcessGroupPlan:
    """The process group of this process for a run on ``device_name`` (the effective manifest's
    ``device``): NCCL bound to ``cuda:LOCAL_RANK`` where it resolves to CUDA, gloo on the CPU.
    More processes on this node than GPUs is one InputError line. ``cuda:N`` binds GPU N where this
    node runs one process, and is one InputError line where it runs several: they cannot all
    train on GPU N, and each takes the GPU of its ``LOCAL_RANK``."""
    name = str(device_name).strip()
    if not (name.startswith("cuda") or (name == "auto" and torch.cuda.is_available())):
        return ProcessGroupPlan("gloo", resolve_device(name))
    if not torch.cuda.is_available():
        resolve_device(name)  # the line that says so
    gpus, processes = torch.cuda.device_count(), local_world()
    if processes > gpus:
        raise InputError(f"torchrun starts {processes} processes on this node but torch sees {gpus} "
                         f"GPU{'s' if gpus != 1 else ''}: training on CUDA takes one GPU a process",
                         hint=f"--nproc-per-node {gpus}, or --set device=cpu (gloo)")
    if ":" in name:
        if processes > 1:
            raise InputError(f"device {name} under torchrun with {processes} processes on this node: each "
                             "process trains on the GPU of its LOCAL_RANK, not all on one",
                             hint="--set device=cuda (CUDA_VISIBLE_DEVICES picks the node's GPUs)")
        return ProcessGroupPlan("nccl", resolve_device(name))
    return ProcessGroupPlan("nccl", resolve_device("cuda"))


def host_to_device(tensor: torch.Tensor, device: torch.device) -> torch.Tensor:
    """``tensor`` on ``device`` without the host waiting for the GPU: to CUDA from page-locked
    memory (pinned here when it is not) with ``non_blocking``; a no-op on the CPU. The pinned
    block comes from torch's caching host allocator, which reuses it only once the copy is done."""
    if tensor.device == device:
        return tensor
    if device.type != "cuda":
        return tensor.to(device)
    if tensor.device.type == "cpu" and not tensor.is_pinned():
        tensor = tensor.pin_memory()
    return tensor.to(device, non_blocking=True)


def ddp_options(ddp_class=None) -> dict:
    """The keywords that keep ``DistributedDataParallel`` from broadcasting rank 0's buffers at
    every forward (each rank's BatchNorm statistics are its own until
    :func:`posepipe.training.loop.merge_buffers`): ``forward_sync_buffers=False`` where the
    constructor takes it (torch 2.13 on, where ``broadcast_buffers`` is deprecated), else
    ``broadcast_buffers=False`` (torch 2.11 and 2.12). Read from the constructor's signature,
    not from a version string."""
    if ddp_class is None:
        from torch.nn.parallel import DistributedDataParallel as ddp_class
    if "forward_sync_buffers" in inspect.signature(ddp_class.__init__).parameters:
        return {"forward_sync_buffers": False}
    return {"broadcast_buffers": False}


# the DataLoader profile of `data.workers = "auto"`: on CUDA the node's cores shared among its
# processes, CORES_KEPT of each process's share left to it (the training process and the
# pin-memory thread), at most CUDA_WORKERS (12 on a 16-core one-GPU machine); on the CPU
# CPU_WORKERS (the training itself needs the cores)
CUDA_WORKERS, CORES_KEPT, CPU_WORKERS = 12, 2, 2


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def loader_workers(workers: int | str, device: torch.device, cores: int | None = None,
                   processes: int | None = None) -> int:
    """DataLoader worker processes for ``data.workers`` (a count, or ``auto``: the profile
    above) on ``device``."""
    if workers != "auto":
        return int(workers)
    if device.type != "cuda":
        return CPU_WORKERS
    share = (available_cores() if cores is None else cores) // max(1, local_world() if processes is None else processes)
    return max(1, min(CUDA_WORKERS, share - CORES_KEPT))
