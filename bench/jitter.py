"""Speed of materialised jitter against the paper's way of making the same patches.

    .venv/bin/python bench/jitter.py [--objects 48] [--jobs 2] [--size 224] [--repeat 3] [--codecs lz4] [--note TEXT]

Both methods run on the same objects (synthetic 500 x 375 JPEG photos of a rendered CAD model,
the paper's 90-sample grid), through the same runner (``--jobs`` loky workers, OpenCV single
threaded in each), and return the patches to the parent process:

- ``posepipe``: the stage's work function (:func:`posepipe.jitter.worker.jitter_item`): visible
  points by a depth test, one DLT per (azimuth, elevation) pair, exact tilts, and one 224 x 224
  ``warpPerspective`` per patch from the original photo (flip included in the matrix);
- ``naive``: the paper's MATLAB code (``get_augmented_patches``) transcribed: the nearest 25 %
  of the vertices, one homography fit per sample (tilt included), the whole image and its box
  mask warped into the bounding frame of the warped image, the mask's extent cut out, resized
  to 224 x 224, and mirrored for the flip.

- ``naive + PNG``: the same, and each patch written to its own PNG file (``cv2.imwrite``,
  OpenCV's default PNG settings), as the paper's code stores its patches.

Then the whole stage (``execute_stage``: stage start to renamed output), lazy and
``--materialize`` with every image codec (bytes on disk per sample beside each: one stored
image a flip pair), for the end-to-end rates, and their ratio to ``naive + PNG`` in the same run;
``--materialize`` (lz4) once more with the workers as threads of the stage's process
(``--backend threading``), and each ``--materialize`` run against the stage's own plain loop
(``plain loop``: the warps of :func:`jitter_item` in one process, nothing stored). Rates are patches per
second of wall time; only the ratios mean anything on a machine shared with other work.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import h5py
import numpy as np
import record

from posepipe.core.executor import execute_stage, wait_for_removals
from posepipe.core.parallel import Runner, start_fork_server
from posepipe.io.image_stacks import CODECS, create_image_stack, encode_chunk, write_chunk
from posepipe.jitter.dataset import JitterSource, read_sample_patches
from posepipe.jitter.grid import grid_offsets
from posepipe.jitter.homographies import Guard, project_zero_based
from posepipe.jitter.selection import select_crops
from posepipe.jitter.worker import JitterParams, jitter_item, load_cad
from posepipe.testing.jitter_fixture import FixtureObject, write_fixture

PAPER_GRID = grid_offsets([-1, 0, 1], [-1, 0, 1], [-4, -2, 0, 2, 4])


def naive_object(job) -> int:
    """The paper's augmentation of one object; returns the number of patches (kept in memory,
    or written one PNG file a patch into ``png_dir`` when it is given)."""
    annotations, item, size, png_dir = job
    cv2.setNumThreads(1)
    from posepipe.jitter.dataset import read_source_image

    image = read_source_image(item.image_path)
    rows, cols = image.shape[:2]
    vp = item.viewpoint
    cad = load_cad(annotations, item.cls, item.cad_index)
    cam = cad.vertices @ vp.rotmat().T + vp.translation()
    distances = np.linalg.norm(cam, axis=1)
    visible = cad.vertices[distances < np.sort(distances)[math.ceil(0.25 * len(distances)) - 1]]
    source = project_zero_based(visible, vp)
    box = item.crop_frame.box
    x1, y1 = (int(round(v)) for v in box.min(axis=0) + 0.5)
    x2, y2 = (int(round(v)) for v in box.max(axis=0) - 0.5)
    mask = np.zeros((rows, cols), np.uint8)
    mask[max(0, y1):y2 + 1, max(0, x1):x2 + 1] = 1
    from posepipe.geometry.so3 import viewpoint_to_rotmat

    patches = []
    for d_az, d_el, d_ct in PAPER_GRID:
        rotation = viewpoint_to_rotmat(vp.azimuth + d_az, vp.elevation + d_el, vp.theta + d_ct)
        target = project_zero_based(visible, vp, rotation)
        h, _ = cv2.findHomography(source, target, 0)
        corners = cv2.perspectiveTransform(np.array([[[0, 0], [cols - 1, 0], [cols - 1, rows - 1], [0, rows - 1]]],
                                                    np.float64), h)[0]
        spread = corners.max(axis=0) - corners.min(axis=0)
        if spread[0] > 10 * cols and spread[1] > 10 * rows:
            continue
        # imwarp's output frame: the bounding box of the warped image
        lo = np.floor(corners.min(axis=0))
        shift = np.array([[1, 0, -lo[0]], [0, 1, -lo[1]], [0, 0, 1]], np.float64) @ h
        out_w, out_h = (int(v) for v in np.ceil(corners.max(axis=0) - lo) + 1)
        warped = cv2.warpPerspective(image, shift, (out_w, out_h), flags=cv2.INTER_LINEAR)
        warped_mask = cv2.warpPerspective(mask, shift, (out_w, out_h), flags=cv2.INTER_NEAREST)
        ys = np.flatnonzero(warped_mask.any(axis=1))
        xs = np.flatnonzero(warped_mask.any(axis=0))
        if len(xs) == 0:
            continue
        patch = cv2.resize(warped[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1], (size, size), interpolation=cv2.INTER_LINEAR)
        patches += [patch, np.ascontiguousarray(patch[:, ::-1])]
    if png_dir:
        for k, patch in enumerate(patches):
            cv2.imwrite(os.path.join(png_dir, f"{item.crop:06d}_{k:03d}.png"), cv2.cvtColor(patch, cv2.COLOR_RGB2BGR))
    return len(patches)


def ours_object(job) -> int:
    result = jitter_item(job, encode=False)
    return len(result.sample_patches())


def one_a_sample(src: Path, dst: Path, codec: str) -> None:
    """A copy of a materialised jitter.h5 with one stored image a sample (``patches[i]`` is
    sample ``i``, no ``patch`` column): the layout of stage version 2, for the reading figure."""
    images = read_sample_patches(src)
    with h5py.File(src, "r") as fh, h5py.File(dst, "w") as out:
        for name in fh:
            if name not in ("patches", "patch", "patch_mirrored", "_posepipe"):
                fh.copy(name, out)
        out.attrs.update(fh.attrs)
        stack = create_image_stack(out, "patches", len(images), images.shape[1], codec, resizable=True)  # as the stage
        for k, image in enumerate(images):
            write_chunk(stack, k, encode_chunk(image, codec))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--objects", type=int, default=48)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--repeat", type=int, default=3, help="interleaved rounds; the best of each is reported")
    parser.add_argument("--codecs", default=",".join(CODECS), help="comma-separated codecs of the stage runs")
    parser.add_argument("--note", default="", help="the conditions of the run, into the record (other load, ...)")
    args = parser.parse_args()
    if args.note:
        record.note(args.note)
    codecs = [c.strip() for c in args.codecs.split(",") if c.strip()]

    rng = np.random.default_rng(0)
    objects = [FixtureObject(azimuth=float(rng.uniform(0, 360)), elevation=float(rng.uniform(-5, 30)),
                             theta=float(rng.uniform(-10, 10)), distance=float(rng.uniform(7, 11)),
                             px=float(rng.uniform(200, 300)), py=float(rng.uniform(150, 225)))
               for _ in range(args.objects)]
    with tempfile.TemporaryDirectory(prefix="posepipe-bench-jitter-") as tmp:
        work = Path(tmp)
        write_fixture(work, objects, image_size=(500, 375), crop_size=args.size, image_format="jpg")
        selection = select_crops(work / "crops.h5", work / "annotations.h5", splits=["train"], need_images=True)
        annotations = str(work / "annotations.h5")
        params = JitterParams(annotations=annotations, offsets=PAPER_GRID, flip=True, size=args.size,
                              visible="rendered", nearest_fraction=0.25, guard=Guard(), materialize=True,
                              single_thread=args.jobs > 1)
        runner = Runner(jobs=args.jobs, show_progress=False)
        list(runner.map(ours_object, [(params, selection.items[0])]))  # start the worker pool
        list(runner.map(naive_object, [(annotations, selection.items[0], args.size, None)]))

        nearest = replace(params, visible="nearest")
        png_root = work / "png"
        png_bytes = []

        def naive_png():
            folder = png_root / str(len(png_bytes))
            folder.mkdir(parents=True)
            n = sum(runner.map(naive_object, [(annotations, item, args.size, str(folder))
                                              for item in selection.items], desc=""))
            png_bytes.append(sum(f.stat().st_size for f in folder.iterdir()))
            shutil.rmtree(folder)
            return n, None

        def stage(extra):
            def run():
                result = execute_stage("jitter", work, {"size": args.size, **extra}, force=True, runner=runner)
                with h5py.File(result.output, "r") as fh:
                    n = int(fh.attrs["samples"])
                return n, result.output.stat().st_size
            return run

        def warps(p):
            return lambda: (sum(runner.map(ours_object, [(p, item) for item in selection.items], desc="")), None)

        measures = {
            "posepipe warps (visible = rendered)": warps(params),
            "posepipe warps (visible = nearest)": warps(nearest),
            "naive (paper's code)": lambda: (sum(runner.map(naive_object, [(annotations, item, args.size, None)
                                                                          for item in selection.items], desc="")),
                                             None),
            "naive + PNG files": naive_png,
            "stage, lazy (homographies only)": stage({}),
        }
        measures.update({f"stage --materialize, codec {c}": stage({"materialize": True, "codec": c}) for c in codecs})
        # the stage's own plain loop: one process decodes and warps every patch, stores nothing
        one_process = Runner(jobs=1, show_progress=False)
        measures["plain loop (1 process, warps only)"] = lambda: (
            sum(one_process.map(ours_object, [(params, item) for item in selection.items], desc="")), None)
        threads = Runner(jobs=args.jobs, backend="threading", show_progress=False)

        def stage_in_threads():
            result = execute_stage("jitter", work, {"size": args.size, "materialize": True, "codec": "lz4"},
                                   force=True, runner=threads)
            with h5py.File(result.output, "r") as fh:
                return int(fh.attrs["samples"]), result.output.stat().st_size

        measures["stage --materialize, codec lz4, threads"] = stage_in_threads
        best: dict[str, tuple] = {}
        load_start = os.getloadavg()[0]
        for _ in range(args.repeat):  # rounds: every measurement once a round, the best of each kept
            for label, fn in measures.items():
                wait_for_removals()  # the previous forced run's old output is gone before the clock starts
                start = time.perf_counter()
                n, size = fn()
                seconds = time.perf_counter() - start
                if label not in best or seconds < best[label][1]:
                    best[label] = (n, seconds, size)
        print(f"{args.objects} objects, {args.size} x {args.size} patches, {args.jobs} workers, best of "
              f"{args.repeat} interleaved rounds; load average {load_start:.1f} at the start, "
              f"{os.getloadavg()[0]:.1f} at the end")
        png_n, png_s, _ = best["naive + PNG files"]
        naive_n, naive_s, _ = best["naive (paper's code)"]
        png_rate = png_n / png_s
        for label, (n, seconds, size) in best.items():
            line = (f"{label:38s} {n:6d} in {seconds:6.2f} s = {n / seconds:6,.0f}/s  "
                    f"{(n / seconds) / png_rate:5.1f}x naive+PNG")
            if label.startswith("posepipe warps"):
                line += f", {(n / seconds) / (naive_n / naive_s):4.1f}x naive"
            if label.startswith("stage --materialize"):
                loop_n, loop_s, _ = best["plain loop (1 process, warps only)"]
                line += f", {(n / seconds) / (loop_n / loop_s):4.2f}x the plain loop"
            if size is not None:
                line += f"; {size / 2**20:6.1f} MiB, {size / n / 1024:5.1f} KiB a sample"
            if label == "naive + PNG files":
                line += f"; {png_bytes[-1] / png_n / 1024:5.1f} KiB a patch"
            print(line)
        print(f"raw patch: {args.size * args.size * 3 / 1024:.1f} KiB")

        # CPU seconds in one process (--jobs 1): what each way costs, whatever else runs on the machine
        one = Runner(jobs=1, show_progress=False)
        cpu: dict[str, tuple] = {}
        folder = png_root / "cpu"
        folder.mkdir(parents=True, exist_ok=True)
        for _ in range(args.repeat):
            for label in ["naive + PNG files"] + [f"codec {c}" for c in codecs]:
                wait_for_removals()
                start = time.process_time()
                if label.startswith("naive"):
                    n = sum(one.map(naive_object, [(annotations, item, args.size, str(folder))
                                                   for item in selection.items], desc=""))
                else:
                    execute_stage("jitter", work, {"size": args.size, "materialize": True, "codec": label[6:]},
                                  force=True, runner=one)
                    n = best["stage, lazy (homographies only)"][0]
                seconds = time.process_time() - start
                if label not in cpu or seconds < cpu[label][1]:
                    cpu[label] = (n, seconds)
        png_cpu = cpu["naive + PNG files"][1] / cpu["naive + PNG files"][0]
        print("CPU time in one process (--jobs 1, best of the rounds), and an upper bound for 2 idle cores "
              "(with --jobs 2 the parent also receives and stores every patch):")
        for label, (n, seconds) in cpu.items():
            per = seconds / n
            print(f"  {label:18s} {1000 * per:6.3f} ms CPU a patch, about {2 / per:6,.0f}/s on 2 cores, "
                  f"{png_cpu / per:5.1f}x naive + PNG")

        # reading: random single samples' patches, as the training loader reads them (JitterSource:
        # the stored image of the sample's flip pair, mirrored for a flipped sample)
        order = np.random.default_rng(1).permutation(best["stage, lazy (homographies only)"][0])[:500]
        print("reading 500 random samples' patches one at a time (JitterSource: h5py, the filter pipeline):")

        def read_time(path: Path) -> float:
            with JitterSource(path) as source:
                source.patch(0)  # opens the file
                start = time.perf_counter()
                for i in order:
                    source.patch(int(i))
                return (time.perf_counter() - start) / len(order)

        for codec in codecs:
            out = execute_stage("jitter", work, {"size": args.size, "materialize": True, "codec": codec},
                                force=True, runner=runner).output
            files = {f"codec {codec:5s}": out}
            if codec == codecs[0]:  # the default, against one stored image a sample, interleaved
                files[f"codec {codec:5s}, one stored image a sample"] = work / "per-sample.h5"
                one_a_sample(out, work / "per-sample.h5", codec)
            times: dict[str, list[float]] = {label: [] for label in files}
            for _ in range(max(args.repeat, 3)):
                for label, path in files.items():
                    times[label].append(read_time(path))
            for label, values in times.items():
                print(f"  {label}: {1000 * min(values):.3f} ms a patch")


if __name__ == "__main__":
    # the workers come from a fork server started with this script, as the command line starts it
    # with its command; it has imported what this script imports, which each worker runs again
    start_fork_server(also=("h5py", "posepipe.core.executor", "posepipe.io.image_stacks", "posepipe.jitter.dataset",
                             "posepipe.jitter.selection", "posepipe.jitter.worker", "posepipe.testing.jitter_fixture"))
    sys.exit(record.run("jitter", main))
