"""posepipe.training.devices on a machine without a GPU: CUDA's presence and GPU count mocked
(``torch.cuda.is_available``, ``torch.cuda.device_count``), torchrun's environment set."""

from __future__ import annotations

import pytest
import torch

from posepipe.core.errors import InputError
from posepipe.training import devices
from posepipe.training.devices import (
    ddp_options,
    host_to_device,
    loader_workers,
    process_group_plan,
    resolve_device,
)


@pytest.fixture
def gpus(monkeypatch):
    """``gpus(n)``: torch sees ``n`` CUDA devices (0: none)."""
    def set_gpus(n: int) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: n > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: n)
    monkeypatch.delenv("LOCAL_RANK", raising=False)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    return set_gpus


def test_auto_is_the_gpu_when_torch_sees_one_else_the_cpu(gpus):
    gpus(0)
    assert resolve_device("auto") == torch.device("cpu")
    gpus(2)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda") == torch.device("cuda", 0)
    assert resolve_device("cpu") == torch.device("cpu")


def test_a_gpu_index_torch_does_not_see_is_one_line_not_a_silent_cpu(gpus):
    gpus(1)
    with pytest.raises(InputError, match=r"device cuda:1: no GPU 1, torch sees 1 GPU \(0\.\.0\)"):
        resolve_device("cuda:1")
    gpus(2)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    gpus(0)
    with pytest.raises(InputError, match="device cuda:1 but torch sees no CUDA device"):
        resolve_device("cuda:1")
    with pytest.raises(InputError, match="unknown device 'mps'"):
        resolve_device("mps")
    with pytest.raises(InputError, match="unknown device 'cuda:x'"):
        resolve_device("cuda:x")


def test_each_local_rank_gets_its_own_gpu_and_never_wraps_around(gpus, monkeypatch):
    gpus(4)
    monkeypatch.setenv("LOCAL_RANK", "3")
    assert resolve_device("cuda") == torch.device("cuda", 3)
    assert resolve_device("auto") == torch.device("cuda", 3)
    monkeypatch.setenv("LOCAL_RANK", "5")  # previously cuda:1 (5 % 4), a second process on that GPU
    with pytest.raises(InputError, match=r"no GPU 5 \(LOCAL_RANK 5\), torch sees 4 GPUs"):
        resolve_device("cuda")


def test_the_backend_follows_the_resolved_device(gpus, monkeypatch):
    """NCCL bound to cuda:LOCAL_RANK wherever the manifest's device resolves to CUDA (``auto`` on a
    GPU machine included), gloo for the CPU (``cpu``, or ``auto`` without a GPU)."""
    monkeypatch.setenv("LOCAL_RANK", "2")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    gpus(4)
    for name in ("auto", "cuda"):
        plan = process_group_plan(name)
        assert (plan.backend, plan.device, plan.device_id) == ("nccl", torch.device("cuda", 2), torch.device("cuda", 2))
    plan = process_group_plan("cpu")
    assert (plan.backend, plan.device, plan.device_id) == ("gloo", torch.device("cpu"), None)
    gpus(0)
    plan = process_group_plan("auto")
    assert (plan.backend, plan.device) == ("gloo", torch.device("cpu"))
    with pytest.raises(InputError, match="device cuda but torch sees no CUDA device"):
        process_group_plan("cuda")


def test_more_processes_on_a_node_than_gpus_is_refused_in_one_line(gpus, monkeypatch):
    gpus(4)
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")
    with pytest.raises(InputError) as caught:
        process_group_plan("auto")
    assert caught.value.line() == ("torchrun starts 8 processes on this node but torch sees 4 GPUs: training on "
                                   "CUDA takes one GPU a process (--nproc-per-node 4, or --set device=cpu (gloo))")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert process_group_plan("auto").backend == "nccl"
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")
    assert process_group_plan("cpu").backend == "gloo"  # gloo ranks need no GPU


def test_a_gpu_index_under_torchrun_is_that_gpu_for_one_process_and_refused_for_several(gpus, monkeypatch):
    """``cuda:N`` binds NCCL to GPU N, the GPU the run trains on (``resolve_device``), where the
    node runs one process; with several it is one line, not every process on GPU N while NCCL
    binds each to its LOCAL_RANK."""
    gpus(4)
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
    plan = process_group_plan("cuda:3")
    assert (plan.backend, plan.device, plan.device_id) == ("nccl", torch.device("cuda", 3), torch.device("cuda", 3))
    assert plan.device == resolve_device("cuda:3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    with pytest.raises(InputError) as caught:
        process_group_plan("cuda:3")
    assert caught.value.line() == (
        "device cuda:3 under torchrun with 2 processes on this node: each process trains on the GPU of its "
        "LOCAL_RANK, not all on one (--set device=cuda (CUDA_VISIBLE_DEVICES picks the node's GPUs))")
    assert process_group_plan("cuda").device == torch.device("cuda", 1)


class _DDPFrom213:
    def __init__(self, module, device_ids=None, broadcast_buffers=None, forward_sync_buffers=None):
        pass


class _DDPBefore213:
    def __init__(self, module, device_ids=None, broadcast_buffers=True, init_sync=True):
        pass


def test_ddp_keeps_buffers_per_rank_with_the_keyword_its_torch_takes(monkeypatch):
    """``forward_sync_buffers`` exists from torch 2.13 (``broadcast_buffers`` deprecated there);
    torch 2.11 and 2.12 take only ``broadcast_buffers``: the keyword is read from the signature."""
    assert ddp_options(_DDPFrom213) == {"forward_sync_buffers": False}
    assert ddp_options(_DDPBefore213) == {"broadcast_buffers": False}
    import torch.nn.parallel

    for fake in (_DDPFrom213, _DDPBefore213):  # what the loop asks of the installed torch
        monkeypatch.setattr(torch.nn.parallel, "DistributedDataParallel", fake)
        fake(torch.nn.Linear(1, 1), **ddp_options())
    monkeypatch.undo()
    import inspect

    from torch.nn.parallel import DistributedDataParallel

    assert set(ddp_options()) <= set(inspect.signature(DistributedDataParallel.__init__).parameters)


def test_copies_to_the_cpu_are_no_copies():
    t = torch.arange(4)
    assert host_to_device(t, torch.device("cpu")) is t


def test_auto_workers_share_a_nodes_cores_on_cuda_and_stay_few_on_the_cpu(monkeypatch):
    cuda, cpu = torch.device("cuda", 0), torch.device("cpu")
    assert loader_workers("auto", cuda, cores=16, processes=1) == 12  # the GPU profile: a 16-core machine
    assert loader_workers("auto", cuda, cores=64, processes=1) == 12
    assert loader_workers("auto", cuda, cores=16, processes=4) == 2
    assert loader_workers("auto", cuda, cores=8, processes=1) == 6
    assert loader_workers("auto", cuda, cores=2, processes=2) == 1
    assert loader_workers("auto", cpu, cores=16, processes=1) == devices.CPU_WORKERS == 2
    assert loader_workers(5, cuda) == 5 and loader_workers(0, cpu) == 0
