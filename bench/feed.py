"""Speed of the training feed alone, without a GPU: the real recipe's data path from the HDF5 files
to the batch a training step takes.

    .venv/bin/python bench/feed.py [--workdir DIR] [--per-class 25] [--renders 40] [--batches 40]
                                   [--workers 1,2] [--model mg+] [--r 4]

The real recipe (the paper's): ResNet-50 at 224 px, batches of 96 drawn by the paper's sampler
(:func:`posepipe.datasets.sampler.epoch_batches`: for each of the 12 categories 4 rendered then
4 real samples), the real samples the 3D-jittered and flipped patches of ``jitter.h5``, the
rendered ones the images of ``rendered.h5``, the dictionary's labels and soft labels of the
``mg+`` model. The data are made once in ``DIR`` by the stages themselves (synthetic Pascal3D+
and Render-for-CNN releases, ``crop``, ``jitter`` lazily and ``--materialize``d, ``prepare
renderforcnn``, ``dictionary``) and kept between runs.

Measured, for the real samples lazy (each patch warped from its source photo in the loader)
and materialised (stored patches), in one process, the CPU time a sample of each step:

- ``sampler``: the epoch's batches (:func:`epoch_batches`);
- ``rendered``: a rendered image read and decoded, with its target and labels (``sample``):
  as ``prepare renderforcnn`` stores them (lz4, the codec of crops and jitter patches), and
  from a copy of ``rendered.h5`` whose images are stored in gzip level 1 (the stage's codec
  before lz4, and the one any HDF5 reader opens without plugins);
- ``real``: a jittered sample (``sample``): lazy, its photo decoded (the loader's cache of
  decoded photos, as configured, and with every sample decoding its photo: a real release has
  far more photos than a loader's cache holds) and warped, flipped where the sample is; or its
  stored patch read, decoded and mirrored where the sample is;
- ``collate``: the 96 samples stacked into tensors (the train loop's collate function);
- ``pin``: the batch's images copied into page-locked memory (the DataLoader's pinning;
  without CUDA a copy into a preallocated tensor of the same size stands for it);
- ``to input``: uint8 to float in [0, 1], standardised, channels_last (on a GPU after the
  copy; here the cost on the CPU, as the CPU path pays it).

Then the end-to-end rate of a ``torch.utils.data.DataLoader`` over the same batches (the train
loop's dataset, batch sampler and collate function, ``prefetch_factor`` 4) with ``--workers``
loader processes: samples per second of wall time, per loader process, and per CPU second of
the loader processes (per core). Wall rates share the machine with whatever else runs on it;
the CPU rates are the figures to compare with the target: at least 1,500 samples/s from one
loader process, so that two to four processes keep a 3,000 samples/s GPU busy.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import record

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

import torch

from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner

SIZE = 224
LAZY = "jitter-lazy.h5"  # the lazy jitter.h5, kept beside the materialised one
RENDERED_GZIP = "rendered-gzip.h5"  # rendered.h5 with its images stored in gzip level 1 (the stage stores lz4)
CPU = time.process_time


def build(work: Path, per_class: int, renders: int, k: int, runner: Runner) -> dict[str, Path]:
    """The files of the feed, made by the stages (kept and reused when up to date)."""
    execute_stage("synth-pascal3d", work, values={"per_class": per_class}, runner=runner)
    execute_stage("prepare-pascal3d", work, runner=runner)
    execute_stage("crop", work, values={"size": SIZE}, runner=runner)
    if not (work / LAZY).exists():
        lazy = execute_stage("jitter", work, values={"size": SIZE}, runner=runner)
        shutil.copyfile(lazy.output, work / LAZY)
    materialised = execute_stage("jitter", work, values={"size": SIZE, "materialize": True}, runner=runner)
    execute_stage("synth-renderforcnn", work, values={"per_class": renders}, runner=runner)
    rendered = execute_stage("prepare-renderforcnn", work, values={"size": SIZE}, runner=runner)
    # the jitter rows are the same in both files: one dictionary labels both
    dictionary = execute_stage("dictionary", work, values={"k": k, "compare": False}, runner=runner)
    gzip = work / RENDERED_GZIP
    if not gzip.exists() or gzip.stat().st_mtime < Path(rendered.output).stat().st_mtime:
        recoded(rendered.output, gzip, "gzip")
    return {"rendered": rendered.output, "rendered gzip": gzip, "materialised": materialised.output,
            "lazy": work / LAZY,
            "annotations": work / "annotations.h5", "dictionary": dictionary.output}


def recoded(source: Path, target: Path, codec: str) -> None:
    """A copy of ``rendered.h5`` whose images are stored with ``codec`` (``prepare
    renderforcnn`` stores lz4), every other dataset and attribute as it is."""
    import h5py

    from posepipe.io.image_stacks import create_image_stack, encode_chunk, write_chunk

    partial = target.with_name(target.name + ".partial")
    with h5py.File(source, "r") as src, h5py.File(partial, "w", track_order=True) as out:
        for name in src:
            if name != "images":
                src.copy(src[name], out, name=name)
        for key, value in src.attrs.items():
            out.attrs[key] = value
        images = src["images"]
        stack = create_image_stack(out, "images", images.shape[0], images.shape[1], codec)
        for row in range(images.shape[0]):
            write_chunk(stack, row, encode_chunk(images[row], codec))
    partial.replace(target)


def train_config(model: str):
    from posepipe.core import registry
    from posepipe.core.manifest import effective_manifest
    from posepipe.training.config import TrainConfig

    return TrainConfig.from_manifest(effective_manifest(registry.load("train"), {"model": model}))


def training_data(files: dict[str, Path], jitter: Path, model: str, rendered: Path):
    """The train stage's data (its datasets, pools and dictionary) over ``jitter`` and ``rendered``."""
    from posepipe.training.data import load_training_data

    config = train_config(model)
    paths = {"rendered": rendered, "jitter": jitter, "annotations": files["annotations"],
             "dictionary": files["dictionary"]}
    data = load_training_data(paths, repr=config.repr, convention=config.convention, sources="both",
                              image_size=SIZE, k=config.key_poses, needs_dictionary=config.kind.uses_dictionary,
                              soft_labels=config.soft_labels, gamma=config.loss.gamma, log=lambda line: None)
    return data


