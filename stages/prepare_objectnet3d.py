"""``posepipe prepare objectnet3d``: an ObjectNet3D release folder into ``annotations.h5``.

Reference (inputs, outputs and every stored field): ``docs/prepare.md``, section "ObjectNet3D".
The file is the one ``prepare pascal3d`` writes, plus ObjectNet3D's own columns and attributes
(:mod:`posepipe.objectnet3d.annotations`).

Convention: angles in degrees, azimuth in [0, 360); pixels 1-based in ``bbox``/``bbox_clipped``;
    ``rotation``: camera, column vectors (posepipe.geometry).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.core.stage import Check, Option, Stage
from posepipe.core.tables import text_table
from posepipe.io import contracts as C
from posepipe.io.h5 import stored_root
from posepipe.objectnet3d.annotations import (
    object_columns,
    plan_records,
    read_record_objects,
    write_objectnet3d_annotations,
)
from posepipe.objectnet3d.layout import ANNOTATIONS, CLASSES_FILE, check_classes, read_classes, split_list_path
from posepipe.objectnet3d.splits import SplitRule, build_global_splits
from posepipe.pascal3d.annotations import ObjectColumns, collect_rows

SPLITS = ("train", "val", "test")


def dataset_root(manifest: dict, workdir: Path) -> Path:
    """``root`` of the manifest, or ``<workdir>/data/objectnet3d`` when empty (where synth writes)."""
    root = manifest["root"]
    return (Path(root) if root else Path(workdir) / "data" / "objectnet3d").absolute()


def split_rule(manifest: dict) -> SplitRule:
    if manifest["train_list"] == manifest["test_list"]:
        raise InputError(f"train_list and test_list are both {manifest['train_list']!r}",
                         hint="the test images must be another list than the training images")
    return SplitRule(train_list=manifest["train_list"], test_list=manifest["test_list"],
                     validation_share=float(manifest["validation_share"]),
                     validation_seed=int(manifest["validation_seed"]))


def _inputs(manifest: dict, workdir: Path) -> dict[str, Path]:
    root = dataset_root(manifest, workdir)
    paths = {"annotations": root / ANNOTATIONS, "classes": root / CLASSES_FILE,
             "train_list": split_list_path(root, manifest["train_list"]),
             "test_list": split_list_path(root, manifest["test_list"])}
    if (root / "CAD").exists():
        paths["cad"] = root / "CAD"
    return paths


def _parse_classes(text: str) -> list[str]:
    return [] if text.strip().lower() in ("", "all") else [c.strip() for c in text.split(",") if c.strip()]


def _table(rows: ObjectColumns, classes: list[str]) -> str:
    splits = rows.strings("split")
    counts = Counter((c, s or "none") for c, s in zip(rows.strings("class"), splits))
    columns = list(SPLITS) + (["none"] if "" in splits else [])
    lines = []
    for cls in classes:
        values = [counts[(cls, c)] for c in columns]
        lines.append([cls] + values + [sum(values)])
    totals = [sum(counts[(cls, c)] for cls in classes) for c in columns]
    lines.append(["total"] + totals + [sum(totals)])
    header = ["class"] + columns + ["total"]
    return "\n".join(text_table(header, lines, min_widths=[0] + [7] * (len(header) - 1)))


def _summary(rows, records: int, classes: list[str], left_out: Counter, notes: Counter) -> str:
    lines = [f"{len(rows)} objects from {records} records of {len(classes)} classes", "", _table(rows, classes)]
    if left_out:
        lines += ["", "left out:"] + [f"  {count:6d}  {why}" for why, count in sorted(left_out.items())]
    if notes:
        lines += ["", "noted:"] + [f"  {count:6d}  {why}" for why, count in sorted(notes.items())]
    return "\n".join(lines)


def run(manifest: dict, inputs) -> dict:
    root = dataset_root(manifest, inputs.workdir)
    strict = bool(manifest["strict"])
    rule = split_rule(manifest)
    known = read_classes(root)
    classes = check_classes(manifest["classes"], known, root / CLASSES_FILE) if manifest["classes"] else list(known)
    table = build_global_splits(root, rule)
    notes: Counter = Counter()
    if table.conflicts:
        notes[f"images in both {rule.train_list}.txt and {rule.test_list}.txt (kept in test)"] += table.conflicts
    items = plan_records(root, known, classes)
    if not items:
        raise InputError("no annotation files (Annotations/<id>.mat)", path=root / ANNOTATIONS,
                         hint="check --root; `posepipe synth objectnet3d` writes a synthetic release")
    results = inputs.runner.map(read_record_objects, items, desc="reading records", unit="record")
    rows = object_columns()
    collected = collect_rows(results, root, table, strict, inputs.log, notes, into=rows)
    if not len(rows):
        raise InputError("no objects of the selected classes in any readable record", path=root / ANNOTATIONS)
    held = set(rows.strings("class"))
    present = [c for c in classes if c in held]
    write_objectnet3d_annotations(inputs.output, rows, root, present, strict, inputs.log, notes, {
        "root": stored_root(root, inputs.workdir), "classes": json.dumps(present),
        "splits": json.dumps(rule.describe(), sort_keys=True), "dataset_classes": json.dumps(list(known))})
    left_out, skipped = collected.left_out, collected.skipped_records
    if skipped:
        left_out["unreadable records (whole files)"] = skipped
    return {"summary": _summary(rows, len(items) - skipped, present, left_out, notes),
            "attrs": {"objects": len(rows), "skipped_records": skipped}}


STAGE = Stage(
    name="prepare-objectnet3d",
    version=1,
    run=run,
    output=C.ANNOTATIONS,
    inputs=_inputs,
    upstream=("synth-objectnet3d",),
    dataset_root=dataset_root,
    options=(
        Option(("--root",), "root", "ObjectNet3D release folder (default: WORKDIR/data/objectnet3d, where "
               "`posepipe synth objectnet3d` writes).", metavar="DIR"),
        Option(("--strict",), "strict", "Stop at the first unreadable record (exit status 2) instead of "
               "skipping it with a warning.", is_flag=True),
        Option(("--classes",), "classes", "Comma-separated classes to read (default: all of "
               "Image_sets/classes.txt).", parse=_parse_classes, metavar="LIST"),
        Option(("--validation-share",), "validation_share", "Share of the training list's images held out "
               "as the validation split (default 0.1).", parse=float, metavar="F"),
    ),
    checks={
        "classes": Check(types=(list,)),
        "validation_share": Check(min=0.0, max=1.0),
    },
    examples="""
posepipe prepare objectnet3d                   # the synthetic release in WORKDIR/data/objectnet3d
posepipe prepare objectnet3d --root ~/ObjectNet3D
posepipe prepare objectnet3d --root DIR --strict --classes bottle,cup --validation-share 0.2
""",
)
