"""Speed of ``prepare renderforcnn`` against its own plain loop, on a tree in Render-for-CNN's layout.

    .venv/bin/python bench/prepare_renderforcnn.py [--workdir DIR] [--files 2400] [--jobs 2]
                                                   [--size 224] [--repeat 2] [--note TEXT]

The tree (``DIR/data/renderforcnn``, kept between runs) holds ``--files`` PNG files in the real
layout (12 synsets, 30 images a model folder, Render-for-CNN's names), each a hard link to one
of 16 synthetic renders of 200-300 pixels a side (a shaded object with an edge on a textured
background), so that every file is decoded as a render would be (``synth renderforcnn``
renders far too slowly to make thousands on 2 cores). Each round runs, interleaved so that other
load on the machine hits them alike:

- the stage end to end (``execute_stage``, forced: stage start to renamed output, its fixed
  costs included: the input digests, the index of the tree, the fsyncs) with ``--jobs`` worker
  processes (``loky``), whose encoded images come back through the pool;
- the same with ``--jobs`` threads of the stage's process (``--backend threading``);
- the plain loop: one process decodes and resizes every image the stage keeps (the same
  ``stretch`` resize), nothing encoded or stored.

Printed: images per second of each, the stage's ratio to the loop in each round (and the median),
the CPU an image of the stage's process and of its workers, and the CPU an image of the
encoding alone in one process (the stage's codec, ``codec`` of its manifest), which the
loop does not pay.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import h5py
import record
from renderforcnn_scale import link_renders

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

from posepipe.core.executor import execute_stage, wait_for_removals
from posepipe.core.parallel import Runner, start_fork_server

SOURCES = 16


def write_tree(root: Path, files: int) -> None:
    """``files`` hard links to :data:`SOURCES` synthetic renders in the Render-for-CNN layout
    (written into a temporary folder, renamed into place when complete)."""
    import cv2
    import numpy as np

    tmp = root.parent / f".{root.name}-partial"
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    tree = tmp / "syn_images_cropped_bkg_overlaid"
    tree.mkdir(parents=True)
    rng = np.random.default_rng(0)
    sources = []
    for k in range(SOURCES):
        h, w = (int(v) for v in rng.integers(200, 300, 2))
        yy, xx = np.mgrid[0:h, 0:w]
        background = 120 + 40 * np.sin(xx / (5 + k)) * np.cos(yy / 7) + rng.normal(0, 6, (h, w))
        image = np.dstack([background, background * 0.8 + 30, 200 - background * 0.5])
        cv2.ellipse(image, (w // 2, h // 2), (w // 3, h // 4), 10 * k, 0, 360, (40, 90 + 5 * k, 220), -1)
        sources.append(tmp / f"source{k}.png")
        cv2.imwrite(str(sources[-1]), np.clip(image, 0, 255).astype(np.uint8))
    link_renders(tree, files, lambda i: sources[i % SOURCES])
    os.replace(tmp, root)




def timed_stage(work: Path, values: dict, runner: Runner) -> tuple[int, float, float, float]:
    """One forced run: (images stored, wall s, the stage process's CPU s, its workers' CPU s)."""
    wait_for_removals()
    before = record.children_cpu()
    start, cpu = time.perf_counter(), time.process_time()
    out = execute_stage("prepare-renderforcnn", work, values=values, force=True, runner=runner)
    wall, parent = time.perf_counter() - start, time.process_time() - cpu
    workers = sum(max(0.0, s - before.get(pid, 0.0)) for pid, s in record.children_cpu().items())
    with h5py.File(out.output, "r") as fh:
        n = fh["images"].shape[0]
    return n, wall, parent, workers


def stored_paths(work: Path) -> tuple[Path, list[str]]:
    from posepipe.io.h5 import read_strings

    with h5py.File(work / "rendered.h5", "r") as fh:
        root = Path(fh.attrs["root"])
        paths = read_strings(fh["path"])
    root = root if root.is_absolute() else work / root
    tree = root if root.name == "syn_images_cropped_bkg_overlaid" else root / "syn_images_cropped_bkg_overlaid"
    return tree, paths


def plain_loop(tree: Path, paths: list[str], size: int) -> tuple[int, float, float]:
    """Decode and resize every stored image in this process, keep nothing: (images, wall s, CPU s)."""
    from posepipe.geometry.crops import crop_image
    from posepipe.io.images import read_image_rgb

    start, cpu = time.perf_counter(), time.process_time()
    for rel in paths:
        image = read_image_rgb(tree / rel)
        h, w = image.shape[:2]
        crop_image(image, [1, 1, w, h], size, "stretch")
    return len(paths), time.perf_counter() - start, time.process_time() - cpu


def encode_cpu(tree: Path, paths: list[str], size: int, codec) -> float:
    """CPU seconds a image of encoding the resized images with the stage's codec, in this process."""
    from posepipe.geometry.crops import crop_image
    from posepipe.io.image_stacks import encode_chunk
    from posepipe.io.images import read_image_rgb

    crops = []
    for rel in paths[:300]:
        image = read_image_rgb(tree / rel)
        h, w = image.shape[:2]
        crops.append(crop_image(image, [1, 1, w, h], size, "stretch"))
    start = time.process_time()
    for crop in crops:
        encode_chunk(crop, codec)
    return (time.process_time() - start) / len(crops)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=str(Path(tempfile.gettempdir()) / "posepipe-bench-prepare-renderforcnn"))
    parser.add_argument("--files", type=int, default=2400, help="image files in the tree")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--repeat", type=int, default=2, help="interleaved rounds")
    parser.add_argument("--note", default="", help="the conditions of the run, into the record (other load, ...)")
    args = parser.parse_args(argv)
    if args.note:
        record.note(args.note)
    work = Path(args.workdir)
    from posepipe.core.lock import workdir_lock

    with workdir_lock(work, command="bench/prepare_renderforcnn.py"):
        return _main(args, work)


