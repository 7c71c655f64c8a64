"""Render-for-CNN's set at its full size: render speed and memory, and ``prepare renderforcnn`` on
many files.

    .venv/bin/python bench/renderforcnn_scale.py                      # both parts (about 15 min on 2 cores)
    .venv/bin/python bench/renderforcnn_scale.py --render-images 48 --prepare-files 20000,40000,100000

1. **Render** (``synth renderforcnn`` as a user runs it, one job): images per second per core at
   Render-for-CNN's output size (1920 x 1080 at 50 %: 960 x 540 renders, then the crop and the
   background), on the built-in ShapeNet-layout models and, when ``../shared/renderforcnn`` is
   there, on Render-for-CNN's own textured ShapeNet chair over its 20 SUN2012 backgrounds. Per
   core: images over the command's CPU seconds (its own and its workers'), so other load on the
   machine does not inflate it; the wall time is printed beside it. Peak memory: the largest
   resident set of the command's process tree. Projected: 2.4 M images on 16 cores and on 4 x 16
   cores at that rate, beside Render-for-CNN's own figure (its README: about 8 hours on 6
   multi-core servers to render 2.4 M images, 1-2 hours on one server to crop them).
2. **Prepare** (``prepare renderforcnn --size 64 --jobs 2`` on a fresh work directory, so its
   inputs' digests are computed too, as on a first run): wall time, CPU time and peak memory of
   the whole command and of planning alone (the executor's input digests), on trees of N files
   in the real layout (12 synsets, 30 images a model folder, Render-for-CNN's names), every file
   a hard link to one 64 x 64 JPEG: the per-file costs (walk, digests, index, HDF5 rows), not
   the decoding of real 250-pixel crops. The slope is a least-squares line through the sizes.

Prints the tables and records them (``bench/record.py``: ``bench/results/renderforcnn_scale/``).
Rerun after the textured renderer lands: part 1 measures whatever ``render_rgba`` calls.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

import record

ROOT = Path(__file__).resolve().parents[1]
SHARED_DEMO = ROOT.parent / "shared" / "renderforcnn" / "demo_render"
POSEPIPE = [sys.executable, "-c", "from posepipe.cli.app import main; main(prog_name='posepipe')"]
PAPER_IMAGES = 2_400_000
R4CNN_RENDER_HOURS, R4CNN_SERVERS, R4CNN_CROP_HOURS = 8.0, 6, (1.0, 2.0)


def measured(command: list[str], env: dict | None = None) -> dict:
    """:func:`record.measured`: wall and CPU seconds, peak memory of the tree and the main process."""
    return record.measured(command, env=env)


# --------------------------------------------------------------------------- 1. render

def shared_chair_root(base: Path) -> Path | None:
    """A ShapeNet root holding Render-for-CNN's demo chair (a link to ../shared), or None."""
    model = SHARED_DEMO / "sample_model"
    if not (model / "model.obj").is_file():
        return None
    folder = base / "shapenet" / "03001627"
    folder.mkdir(parents=True)
    (folder / "21bfb150cfc23accb01c58badc8bbc39").symlink_to(model)
    return base / "shapenet"


