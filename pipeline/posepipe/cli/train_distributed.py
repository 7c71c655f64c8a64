"""Multi-process and multi-host training of the train stage through torch.distributed.

Launch with torchrun (every process runs this module)::

    torchrun --nproc-per-node 2 -m posepipe.cli.train_distributed mg+ --workdir W --set epochs=1
    torchrun --nproc-per-node 2 -m posepipe.cli.train_distributed mg+ --workdir W --epochs 1 --backbone small
    torchrun --nnodes 2 --node-rank 0 --master-addr HOST --nproc-per-node 4 \\
        -m posepipe.cli.train_distributed mg+ --workdir /shared/W

MODEL and the flags are those of ``posepipe train`` (parsed by the same code,
:func:`posepipe.cli.app.parse_stage_flags`); ``--set KEY=VALUE`` sets any manifest key.
Rank 0 plans and runs the stage through the executor (work-directory lock, cache, scratch
checkpoints, output folder); the other ranks train with the same manifest and write nothing.
Backend: from the device the effective manifest resolves to (``device`` of train.toml, the
model's file, ``--manifest`` and the flags; ``auto`` is CUDA where torch sees a GPU): ``nccl``
for CUDA, each process bound to the GPU of its ``LOCAL_RANK`` (``torch.cuda.set_device`` and
``init_process_group(device_id=...)``), and more processes on a node than it has GPUs refused in
one line; ``gloo`` for the CPU. The work directory's input files must be readable at the same
path on every host. Each rank trains
the categories ``rank::world`` of every balanced batch (see :mod:`posepipe.training.loop`), so
with the GroupNorm small CNN the result equals one process up to float rounding; with
torchvision backbones their BatchNorm statistics are per rank (averaged at epoch ends).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace


def parse_sets(items: list[str]) -> dict:
    """``--set KEY=VALUE`` items to train manifest values (the CLI's flag conversion)."""
    from posepipe.cli.flags import parse_sets as parse
    from posepipe.core.registry import load

    return parse(load("train"), items)


def train_values(argv: list[str]) -> dict:
    """MODEL and ``posepipe train`` flags to manifest values, parsed as ``posepipe train`` does."""
    from posepipe.cli.app import parse_stage_flags
    from posepipe.core.registry import load

    return parse_stage_flags(load("train"), argv, "python -m posepipe.cli.train_distributed")


def run_device(values: dict, manifest_file: str | None) -> str:
    """The ``device`` of the run's effective manifest (what rank 0 will plan), read by every
    rank before the process group exists: its backend depends on it."""
    from posepipe.core.manifest import effective_manifest
    from posepipe.core.registry import load

    return str(effective_manifest(load("train"), values, manifest_file)["device"])


def join_process_group(device: str) -> None:
    """This process into torchrun's group: NCCL bound to its GPU, or gloo
    (:func:`posepipe.training.devices.process_group_plan`)."""
    import torch
    import torch.distributed as dist

    from posepipe.training.devices import process_group_plan

    plan = process_group_plan(device)
    if plan.backend == "nccl":
        torch.cuda.set_device(plan.device)
        dist.init_process_group(backend="nccl", device_id=plan.device_id)
    else:
        dist.init_process_group(backend="gloo")


def main(argv: list[str] | None = None) -> int:
    import torch.distributed as dist

    from posepipe.core.errors import PosepipeError

    parser = argparse.ArgumentParser(prog="python -m posepipe.cli.train_distributed", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False,
                                     epilog="MODEL and every flag of `posepipe train` (see its --help) are "
                                            "accepted too, e.g. --epochs 1 --backbone small.")
    parser.add_argument("--workdir", default="posepipe-work")
    parser.add_argument("--manifest", dest="manifest_file", default=None)
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="a manifest key, e.g. --set epochs=1 --set network.backbone=small")
    parser.add_argument("--force", action="store_true")
    args, train_argv = parser.parse_known_args(argv)
    try:
        values = {**train_values(train_argv), **parse_sets(args.sets)}
        join_process_group(run_device(values, args.manifest_file))
        try:
            return _run(args, values)
        finally:
            dist.destroy_process_group()
    except PosepipeError as exc:
        print(f"posepipe: error: {exc.line()}", file=sys.stderr)
        return exc.exit_code


def _run(args, values: dict) -> int:
    import torch.distributed as dist

    from posepipe.core.executor import execute_stage, plan_stage
    from posepipe.core.lock import workdir_lock
    from posepipe.core.registry import load
    from posepipe.training.run import train_all

    stage = load("train")
    workdir = Path(args.workdir).absolute()
    rank = dist.get_rank()
    if rank == 0:
        with workdir_lock(workdir, command="posepipe.cli.train_distributed"):
            plan = plan_stage(stage, workdir, values, args.manifest_file)
            run_it = args.force or not plan.up_to_date
            box = [(plan.manifest, {k: str(v) for k, v in plan.inputs.items()}, run_it and not plan.missing)]
            dist.broadcast_object_list(box, src=0)
            if not run_it:
                print(f"train: up to date, nothing to do\n{plan.output}")
                return 0
            result = execute_stage(stage, workdir, plan=plan, force=args.force, log=print)
            if result.summary:
                print(result.summary.rstrip())
            print(f"train: done in {result.seconds:.1f} s with {dist.get_world_size()} processes "
                  f"({dist.get_backend()})\n{result.output}")
        return 0
    box = [None]
    dist.broadcast_object_list(box, src=0)
    manifest, paths, run_it = box[0]
    if not run_it:
        return 0
    # ranks > 0 never read or write the scratch folder (rank 0 holds the checkpoints)
    inputs = SimpleNamespace(paths={k: Path(v) for k, v in paths.items()}, scratch=workdir / ".posepipe-unused",
                             output=None,
                             log=lambda line: None)
    from posepipe.training.config import TrainConfig

    # built and checked as rank 0's run builds it, from the manifest rank 0 planned
    train_all(TrainConfig.from_manifest(manifest), inputs, write=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