def epoch(data, per_category: int, steps: int, epoch_index: int) -> list:
    from posepipe.datasets.sampler import epoch_batches

    return epoch_batches(data, per_category, steps, 0, 0, epoch_index, list(range(len(data.classes))))


def steps_cpu(data, per_category: int, batches: int, pin) -> dict[str, float]:
    """CPU seconds a sample of each step in this process (see the module docstring)."""
    from posepipe.datasets.sampler import REAL, RENDERED
    from posepipe.training.loop import _collate

    spent = dict.fromkeys(("sampler", "rendered", "real", "collate", "pin", "to input"), 0.0)
    counts = dict.fromkeys(spent, 0)
    t = CPU()
    plan = epoch(data, per_category, batches, 1)
    spent["sampler"], counts["sampler"] = CPU() - t, sum(len(b) for b in plan)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    buffer = None
    for items in plan:
        samples = []
        for source, row in items:
            t = CPU()
            samples.append(data.sample(source, row))
            name = "rendered" if source == RENDERED else "real" if source == REAL else "?"
            spent[name] += CPU() - t
            counts[name] += 1
        t = CPU()
        batch = _collate(samples)
        spent["collate"] += CPU() - t
        t = CPU()
        if buffer is None:
            buffer = pin(batch["image"])
        else:
            buffer.copy_(batch["image"])
        spent["pin"] += CPU() - t
        t = CPU()
        images = batch["image"].permute(0, 3, 1, 2).to(torch.float32) / 255.0
        images = ((images - mean) / std).contiguous(memory_format=torch.channels_last)
        spent["to input"] += CPU() - t
        for name in ("collate", "pin", "to input"):
            counts[name] += len(items)
    return {name: spent[name] / max(counts[name], 1) for name in spent}


def pinning():
    """The DataLoader's pinning where CUDA is there; else a copy into a preallocated tensor."""
    if torch.cuda.is_available():
        return (lambda images: images.pin_memory()), "pinned (CUDA)"
    return (lambda images: images.clone()), "copied (no CUDA: a copy of the same size)"




def loader_rate(data, per_category: int, batches: int, workers: int) -> tuple[float, float, int]:
    """(samples/s of wall time, samples per CPU second of the loader processes, samples) of a
    DataLoader as the train loop makes it, over ``batches`` batches (the first two not timed)."""
    from posepipe.training.data import TrainDataset
    from posepipe.training.loop import _collate

    plan = epoch(data, per_category, batches + 2, 2 + workers)
    loader = torch.utils.data.DataLoader(TrainDataset(data), batch_sampler=plan, num_workers=workers,
                                         collate_fn=_collate, pin_memory=torch.cuda.is_available(),
                                         persistent_workers=False, prefetch_factor=4 if workers else None)
    it = iter(loader)
    for _ in range(2):  # the workers started, their files opened
        next(it)
    before, start = record.children_cpu(), time.perf_counter()
    own = CPU()
    n = 0
    for _ in range(batches):
        n += int(next(it)["image"].shape[0])
    wall = time.perf_counter() - start
    after = record.children_cpu()  # before the iterator ends: its workers are still there
    for _ in it:
        pass
    cpu = sum(max(0.0, s - before.get(pid, 0.0)) for pid, s in after.items()) if workers else CPU() - own
    del it, loader
    return n / wall, n / cpu if cpu > 0 else float("nan"), n


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=str(Path(tempfile.gettempdir()) / "posepipe-bench-feed"))
    parser.add_argument("--per-class", type=int, default=25, help="synthetic Pascal3D+ images per class")
    parser.add_argument("--renders", type=int, default=40, help="synthetic Render-for-CNN images per class")
    parser.add_argument("--batches", type=int, default=40, help="batches of each measurement")
    parser.add_argument("--workers", default="1,2", help="comma list of DataLoader worker counts")
    parser.add_argument("--model", default="mg+", help="the model whose labels and soft labels are read")
    parser.add_argument("--r", type=int, default=4, help="rendered and real samples a category and batch "
                                                         "(the paper's 4: 96 a batch)")
    parser.add_argument("--jobs", type=int, default=2, help="processes of the stages that make the data")
    args = parser.parse_args(argv)
    work = Path(args.workdir)
    from posepipe.core.lock import workdir_lock

    with workdir_lock(work, command="bench/feed.py"):
        return _main(args, work)


