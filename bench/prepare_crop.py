"""Speed of ``prepare pascal3d`` and ``crop`` on a synthetic release (against its speed targets).

Targets: ``prepare pascal3d`` on a 1,200-image synthetic release in under 15 s; ``crop`` at
224 px end to end on 2 cores at 1.5x or more of a plain single-process loop over the same
objects (decode, crop, resize, nothing stored) measured side by side in the same run.

    .venv/bin/python bench/prepare_crop.py [--workdir DIR] [--per-class 300] [--jobs 2] [--repeat 3]
                                           [--codecs lz4] [--prepare-repeat 1] [--compare-processes]
                                           [--loop-pair] [--thread-profile] [--warm-pool]
                                           [--in-memory DIR] [--note TEXT]

The release is written once by ``posepipe synth pascal3d`` into ``DIR/data/pascal3d`` (kept
between runs: it takes a while; 300 images a class give 3,600 images and 4,468 crops). Each
measurement of the stage is a forced rerun (``execute_stage``: stage start to renamed output,
its fixed costs included: input digests, the selection, the pool's dispatch, the stamp and the
fsyncs; the replaced output's removal, which runs in the background, finished before each run
starts). Each timed run starts its own worker processes, as a fresh ``posepipe crop`` does
(their start, about a second on 2 cores, is in its time); ``--warm-pool`` keeps the previous
run's, as ``posepipe run`` and ``posepipe demo`` find them from their earlier stages. The stage
and the plain loop run in interleaved rounds: each round gives one ratio,
with the load average at its end, so that other load on the machine hits both alike; the best
of each and the median ratio are reported.

Where the CPU goes: the CPU seconds of each stage run in the stage's process (with its worker
threads: on one machine ``crop`` cuts in threads) and in worker processes, and the CPU of
each step (decode, warp, encode) in one process over the stage's own work, which bounds what
``--jobs`` processes can reach against the loop: ``jobs x loop CPU / (decode + warp + encode
CPU)`` per crop, with nothing spent on moving or storing the chunks.

What the disk costs: ``--in-memory DIR`` (a folder on a RAM file system, ``/dev/shm`` on Linux)
times the same stage, the first codec, in each round on a copy of the work directory's inputs
there (``annotations.h5`` and the release's images), so that its output meets no disk: no
writeback, no fsync to wait for. The difference to the run on the work directory is what
storing the crops on this machine's disk costs the stage.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import record

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

from posepipe.core.executor import execute_stage, wait_for_removals
from posepipe.core.parallel import Runner, start_fork_server
from posepipe.io.image_stacks import CODECS


def _objects(work: Path) -> tuple[Path, np.ndarray, list[str], np.ndarray]:
    """The dataset root and, for the objects ``crops.h5`` holds, their rows, image paths and boxes."""
    from posepipe.io.h5 import read_strings

    with h5py.File(work / "crops.h5", "r") as fh:
        rows = fh["object"][()]
    with h5py.File(work / "annotations.h5", "r") as fh:
        root = Path(fh.attrs["root"])
        root = root if root.is_absolute() else work / root
        images = read_strings(fh["objects/image"])
        boxes = fh["objects/bbox_clipped"][()]
    return root, rows, images, boxes


def baseline_crops(work: Path, size: int) -> tuple[int, float, float]:
    """A plain single-process loop: decode each selected object's image, crop and resize it,
    store nothing (the objects ``crops.h5`` holds: its ``object`` rows). Returns (crops, wall
    seconds, CPU seconds)."""
    root, rows, images, boxes = _objects(work)
    start, cpu = time.perf_counter(), time.process_time()
    _plain_loop(root, rows, images, boxes, size)
    return len(rows), time.perf_counter() - start, time.process_time() - cpu


def _plain_loop(root: Path, rows, images: list[str], boxes: np.ndarray, size: int) -> None:
    """Decode each of ``rows``' images, crop and resize its box; store nothing."""
    from posepipe.geometry.crops import crop_image
    from posepipe.io.images import read_image_rgb

    for row in rows:
        crop_image(read_image_rgb(root / images[row]), boxes[row], size, "stretch")


def _loop_part(work: Path, size: int, part: int, parts: int, barrier, results) -> None:
    root, rows, images, boxes = _objects(work)
    mine = rows[part::parts]
    barrier.wait()
    start, cpu = time.perf_counter(), time.process_time()
    _plain_loop(root, mine, images, boxes, size)
    results.put((len(mine), start, time.perf_counter(), time.process_time() - cpu))