def render_part(images: int, base: Path) -> list[str]:
    cases = [("built-in ShapeNet-layout models (5 car + 5 chair, textured)", ["--classes", "car,chair"], images, 2)]
    chair = shared_chair_root(base)
    if chair is not None:
        cases.append(("Render-for-CNN's ShapeNet chair, SUN2012 backgrounds",
                      ["--classes", "chair", "--shapenet", str(chair), "--backgrounds",
                       str(SHARED_DEMO / "sample_bkg_images")], images, 1))
    lines = ["| models | images | wall s | CPU s | images / s / core | peak memory MiB | 2.4 M on 16 cores | "
             "2.4 M on 4 x 16 cores |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for k, (label, flags, per_class, classes) in enumerate(cases):
        work = base / f"render-{k}"
        got = measured(POSEPIPE + ["synth", "renderforcnn", *flags, "--per-class", str(per_class),
                                   "--resolution-percentage", "50", "--jobs", "1", "--workdir", str(work)],
                       env={"POSEPIPE_PROGRESS": "0"})
        count = sum(1 for _ in (work / "data" / "renderforcnn").rglob("*.jpg"))
        rate = count / got["cpu"]
        hours16, hours64 = PAPER_IMAGES / rate / 16 / 3600, PAPER_IMAGES / rate / 64 / 3600
        lines.append(f"| {label} | {count} | {got['wall']:.1f} | {got['cpu']:.1f} | {rate:.2f} | "
                     f"{got['tree_mib']:.0f} | {hours16:.1f} h | {hours64:.1f} h |")
        assert count == per_class * classes, (count, per_class, classes)
        shutil.rmtree(work)
    total_rate = PAPER_IMAGES / (R4CNN_RENDER_HOURS * 3600)
    lines += ["", f"Render-for-CNN (its README): {PAPER_IMAGES:,} images rendered in about "
              f"{R4CNN_RENDER_HOURS:.0f} hours on {R4CNN_SERVERS} multi-core servers ({total_rate:.0f} images/s in "
              f"all; {total_rate / (R4CNN_SERVERS * 20):.2f} images/s per rendering thread if each server ran its "
              f"default g_syn_rendering_thread_num = 20), then {R4CNN_CROP_HOURS[0]:.0f}-{R4CNN_CROP_HOURS[1]:.0f} "
              "hours to crop them on one server (and the overlay after that, not timed in its README). "
              "posepipe's figure covers render, crop, overlay and JPEG together."]
    return lines


# --------------------------------------------------------------------------- 2. prepare

LINKS_A_FILE = 50_000  # under ext4's 65,000 hard links an inode


def write_tree(root: Path, files: int) -> Path:
    """``files`` hard links to a few 64 x 64 JPEGs in the Render-for-CNN layout."""
    import cv2
    import numpy as np

    tree = root / "syn_images_cropped_bkg_overlaid"
    tree.mkdir(parents=True)
    ramp = np.linspace(0, 255, 64, dtype=np.float64)
    image = np.dstack([ramp[None, :] * np.ones((64, 1)), ramp[:, None] * np.ones((1, 64)), np.full((64, 64), 90.0)])
    cv2.circle(image, (30, 34), 14, (20, 200, 240), -1)  # a smooth image with an edge: compresses like a render
    sources = []
    for k in range(files // LINKS_A_FILE + 1):
        sources.append(root / f"source{k}.jpg")
        cv2.imwrite(str(sources[-1]), np.roll(image, k, axis=1).astype(np.uint8))
    link_renders(tree, files, lambda i: sources[i // LINKS_A_FILE])
    return tree


def link_renders(tree: Path, files: int, source_of) -> None:
    """``files`` hard links in ``tree`` named as Render-for-CNN's renders: the 12 synsets in
    turn, 30 views a model (``{synset}/{md5}/{synset}_{md5}_a.._e.._t.._d002.{ext}``), link ``i``
    to the file ``source_of(i)`` (its extension kept)."""
    from posepipe.pascal3d.layout import SYNSETS

    synsets = list(SYNSETS.values())
    for i in range(files):
        source = Path(source_of(i))
        synset = synsets[i % 12]
        k = i // 12
        model = f"{k // 30:032x}"
        folder = tree / synset / model
        if k % 30 == 0:
            folder.mkdir(parents=True)
        j = k % 30
        os.link(source, folder / f"{synset}_{model}_a{(j * 12) % 360:03d}_e{j % 30:03d}_t{(j * 7) % 360:03d}_d002"
                                 f"{source.suffix}")


def slope(xs: list[float], ys: list[float]) -> tuple[float, float]:
    import numpy as np

    a, b = np.polyfit(np.asarray(xs, dtype=float), np.asarray(ys, dtype=float), 1)
    return float(a), float(b)


def prepare_part(sizes: list[int], base: Path) -> list[str]:
    lines = ["| files | planning wall s | planning peak MiB | command wall s | command CPU s | peak MiB (main) | "
             "peak MiB (all processes) | rendered.h5 MiB |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    rows = []
    plan_code = ("import sys; from posepipe.core.executor import plan_stage; "
                 "plan_stage('prepare-renderforcnn', sys.argv[1], {'root': sys.argv[2], 'size': 64})")
    for files in sizes:
        folder = base / f"tree-{files}"
        tree = write_tree(folder, files)
        planning = measured([sys.executable, "-c", plan_code, str(folder / "plan-work"), str(tree)])
        work = folder / "work"
        got = measured(POSEPIPE + ["prepare", "renderforcnn", "--root", str(tree), "--size", "64", "--jobs", "2",
                                   "--workdir", str(work)], env={"POSEPIPE_PROGRESS": "0"})
        size_mib = (work / "rendered.h5").stat().st_size / 2**20
        rows.append((files, planning, got))
        lines.append(f"| {files:,} | {planning['wall']:.1f} | {planning['main_mib']:.0f} | {got['wall']:.1f} | "
                     f"{got['cpu']:.1f} | {got['main_mib']:.0f} | {got['tree_mib']:.0f} | {size_mib:.0f} |")
        print(f"(measured {files:,} files: {got['wall']:.0f} s)", file=sys.stderr, flush=True)
        shutil.rmtree(folder)
    xs = [r[0] for r in rows]
    wall_a, wall_b = slope(xs, [r[2]["wall"] for r in rows])
    cpu_a, _ = slope(xs, [r[2]["cpu"] for r in rows])
    mem_a, mem_b = slope(xs, [r[2]["main_mib"] for r in rows])
    plan_a, _ = slope(xs, [r[1]["wall"] for r in rows])
    plan_mem_a, _ = slope(xs, [r[1]["main_mib"] for r in rows])
    per_million = 1e6
    lines += ["", f"Slopes (least squares over the sizes), per million files: the command {wall_a * per_million:.0f} s "
              f"wall and {cpu_a * per_million:.0f} CPU s, of which planning (the input digests) "
              f"{plan_a * per_million:.0f} s; peak memory of the main process {mem_a * per_million:.0f} MiB "
              f"(intercept {mem_b:.0f} MiB), of planning alone {plan_mem_a * per_million:.0f} MiB.",
              f"Projected for 2.4 M files: {(wall_a * PAPER_IMAGES + wall_b) / 60:.0f} min wall on this machine "
              f"(--jobs 2, tiny images), main process peak about {(mem_a * PAPER_IMAGES + mem_b) / 1024:.1f} GiB."]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--render-images", type=int, default=48, help="images a class of each render case")
    parser.add_argument("--prepare-files", default="25000,50000,100000", help="comma-separated tree sizes")
    parser.add_argument("--skip-render", action="store_true")
    parser.add_argument("--skip-prepare", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="posepipe-rfc-scale-") as tmp:
        base = Path(tmp)
        if not args.skip_render:
            print("## Render (synth renderforcnn, --jobs 1, 960 x 540)\n")
            print("\n".join(render_part(args.render_images, base)) + "\n")
        if not args.skip_prepare:
            sizes = [int(v) for v in args.prepare_files.split(",") if v]
            print("## prepare renderforcnn on N files (--size 64, --jobs 2, a fresh work directory)\n")
            print("\n".join(prepare_part(sizes, base)))
    print(f"\nload average at the end: {os.getloadavg()[0]:.1f} (2 cores)")


if __name__ == "__main__":
    sys.exit(record.run("renderforcnn_scale", main))
