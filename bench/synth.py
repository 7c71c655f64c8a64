"""Wall time of ``synth pascal3d --per-class 100`` and ``synth renderforcnn --per-class 500``
(all 12 classes, --jobs 2, loky), the targets (each under 2 minutes on 2 cores).

``synth renderforcnn`` renders at the demo's 12 % of 1920 x 1080 (``--rfc-resolution``;
Render-for-CNN's 50 % is measured by ``bench/renderforcnn_scale.py``).

Usage: ``.venv/bin/python bench/synth.py [--pascal-per-class N] [--rfc-per-class N] [--jobs J]``.
Prints seconds and images per second of each command (startup of the worker processes
included, as a user sees it), and the 1-minute load average: other work on the machine
slows the wall time. ``--cpu`` runs with one job instead and prints the CPU seconds the
command used (``time.process_time``), which other load does not inflate; on an idle
2-core machine the wall time with ``--jobs 2`` is about half of it plus worker start-up.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import record

from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner


def timed(stage: str, workdir: str, values: dict, jobs: int) -> tuple[float, int]:
    clock = time.process_time if jobs == 0 else time.perf_counter
    start = clock()
    result = execute_stage(stage, workdir, values=values, runner=Runner(jobs=max(jobs, 1), show_progress=False))
    seconds = clock() - start
    images = sum(1 for p in result.output.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg"))
    return seconds, images


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pascal-per-class", type=int, default=100)
    parser.add_argument("--rfc-per-class", type=int, default=500)
    parser.add_argument("--rfc-resolution", type=int, default=12, help="synth renderforcnn's resolution percentage")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--cpu", action="store_true", help="one job; report CPU seconds")
    args = parser.parse_args()
    record.variant("cpu" if args.cpu else "")
    with tempfile.TemporaryDirectory() as work:
        for stage, n in (("synth-pascal3d", args.pascal_per_class), ("synth-renderforcnn", args.rfc_per_class)):
            values = {"per_class": n} if stage == "synth-pascal3d" else \
                {"per_class": n, "resolution_percentage": args.rfc_resolution}
            if args.cpu:
                seconds, images = timed(stage, work, values, 0)
                print(f"{stage:20s} --per-class {n:4d} --jobs 1: {images:5d} images, {seconds:6.1f} CPU s "
                      f"({seconds / images * 1e3:5.1f} ms/image; est. {seconds / 2:5.1f} s on 2 idle cores)")
                continue
            seconds, images = timed(stage, work, values, args.jobs)
            verdict = "within" if seconds < 120 else "OVER"
            print(f"{stage:20s} --per-class {n:4d} --jobs {args.jobs}: {images:5d} images in {seconds:6.1f} s "
                  f"({images / seconds:5.1f} images/s; {verdict} the 120 s target; "
                  f"load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    sys.exit(record.run("synth", main))