def loop_in_processes(work: Path, size: int, processes: int) -> tuple[int, float, float]:
    """The plain loop of :func:`baseline_crops` in ``processes`` processes at once, each over
    every ``processes``-th crop, started together: (crops, wall seconds from the first start to the
    last end, CPU seconds of them all). Against the loop alone it is what this machine's cores give
    this work in parallel, before anything is moved or stored."""
    import multiprocessing

    context = multiprocessing.get_context("fork")
    barrier, results = context.Barrier(processes), context.Queue()
    workers = [context.Process(target=_loop_part, args=(work, size, part, processes, barrier, results))
               for part in range(processes)]
    for worker in workers:
        worker.start()
    parts = [results.get() for _ in workers]
    for worker in workers:
        worker.join()
    crops = sum(n for n, _, _, _ in parts)
    wall = max(end for _, _, end, _ in parts) - min(start for _, start, _, _ in parts)
    return crops, wall, sum(cpu for _, _, _, cpu in parts)


def step_cpu(work: Path, size: int, codec: str) -> dict[str, float]:
    """CPU seconds a crop of each step of the stage's own work in one process (each image
    decoded once, as the stage does): ``decode``, ``warp`` (homography and warp), ``encode``
    (the stored chunk); and ``loop``, the plain loop's (decode every object's image, crop)."""
    from posepipe.core import registry
    from posepipe.core.manifest import effective_manifest
    from posepipe.geometry.crops import crop_homography, crop_image, image_centre, warp_to_crop
    from posepipe.io.image_stacks import encode_chunk
    from posepipe.io.images import read_image_rgb
    from posepipe.pascal3d.crops import image_jobs, read_crop_objects
    from posepipe.stages import crop as stage

    manifest = effective_manifest(registry.load("crop"), {"size": size, "codec": codec})
    settings = stage.settings(manifest)
    objects = read_crop_objects(work / "annotations.h5", stage.selection(manifest),
                                clip_boxes=bool(manifest["clip_boxes"]))
    jobs = image_jobs(objects, stage.dataset_root(manifest, work), settings)
    spent = {"decode": 0.0, "warp": 0.0, "encode": 0.0, "loop": 0.0}
    n = 0
    for job in jobs:
        t0 = time.process_time()
        image = read_image_rgb(job.path, expected_size=job.expected_size, quarter_turns=job.quarter_turns)
        spent["decode"] += time.process_time() - t0
        principal = image_centre(*job.size)
        for _, box, focal in job.jobs:
            t0 = time.process_time()
            homography, _ = crop_homography(box, size, settings.mode, focal, principal)
            crop = warp_to_crop(image, homography, size, settings.border, settings.fill)
            t1 = time.process_time()
            encode_chunk(crop, codec)
            t2 = time.process_time()
            crop_image(read_image_rgb(job.path), box, size, "stretch")
            spent["warp"] += t1 - t0
            spent["encode"] += t2 - t1
            spent["loop"] += time.process_time() - t2
            n += 1
    return {name: seconds / n for name, seconds in spent.items()}




def in_memory_copy(work: Path, folder: Path) -> Path:
    """A work directory in ``folder`` (on a RAM file system) holding copies of ``work``'s
    ``annotations.h5`` and synthetic release, made once (their files' sizes compared), for the
    crop stage to run without the disk; its path."""
    import shutil

    copy = folder / "posepipe-bench-prepare-crop-in-memory"
    for name in ("annotations.h5", "data"):
        source, target = work / name, copy / name
        if source.is_dir():
            stale = not target.is_dir() or sum(1 for _ in target.rglob("*")) != sum(1 for _ in source.rglob("*"))
            if stale:
                shutil.rmtree(target, ignore_errors=True)
                shutil.copytree(source, target)
        elif not target.is_file() or target.stat().st_size != source.stat().st_size:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    return copy


def stop_the_pool() -> None:
    """Stop joblib's reusable loky executor and its worker processes, if it has any: the next
    map starts fresh workers, as a fresh ``posepipe crop`` does."""
    from joblib.externals.loky import reusable_executor

    executor = reusable_executor._executor
    if executor is not None:
        executor.shutdown(wait=True, kill_workers=True)


COLD_POOL = True  # each timed run starts its worker processes (--warm-pool: reuses the previous run's)


