"""Speed of materialised jitter against the paper's way of making the same patches.

    .venv/bin/python bench/jitter.py [--objects 48] [--jobs 2] [--size 224]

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

Then the whole stage (``execute_stage``), lazy and ``--materialize`` (gzip-1 patches in
jitter.h5), for the end-to-end rates. Rates are patches per second of wall time.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from posepipe.core.executor import execute_stage  # noqa: E402
from posepipe.testing.jitter_fixture import FixtureObject, write_fixture  # noqa: E402
from posepipe.jitter.homographies import Guard, project_zero_based  # noqa: E402
from posepipe.jitter.grid import grid_offsets  # noqa: E402
from posepipe.jitter.selection import select_crops  # noqa: E402
from posepipe.jitter.worker import JitterParams, jitter_item, load_cad  # noqa: E402
from posepipe.core.parallel import Runner  # noqa: E402

PAPER_GRID = grid_offsets([-1, 0, 1], [-1, 0, 1], [-4, -2, 0, 2, 4])


def naive_object(job) -> int:
    """The paper's augmentation of one object; returns the number of patches (kept in memory)."""
    annotations, item, size = job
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
    return len(patches)


def ours_object(job) -> int:
    result = jitter_item(job)
    return len(result.patches)


def timed(runner: Runner, fn, jobs) -> tuple[int, float]:
    start = time.perf_counter()
    count = sum(runner.map(fn, jobs, desc=""))
    return count, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--objects", type=int, default=48)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--size", type=int, default=224)
    args = parser.parse_args()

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
                              compression="none", single_thread=args.jobs > 1)
        runner = Runner(jobs=args.jobs, show_progress=False)
        list(runner.map(ours_object, [(params, selection.items[0])]))  # start the worker pool
        list(runner.map(naive_object, [(annotations, selection.items[0], args.size)]))

        ours_n, ours_s = timed(runner, ours_object, [(params, item) for item in selection.items])
        nearest = replace(params, visible="nearest")
        near_n, near_s = timed(runner, ours_object, [(nearest, item) for item in selection.items])
        naive_n, naive_s = timed(runner, naive_object, [(annotations, item, args.size) for item in selection.items])
        print(f"{args.objects} objects, {args.size} x {args.size} patches, {args.jobs} workers")
        print(f"posepipe (visible = rendered): {ours_n} patches in {ours_s:.2f} s = {ours_n / ours_s:,.0f} patches/s")
        print(f"posepipe (visible = nearest):  {near_n} patches in {near_s:.2f} s = {near_n / near_s:,.0f} patches/s")
        print(f"naive (paper's code):          {naive_n} patches in {naive_s:.2f} s = {naive_n / naive_s:,.0f} "
              "patches/s")
        print(f"ratio posepipe / naive: {(ours_n / ours_s) / (naive_n / naive_s):.1f}x (rendered), "
              f"{(near_n / near_s) / (naive_n / naive_s):.1f}x (nearest)")

        values = {"size": args.size}
        for label, extra in (("lazy (homographies only)", {}), ("--materialize (gzip-1 patches)",
                                                                 {"materialize": True})):
            start = time.perf_counter()
            result = execute_stage("jitter", work, {**values, **extra}, force=True, runner=runner)
            seconds = time.perf_counter() - start
            n = ours_n
            print(f"stage {label}: {n} samples in {seconds:.2f} s = {n / seconds:,.0f} samples/s, "
                  f"{result.output.stat().st_size / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
