"""``prepare objectnet3d``, ``crop`` and ``jitter`` on a synthetic ObjectNet3D release of 20,000+
objects: time and peak memory, with the projection for the real release (201,888 objects).

    .venv/bin/python bench/objectnet3d_scale.py --workdir objectnet3d-scale-work          # about 40 min on 2 busy cores
    .venv/bin/python bench/objectnet3d_scale.py --workdir DIR --images 10500 --jobs 2 --no-dask

The release (``posepipe synth objectnet3d``: 64-96 px images, Pascal3D+'s 12 classes, the
release's quirks, about 2 objects an image) is written once into ``DIR/data/objectnet3d`` and
kept between runs, and so is a small one of the same recipe (``--small-images``, 60: about 100
objects) in ``DIR/small/data/objectnet3d``. Three passes, each in a fresh work directory reading
a release (``prepare objectnet3d --root``), each a stage chain run as a user runs it (``--force``):

- ``small``: the small release, loky ``--jobs`` (the fixed costs: start, imports, pools);
- ``all``: the large release, loky ``--jobs``;
- ``dask``: the large release on a dask.distributed ``LocalCluster`` (``--jobs`` workers, one
  thread each, as the dask tests start it) through ``--backend dask --scheduler``.

For each stage: wall and CPU seconds (the command and its workers), the peak resident memory of
the command's process tree (and of the dask workers in the dask pass; sampled every 50 ms) and
of its main process, in MiB. The two sizes give each stage's memory a fixed part and a part per
object (a line through the two); the projection multiplies the per-object parts out to the real
release's 201,888 objects, and the wall time likewise. The synthetic images are small
(decoding a real 500 x 375 ImageNet JPEG costs more; the record says so beside the figures).
Crop and jitter run at their default settings (224 px, lz4; jitter's lazy homographies).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
from pathlib import Path

import record

ROOT = Path(__file__).resolve().parents[1]
POSEPIPE = [sys.executable, "-c", "from posepipe.cli.app import main; main(prog_name='posepipe')"]
REAL_OBJECTS = 201_888
CLASSES = ("aeroplane", "bicycle", "boat", "bottle", "bus", "car", "chair", "diningtable", "motorbike", "sofa",
           "train", "tvmonitor")
STAGES = ("prepare objectnet3d", "crop", "jitter")
SYNTH_MANIFEST = "image_min = 64\nimage_max = 96\nmodels_per_class = 3\njpeg_quality = 80\n"


def measured(command: list[str], extra_pids=lambda: []) -> dict:
    """:func:`record.measured` without progress bars, naming the posepipe command on failure."""
    return record.measured(command, env={"POSEPIPE_PROGRESS": "0"}, extra_pids=extra_pids,
                           label=" ".join(["posepipe", *command[3:]]))


def make_release(workdir: Path, images: int, jobs: int) -> Path:
    """The synthetic release of ``images`` images in ``workdir/data/objectnet3d`` (kept when there)."""
    root = workdir / "data" / "objectnet3d"
    if (root / "synth.json").exists():
        kept = json.loads((root / "synth.json").read_text())["manifest"]["images"]
        print(f"release: kept from an earlier run ({kept} images)")
        return root
    manifest = workdir / "synth-objectnet3d.toml"
    workdir.mkdir(parents=True, exist_ok=True)
    manifest.write_text(SYNTH_MANIFEST)
    m = measured(POSEPIPE + ["synth", "objectnet3d", "--workdir", str(workdir), "--manifest", str(manifest),
                             "--images", str(images), "--classes", ",".join(CLASSES), "--jobs", str(jobs)])
    print(f"release: synth objectnet3d --images {images} in {m['wall']:.0f} s")
    return root


def objects_of(work: Path) -> dict:
    import h5py

    counts = {}
    for key, name, dataset in (("objects", "annotations.h5", "objects/class"), ("crops", "crops.h5", "images"),
                               ("jitter samples", "jitter.h5", "object")):
        if (work / name).exists():  # a pass stopped before its last stage has no file of it
            with h5py.File(work / name, "r") as fh:
                counts[key] = int(fh[dataset].shape[0])
    return counts


def chain(root: Path, work: Path, jobs: int, scheduler: str | None, extra_pids=lambda: [],
          stages: tuple[str, ...] = STAGES) -> tuple[dict, dict]:
    """``stages`` (prepare objectnet3d, crop and jitter) of the release ``root`` in a fresh work
    directory ``work``."""
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    backend = ["--backend", "dask", "--scheduler", scheduler] if scheduler else []
    common = ["--workdir", str(work), "--force", "--jobs", str(jobs)] + backend
    out = {}
    for stage in stages:
        extra = ["--root", str(root)] if stage == "prepare objectnet3d" else []
        out[stage] = measured(POSEPIPE + stage.split() + common + extra, extra_pids)
        print(f"  {stage}: {out[stage]['wall']:.1f} s wall, {out[stage]['cpu']:.1f} s CPU, "
              f"{out[stage]['tree_mib']:.0f} MiB tree, {out[stage]['main_mib']:.0f} MiB main", flush=True)
    return out, objects_of(work)


PASS_LINE = re.compile(r"^  (prepare objectnet3d|crop|jitter): ([0-9.]+) s wall, ([0-9.]+) s CPU, ([0-9]+) MiB tree, "
                       r"([0-9]+) MiB main$")


def imported(log: str, base: Path) -> dict:
    """The passes of a log of this script (``chain``'s lines under ``<pass> (...):``), their counts
    read from ``base/pass-<name>``; a pass stopped before its last stage keeps the stages it finished."""
    found: dict[str, dict] = {}
    name = None
    for line in log.splitlines():
        head = re.match(r"^(small|all|dask) \(", line)
        if head:
            name = head.group(1)
            continue
        m = PASS_LINE.match(line)
        if m and name:
            found.setdefault(name, {})[m.group(1)] = {"wall": float(m.group(2)), "cpu": float(m.group(3)),
                                                      "tree_mib": float(m.group(4)), "main_mib": float(m.group(5))}
    return {k: (v, objects_of(base / f"pass-{k}")) for k, v in found.items()}


def column_bytes(work: Path) -> float:
    """The bytes of annotations.h5's ``objects`` columns an object: the numbers' bytes and the
    strings' UTF-8 bytes (what a compact in-memory collection of them holds)."""
    import h5py

    with h5py.File(work / "annotations.h5", "r") as fh:
        g = fh["objects"]
        n = g["class"].shape[0]
        total = 0
        for name in g:
            ds = g[name]
            if ds.dtype.kind == "O":
                total += sum(len(v) for v in ds[()])
            else:
                total += ds.dtype.itemsize * ds.size
    return total / max(n, 1)


def sizes_of(work: Path, stages: tuple[str, ...] = STAGES) -> dict:
    names = ("annotations.h5", "crops.h5", "jitter.h5")[:len(stages)]
    return {name: (work / name).stat().st_size / 2**20 for name in names}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("objectnet3d-scale-work"),
                        help="holds the release (kept) and the passes' work directories")
    parser.add_argument("--images", type=int, default=10500, help="images of the synthetic release")
    parser.add_argument("--small-images", type=int, default=60, help="images of the small release")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--no-dask", action="store_true", help="leave the dask pass out")
    parser.add_argument("--passes", default="small,all,dask",
                        help="the passes to run now (comma-separated); the others are read from --saved")
    parser.add_argument("--stages", default=",".join(STAGES),
                        help="the first stages of the chain to run (comma-separated, in chain order; "
                             "'prepare objectnet3d' alone measures prepare)")
    parser.add_argument("--saved", type=Path, default=None,
                        help="each finished pass is kept here (default DIR/passes.json) and not run again")
    parser.add_argument("--import-log", type=Path, default=None,
                        help="a log of this script's pass lines (a run stopped before its record): its passes "
                             "go into --saved, their counts read from their work directories")
    args = parser.parse_args()
    stages = tuple(s for s in STAGES if s in [t.strip() for t in args.stages.split(",")])
    if list(stages) != list(STAGES[:len(stages)]) or not stages:
        parser.error(f"--stages: the first stages of {', '.join(STAGES)} (each needs the ones before)")
    base = args.workdir.absolute()
    saved_path = args.saved or base / "passes.json"
    root = make_release(base, args.images, args.jobs)
    small_root = make_release(base / "small", args.small_images, args.jobs)
    print(f"load average at the start: {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores)\n")
    passes = {k: (v["stages"], v["counts"]) for k, v in (json.loads(saved_path.read_text()).items()
                                                         if saved_path.exists() else [])}
    if args.import_log:
        passes.update(imported(args.import_log.read_text(), base))
    wanted = [p for p in args.passes.split(",") if p and not (p == "dask" and args.no_dask)]

    def save(name: str, result: tuple[dict, dict]) -> None:
        passes[name] = result
        current = json.loads(saved_path.read_text()) if saved_path.exists() else {}
        current[name] = {"stages": {k: {m: v for m, v in d.items() if m != "output"} for k, d in result[0].items()},
                         "counts": result[1]}
        saved_path.write_text(json.dumps(current, indent=1) + "\n")

    for name, result in list(passes.items()):
        save(name, result)
    if "small" in wanted:
        print("small (loky):", flush=True)
        save("small", chain(small_root, base / "pass-small", args.jobs, None, stages=stages))
    if "all" in wanted:
        print("all (loky):", flush=True)
        save("all", chain(root, base / "pass-all", args.jobs, None, stages=stages))
    if "dask" in wanted:
        import distributed

        print("dask (LocalCluster):", flush=True)
        with distributed.LocalCluster(n_workers=args.jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                                      dashboard_address=None) as cluster, distributed.Client(cluster) as client:
            pids = list(client.run(os.getpid).values())
            save("dask", chain(root, base / "pass-dask", args.jobs, cluster.scheduler_address, lambda: pids,
                               stages=stages))
    if "small" not in passes or "all" not in passes:
        print("the small and all passes are both needed for the table (run them, or give --import-log)")
        return
    sizes = sizes_of(base / "pass-all", stages)
    lines = [f"Synthetic ObjectNet3D release: {passes['all'][1]['objects']:,} objects in {args.images:,} images "
             f"(64-96 px), Pascal3D+'s 12 classes; --jobs {args.jobs}; load average at the end "
             f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other work shared the machine).", ""]
    lines.append("| pass | stage | objects | wall s | CPU s | ms CPU an object | peak tree MiB | peak main MiB |")
    lines.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, (passed, counts) in passes.items():
        n = counts["objects"]
        for stage in stages:
            m = passed.get(stage)
            if m is None:
                lines.append(f"| {name} | {stage} | {n:,} | not finished in the time the run had | | | | |")
                continue
            lines.append(f"| {name} | {stage} | {n:,} | {m['wall']:.1f} | {m['cpu']:.1f} | {1000 * m['cpu'] / n:.2f} | "
                         f"{m['tree_mib']:.0f} | {m['main_mib']:.0f} |")
    lines += ["", "Crops: " + ", ".join(f"{k} {v:,}" for k, v in passes["all"][1].items() if v is not None)
              + "; files of the all pass: " + ", ".join(f"{k} {v:.0f} MiB" for k, v in sizes.items()), ""]
    if stages == ("prepare objectnet3d",):
        lines += [f"annotations.h5's objects columns: {column_bytes(base / 'pass-all'):.0f} bytes an object "
                  "(numbers and the strings' UTF-8 bytes).", ""]
    small, full = passes["small"][0], passes["all"][0]
    a, b = passes["small"][1]["objects"], passes["all"][1]["objects"]
    lines.append(f"Projection for the real release ({REAL_OBJECTS:,} objects), from the two sizes ({a:,} and {b:,} "
                 "objects; memory and wall time each a fixed part + a part per object, the line through the two):")
    lines.append("")
    lines.append("| stage | main MiB per 1,000 objects | main MiB projected | tree MiB projected | "
                 "wall min projected (this machine) |")
    lines.append("| --- | ---: | ---: | ---: | ---: |")
    for stage in stages:
        slope_main = (full[stage]["main_mib"] - small[stage]["main_mib"]) / (b - a)
        slope_tree = (full[stage]["tree_mib"] - small[stage]["tree_mib"]) / (b - a)
        main_real = full[stage]["main_mib"] + slope_main * (REAL_OBJECTS - b)
        tree_real = full[stage]["tree_mib"] + slope_tree * (REAL_OBJECTS - b)
        slope_wall = (full[stage]["wall"] - small[stage]["wall"]) / (b - a)
        wall_real = (full[stage]["wall"] + slope_wall * (REAL_OBJECTS - b) if slope_wall > 0
                     else full[stage]["wall"] / b * REAL_OBJECTS) / 60
        lines.append(f"| {stage} | {1000 * slope_main:.1f} | {main_real:.0f} | {tree_real:.0f} | {wall_real:.0f} |")
    text = "\n".join(lines)
    print("\n" + text)
    record.results(text)
    record.note(f"load average at the end {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; stages measured: "
                + ", ".join(stages))


if __name__ == "__main__":
    sys.exit(record.run("objectnet3d_scale", main, markdown=True))