def _main(args, work: Path) -> int:
    import cv2
    import h5py

    cv2.setNumThreads(1)  # as in a DataLoader worker
    torch.set_num_threads(1)
    start = time.perf_counter()
    files = build(work, args.per_class, args.renders, train_config(args.model).key_poses,
                  Runner(jobs=args.jobs, show_progress=False))
    with h5py.File(files["rendered"], "r") as fh:
        n_rendered = fh["images"].shape[0]
    with h5py.File(files["materialised"], "r") as fh:
        n_real, n_patches = fh["homography"].shape[0], fh["patches"].shape[0]
    print(f"data ({time.perf_counter() - start:.0f} s to make or check): {n_rendered} rendered images, "
          f"{n_real} jittered samples ({n_patches} stored patches, one a flip pair), {SIZE} px; rendered.h5 images "
          f"lz4 (as prepare renderforcnn stores them) and a copy in gzip level 1, jitter patches lz4")
    pin, pin_note = pinning()
    workers = [int(w) for w in args.workers.split(",") if w.strip()]
    rows = []
    variants = (("materialised", files["materialised"], None, "rendered"),
                ("lazy", files["lazy"], None, "rendered"),
                ("lazy, every sample decodes its photo", files["lazy"], 0, "rendered"),
                ("materialised; rendered in gzip", files["materialised"], None, "rendered gzip"),
                ("lazy; rendered in gzip", files["lazy"], None, "rendered gzip"))
    for label, jitter, cache, rendered in variants:
        data, per_category = training_data(files, jitter, args.model, files[rendered]), args.r
        if cache is not None:
            data.datasets[1].source.cache_bytes = cache  # a cache that keeps one photo only
        batch = per_category * 2 * len(data.classes)
        steps = steps_cpu(data, per_category, args.batches, pin)
        rendered_share = 0.5
        per_sample = (steps["sampler"] + rendered_share * steps["rendered"] + (1 - rendered_share) * steps["real"]
                      + steps["collate"] + steps["pin"])
        rates = {w: loader_rate(data, per_category, args.batches, w) for w in workers}
        rows.append((label, batch, steps, per_sample, rates))
    print(f"\nbatch {rows[0][1]} ({len(data.classes)} categories x {per_category} rendered + {per_category} real), "
          f"model {args.model}, {args.batches} batches a measurement; images {pin_note}")
    print("\nCPU a sample of each step, one process (ms):")
    names = ("sampler", "rendered", "real", "collate", "pin", "to input")
    print(f"  {'real samples':38s} " + " ".join(f"{n:>9s}" for n in names) + "   loader   = samples/s a core")
    for label, _, steps, per_sample, _ in rows:
        print(f"  {label:38s} " + " ".join(f"{1000 * steps[n]:9.3f}" for n in names)
              + f"  {1000 * per_sample:7.3f}   = {1 / per_sample:6.0f}")
    print("  (loader: sampler + half rendered + half real + collate + pin, what a loader process spends a sample;"
          " 'to input' runs on the GPU after the copy)")
    print("\nDataLoader end to end (the train loop's dataset, sampler and collate; prefetch 4):")
    print(f"  {'real samples':38s} workers  samples/s (wall)  a process  per CPU second of the loaders")
    for label, _, _, _, rates in rows:
        for w, (wall, per_cpu, _) in rates.items():
            print(f"  {label:38s} {w:7d}  {wall:16.0f}  {wall / w:9.0f}  {per_cpu:8.0f}")
    print("\ntarget: 1,500 samples/s from one loader process; one process's CPU a sample gives "
          + ", ".join(f"{1 / r[3]:.0f} ({r[0]})" for r in rows))
    print(f"load average at the end: {os.getloadavg()[0]:.1f}; cores: {os.cpu_count()}; "
          f"torch {torch.__version__} (threads 1), numpy {np.__version__}")
    return 0


if __name__ == "__main__":
    sys.exit(record.run("feed", main))