def _main(args, work: Path) -> int:
    import cv2

    from posepipe.core import registry
    from posepipe.core.manifest import effective_manifest

    processes = Runner(jobs=args.jobs, show_progress=False)
    threads = Runner(jobs=args.jobs, backend="threading", show_progress=False)
    root = work / "data" / "renderforcnn"
    if not root.is_dir():
        write_tree(root, args.files)
    print(f"tree: {args.files} PNG files, hard links to {SOURCES} renders")
    cv2.setNumThreads(1)  # the loop is one single-threaded process, as each worker is
    values = {"size": args.size}
    codec = effective_manifest(registry.load("prepare-renderforcnn"), values)["codec"]
    timed_stage(work, values, processes)  # the pool's workers start, the page cache is warm
    timed_stage(work, values, threads)
    tree, paths = stored_paths(work)
    rounds = []
    for _ in range(args.repeat):
        rounds.append({"processes": timed_stage(work, values, processes), "threads": timed_stage(work, values, threads),
                       "loop": plain_loop(tree, paths, args.size), "load": os.getloadavg()[0]})
    n = rounds[0]["loop"][0]
    print(f"\nprepare renderforcnn, {n} images to {args.size} px, codec {codec!r} (the manifest's), "
          f"--jobs {args.jobs}, {args.repeat} interleaved rounds (stage end to end; plain loop: decode, resize, "
          "nothing stored, 1 process):")
    print("  round  load  loop images/s   processes  ratio   threads  ratio")
    for i, row in enumerate(rounds):
        base = n / row["loop"][1]
        cells = "  ".join(f"{row[k][0] / row[k][1]:9.0f}  {row[k][0] / row[k][1] / base:5.2f}"
                          for k in ("processes", "threads"))
        print(f"  {i + 1:5d}  {row['load']:4.1f}  {base:13.0f}  {cells}")
    loop_cpu = statistics.median(row["loop"][2] for row in rounds) / n * 1000
    for kind in ("processes", "threads"):
        ratios = [row[kind][0] / row[kind][1] / (n / row["loop"][1]) for row in rounds]
        parent = statistics.median(row[kind][2] for row in rounds) / n * 1000
        workers = statistics.median(row[kind][3] for row in rounds) / n * 1000
        print(f"  {kind:9s}: ratio per round median {statistics.median(ratios):.2f} (min {min(ratios):.2f}, "
              f"max {max(ratios):.2f}); CPU an image (median): stage process {parent:.2f} ms, worker processes "
              f"{workers:.2f} ms; loop {loop_cpu:.2f} ms")
    print(f"  encoding alone (codec {codec!r}, one process): {1000 * encode_cpu(tree, paths, args.size, codec):.2f} ms "
          "CPU an image")
    print(f"\nload average at the end: {os.getloadavg()[0]:.1f}; cores: {os.cpu_count()}")
    return 0


if __name__ == "__main__":
    # the workers come from a fork server started with this script, as the command line starts it
    # with its command; it has imported what this script imports, which each worker runs again
    start_fork_server(also=("h5py", "posepipe.core.executor"))
    sys.exit(record.run("prepare_renderforcnn", main))