def timed_stage(work: Path, values: dict, runner: Runner) -> tuple[int, float, float, float, int]:
    """One forced run of the crop stage: (crops, wall s, parent CPU s, workers' CPU s, stored bytes).
    With :data:`COLD_POOL` no worker process is left from before the run: their start is in its time."""
    wait_for_removals()  # the previous run's old output, removed in the background, is gone
    if COLD_POOL:
        stop_the_pool()
    before = record.children_cpu()
    start, cpu = time.perf_counter(), time.process_time()
    out = execute_stage("crop", work, values=values, force=True, runner=runner)
    wall, parent = time.perf_counter() - start, time.process_time() - cpu
    workers = sum(max(0.0, seconds - before.get(pid, 0.0)) for pid, seconds in record.children_cpu().items())
    with h5py.File(out.output, "r") as fh:
        n, stored = fh["images"].shape[0], fh["images"].id.get_storage_size()
    return n, wall, parent, workers, stored


def thread_profile(work: Path, values: dict, runner: Runner) -> dict[str, float]:
    """One forced run of the crop stage with its cutting tasks timed from inside (threads of
    this process): seconds before the first task starts (``before``) and after the last one ends
    (``after``), the cutting span between them, the tasks' wall and CPU seconds (``time.thread_time``
    of the thread that runs each: their ratio is the share of its time a cutting thread ran rather
    than waited, for Python's lock or the disk), the main thread's CPU seconds and the wall time."""
    import threading

    from posepipe.pascal3d import crops as crops_module

    spans: list[tuple[float, float, float]] = []
    lock = threading.Lock()
    cut = crops_module.crop_images

    def timed(task, *args, **kwargs):
        start, cpu = time.perf_counter(), time.thread_time()
        try:
            return cut(task, *args, **kwargs)
        finally:
            with lock:
                spans.append((start, time.perf_counter(), time.thread_time() - cpu))

    wait_for_removals()
    crops_module.crop_images = timed
    try:
        start, main_cpu = time.perf_counter(), time.thread_time()
        execute_stage("crop", work, values=values, force=True, runner=runner)
        wall, main_cpu = time.perf_counter() - start, time.thread_time() - main_cpu
    finally:
        crops_module.crop_images = cut
    first, last = min(a for a, _, _ in spans) - start, max(b for _, b, _ in spans) - start
    return {"wall": wall, "before": first, "cutting": last - first, "after": wall - last,
            "task_wall": sum(b - a for a, b, _ in spans), "task_cpu": sum(c for _, _, c in spans),
            "main_cpu": main_cpu}


@contextlib.contextmanager
def worker_processes() -> Iterator[None]:
    """``crop`` with loky worker processes, which hand their chunks over in shard files
    (:mod:`posepipe.io.handover`), instead of threads of its process (``Runner.in_threads``)."""
    saved = Runner.in_threads
    Runner.in_threads = lambda self: self  # type: ignore[method-assign]
    try:
        yield
    finally:
        Runner.in_threads = saved  # type: ignore[method-assign]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=str(Path(tempfile.gettempdir()) / "posepipe-bench-prepare-crop"))
    parser.add_argument("--per-class", type=int, default=300, help="synthetic images per class (x 12 classes)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--repeat", type=int, default=3, help="interleaved rounds of the stage and the loop")
    parser.add_argument("--codecs", default="lz4", help="comma-separated image codecs of the stage runs, or 'all'")
    parser.add_argument("--prepare-repeat", type=int, default=1, help="timed forced runs of prepare pascal3d")
    parser.add_argument("--compare-processes", action="store_true",
                        help="also the stage with worker processes (shard files) instead of threads, the first codec")
    parser.add_argument("--loop-pair", action="store_true",
                        help="then the plain loop in --jobs processes at once against the loop alone, "
                             "alternately: what the machine's cores give this work in parallel")
    parser.add_argument("--thread-profile", action="store_true",
                        help="then one forced run a codec with the cutting threads timed from inside: the "
                             "serial parts before and after them and the share of their time they ran")
    parser.add_argument("--warm-pool", action="store_true",
                        help="time the stage with the worker processes of the previous run still there (as in "
                             "`posepipe run`, whose earlier stages started them); by default each timed run "
                             "starts its own, as a fresh `posepipe crop` does")
    parser.add_argument("--in-memory", default="", metavar="DIR",
                        help="also the stage, the first codec, on a copy of the inputs in DIR, a folder on a RAM "
                             "file system (such as /dev/shm): the stage without the disk")
    parser.add_argument("--note", default="", help="the conditions of the run, into the record (other load, ...)")
    args = parser.parse_args(argv)
    global COLD_POOL
    COLD_POOL = not args.warm_pool
    if args.note:
        record.note(args.note)
    args.codecs = list(CODECS) if args.codecs == "all" else [c.strip() for c in args.codecs.split(",") if c.strip()]
    unknown = [c for c in args.codecs if c not in CODECS]
    if unknown:
        parser.error(f"unknown codec {unknown[0]!r} (one of {', '.join(CODECS)})")
    work = Path(args.workdir)
    from posepipe.core.lock import workdir_lock

    # the stages run without the CLI, so without its lock: take it, so that two benchmarks on one
    # work directory refuse instead of deleting each other's temporary outputs
    with workdir_lock(work, command="bench/prepare_crop.py"):
        return _main(args, work)


