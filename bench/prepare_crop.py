"""Speed of ``prepare pascal3d`` and ``crop`` on a synthetic release (against its speed targets).

Targets: ``prepare pascal3d`` on a 1,200-image synthetic release in under 15 s; ``crop`` at
500 crops per second or better on 2 cores.

    .venv/bin/python bench/prepare_crop.py [--workdir DIR] [--per-class 100] [--jobs 2]

The release is written once by ``posepipe synth pascal3d`` into ``DIR/data/pascal3d`` (kept
between runs: it takes a while); each measurement is a forced rerun of the stage. The crop
figure is compared, in the same run, with a baseline: the same crops cut by a plain sequential
loop (``cv2.imread`` + ``crop_image`` + ``h5py`` writing with its own gzip filter), so the ratio
says what the parallel runner and the worker-side compression buy.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

from posepipe.core.executor import execute_stage  # noqa: E402
from posepipe.core.parallel import Runner  # noqa: E402


def baseline_crops(work: Path, size: int) -> tuple[int, float]:
    """Sequential: decode each selected object's image, crop, write with h5py's gzip filter."""
    from posepipe.geometry.crops import crop_image
    from posepipe.io.h5 import create_images, read_strings
    from posepipe.io.images import read_image_rgb

    with h5py.File(work / "crops.h5", "r") as fh:
        rows = fh["object"][()]
    with h5py.File(work / "annotations.h5", "r") as fh:
        root = Path(fh.attrs["root"])
        images = read_strings(fh["objects/image"])
        boxes = fh["objects/bbox_clipped"][()]
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp, h5py.File(Path(tmp) / "baseline.h5", "w") as out:
        ds = create_images(out, "images", len(rows), size)
        for k, row in enumerate(rows):
            ds[k] = crop_image(read_image_rgb(root / images[row]), boxes[row], size, "stretch")
    return len(rows), time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=str(Path(tempfile.gettempdir()) / "posepipe-bench-prepare-crop"))
    parser.add_argument("--per-class", type=int, default=100, help="synthetic images per class (x 12 classes)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--repeat", type=int, default=2, help="timed runs of each stage; the best is reported")
    args = parser.parse_args(argv)
    work = Path(args.workdir)
    runner = Runner(jobs=args.jobs, show_progress=False)

    start = time.perf_counter()
    synth = execute_stage("synth-pascal3d", work, values={"per_class": args.per_class}, runner=runner)
    images = sum(1 for _ in (work / "data" / "pascal3d" / "Images").rglob("*.*"))
    print(f"synthetic release: {images} images ({'cached' if synth.skipped else 'written'} in "
          f"{time.perf_counter() - start:.1f} s)")

    prepare = []
    for _ in range(args.repeat):
        start = time.perf_counter()
        result = execute_stage("prepare-pascal3d", work, force=True, runner=runner)
        prepare.append(time.perf_counter() - start)
    with h5py.File(result.output, "r") as fh:
        objects = fh["objects/class"].shape[0]
    print(f"prepare pascal3d: {images} images, {objects} objects: best {min(prepare):.2f} s "
          f"(runs {', '.join(f'{t:.2f}' for t in prepare)}; target < 15 s)")

    def timed_crop(level: int, jobs_runner) -> tuple[int, float, float]:
        """(crops, best wall seconds, CPU seconds of this process in that run)."""
        best, cpu = float("inf"), 0.0
        for _ in range(args.repeat):
            start, start_cpu = time.perf_counter(), time.process_time()
            out = execute_stage("crop", work, values={"size": args.size, "compression": level}, force=True,
                                runner=jobs_runner)
            wall = time.perf_counter() - start
            if wall < best:
                best, cpu = wall, time.process_time() - start_cpu
        with h5py.File(out.output, "r") as fh:
            return fh["images"].shape[0], best, cpu

    for level in (1, 0):
        n, best, _ = timed_crop(level, runner)
        print(f"crop ({args.size} px, stretch, gzip level {level}, --jobs {args.jobs}): {n} crops, best "
              f"{best:.2f} s wall = {n / best:.0f} crops/s (target >= 500)")
        # in-process (jobs 1): CPU time per crop, unaffected by other load on the machine
        n, best, cpu = timed_crop(level, Runner(jobs=1, show_progress=False))
        print(f"    --jobs 1: {best:.2f} s wall, {cpu:.2f} s CPU = {1000 * cpu / n:.2f} ms CPU per crop; "
              f"2 idle cores would give about {2 * n / cpu:.0f} crops/s")
    n_base, t_base = baseline_crops(work, args.size)
    n, best, _ = timed_crop(1, runner)
    print(f"baseline (sequential loop, h5py gzip 1): {n_base} crops in {t_base:.2f} s = {n_base / t_base:.0f} "
          f"crops/s; crop stage (gzip 1, --jobs {args.jobs}) / baseline = {(n / best) / (n_base / t_base):.2f}")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average during the run: {load:.1f} (wall figures above are shared with that load)")
    print(f"cores: {os.cpu_count()}, numpy {np.__version__}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