def _main(args, work: Path) -> int:
    runner = Runner(jobs=args.jobs, show_progress=False)

    start = time.perf_counter()
    synth = execute_stage("synth-pascal3d", work, values={"per_class": args.per_class}, runner=runner)
    images = sum(1 for _ in (work / "data" / "pascal3d" / "Images").rglob("*.*"))
    print(f"synthetic release: {images} images ({'cached' if synth.skipped else 'written'} in "
          f"{time.perf_counter() - start:.1f} s)")

    prepare = []
    for _ in range(args.prepare_repeat):
        wait_for_removals()
        start = time.perf_counter()
        result = execute_stage("prepare-pascal3d", work, force=True, runner=runner)
        prepare.append(time.perf_counter() - start)
    if not prepare:
        result = execute_stage("prepare-pascal3d", work, runner=runner)
    with h5py.File(result.output, "r") as fh:
        objects = fh["objects/class"].shape[0]
    if prepare:
        print(f"prepare pascal3d: {images} images, {objects} objects: best {min(prepare):.2f} s "
              f"(runs {', '.join(f'{t:.2f}' for t in prepare)}; target < 15 s)")

    import cv2

    cv2.setNumThreads(1)  # the baseline is one single-threaded process, as each crop worker is
    execute_stage("crop", work, values={"size": args.size}, runner=runner)  # crops.h5 for the baseline
    # one untimed run first: the pool's workers start (a fresh process pays that once), the page cache is warm
    timed_stage(work, {"size": args.size, "codec": args.codecs[0]}, runner)
    # (column, codec, in worker processes, work directory)
    variants = [(codec, codec, False, work) for codec in args.codecs]
    if args.compare_processes:
        variants.append((f"{args.codecs[0]} processes", args.codecs[0], True, work))
        with worker_processes():
            timed_stage(work, {"size": args.size, "codec": args.codecs[0]}, runner)
    if args.in_memory:
        memory = in_memory_copy(work, Path(args.in_memory))
        variants.append((f"{args.codecs[0]} in memory", args.codecs[0], False, memory))
        timed_stage(memory, {"size": args.size, "codec": args.codecs[0]}, runner)
    rounds: list[dict] = []
    for _ in range(args.repeat):  # interleaved rounds
        row: dict = {}
        for label, codec, processes, folder in variants:
            with worker_processes() if processes else contextlib.nullcontext():
                row[label] = timed_stage(folder, {"size": args.size, "codec": codec}, runner)
        row["baseline"] = baseline_crops(work, args.size)
        row["load"] = os.getloadavg()[0]
        rounds.append(row)

    n_base = rounds[0]["baseline"][0]
    print(f"\ncrop, {args.size} px stretch, {n_base} crops, --jobs {args.jobs}, {args.repeat} interleaved rounds "
          f"(stage end to end, then the plain loop: decode, crop, resize, nothing stored, 1 process):")
    labels = [label for label, _, _, _ in variants]
    header = "  round  load  loop crops/s  " + "  ".join(f"{c:>5s} crops/s  ratio" for c in labels)
    print(header)
    for i, row in enumerate(rounds):
        base = n_base / row["baseline"][1]
        cells = "  ".join(f"{row[c][0] / row[c][1]:{len(c) + 8}.0f}  {row[c][0] / row[c][1] / base:5.2f}"
                          for c in labels)
        print(f"  {i + 1:5d}  {row['load']:4.1f}  {base:12.0f}  {cells}")
    best_base = max(n_base / row["baseline"][1] for row in rounds)
    print(f"  best loop: {best_base:.0f} crops/s")
    for codec in labels:
        ratios = [row[codec][0] / row[codec][1] / (n_base / row["baseline"][1]) for row in rounds]
        best = max(row[codec][0] / row[codec][1] for row in rounds)
        n, _, _, _, stored = rounds[-1][codec]
        parent = statistics.median(row[codec][2] for row in rounds) / n * 1000
        workers = statistics.median(row[codec][3] for row in rounds) / n * 1000
        loop_cpu = statistics.median(row["baseline"][2] for row in rounds) / n_base * 1000
        print(f"  {codec:5s}: best {best:.0f} crops/s = {best / best_base:.2f}x the best loop; ratio per round "
              f"median {statistics.median(ratios):.2f} (min {min(ratios):.2f}, max {max(ratios):.2f}); "
              f"images {stored / n / 1024:.1f} KiB a crop (raw {args.size * args.size * 3 / 1024:.1f}); "
              f"CPU a crop (median): stage process (its threads) {parent:.2f} ms, worker processes {workers:.2f} ms, "
              f"loop {loop_cpu:.2f} ms")

    print("\nCPU a crop of each step in one process, over the stage's own work (each image decoded once), "
          "and the bound it sets:")
    for codec in args.codecs:
        steps = step_cpu(work, args.size, codec)
        work_cpu = steps["decode"] + steps["warp"] + steps["encode"]
        print(f"  codec {codec:5s}: decode {1000 * steps['decode']:.3f} ms, warp {1000 * steps['warp']:.3f} ms, "
              f"encode {1000 * steps['encode']:.3f} ms = {1000 * work_cpu:.3f} ms; loop {1000 * steps['loop']:.3f} ms; "
              f"at most {args.jobs * steps['loop'] / work_cpu:.2f}x the loop with {args.jobs} processes "
              f"and nothing spent on moving or storing chunks")
    if args.loop_pair:
        alone, together = [], []
        for _ in range(args.repeat):  # alternately
            alone.append(baseline_crops(work, args.size))
            together.append(loop_in_processes(work, args.size, args.jobs))
        a = min(alone, key=lambda r: r[1])
        t = min(together, key=lambda r: r[1])
        print(f"\nThe plain loop in {args.jobs} processes at once (each every {args.jobs}th crop), against the "
              f"loop alone, alternately, best of {args.repeat}: {t[0] / t[1]:.0f} against {a[0] / a[1]:.0f} crops/s "
              f"= {a[1] / t[1] * t[0] / a[0]:.2f}x; CPU a crop {1000 * t[2] / t[0]:.3f} ms against "
              f"{1000 * a[2] / a[0]:.3f} ms alone (the ceiling of any parallel crop here, nothing moved or stored)")
    if args.thread_profile:
        print("\nOne forced run a codec with the cutting threads timed from inside (their wall and CPU in "
              "their tasks; the main thread's CPU includes the fixed costs and the writing):")
        for codec in args.codecs:
            if codec == "none":  # written in place by worker processes: no cutting thread to time
                print(f"  codec {codec:5s}: cut in worker processes (in place), not profiled")
                continue
            t = thread_profile(work, {"size": args.size, "codec": codec}, runner)
            print(f"  codec {codec:5s}: {t['wall']:.2f} s = {t['before']:.2f} s before the first task + "
                  f"{t['cutting']:.2f} s cutting + {t['after']:.2f} s after the last; in their tasks the "
                  f"cutting threads ran {t['task_cpu']:.2f} CPU s of {t['task_wall']:.2f} s "
                  f"({100 * t['task_cpu'] / t['task_wall']:.0f}%); main thread {t['main_cpu']:.2f} CPU s")
    print(f"\nload average at the end: {os.getloadavg()[0]:.1f} (wall figures above are shared with that load)")
    print(f"cores: {os.cpu_count()}, numpy {np.__version__}")
    return 0


if __name__ == "__main__":
    # the workers come from a fork server started with this script, as the command line starts it
    # with its command; it has imported what this script imports, which each worker runs again
    start_fork_server(also=("h5py", "posepipe.core.executor", "posepipe.io.image_stacks"))
    sys.exit(record.run("prepare_crop", main))
