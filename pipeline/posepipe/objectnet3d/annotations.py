"""An ObjectNet3D release's records as rows of objects, written into ``annotations.h5``.

The file is the one ``prepare pascal3d`` writes (docs/contracts.md, "annotations.h5": the same
``objects`` columns, the ``cad`` group, the ``root`` / ``classes`` / ``splits`` attributes), so
the stages that read it run on either data set; ObjectNet3D adds the columns
``viewpoint_source``, ``viewpoint_annotated``, ``shapenet_synset``, ``shapenet_models`` and the
attributes ``dataset`` ("objectnet3d") and ``dataset_classes`` (the release's class list).

:func:`plan_records` lists ``Annotations/*.mat``; :func:`read_record_objects` parses one record
and its image header into rows (in worker processes); the rows are gathered by
:func:`posepipe.pascal3d.annotations.collect_rows` with :class:`~posepipe.objectnet3d.splits.GlobalSplits`
into compact columns (:func:`object_columns`: about the bytes of the output columns an object);
:func:`write_objectnet3d_annotations` writes the file.

Convention: angles in degrees (posepipe.objectnet3d.records); pixels 1-based in
    ``bbox``/``bbox_clipped``; ``rotation``: camera, column vectors (posepipe.geometry).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py

from posepipe.core.errors import InputError
from posepipe.io.h5 import write_strings
from posepipe.objectnet3d.layout import ANNOTATIONS, DATASET, SOURCE, image_path
from posepipe.pascal3d.annotations import (
    BOOL_COLUMNS,
    STRING_COLUMNS,
    ObjectColumns,
    RecordObjects,
    clipped_box,
    write_cad_models,
    write_object_columns,
)

EXTRA_STRING_COLUMNS = ("viewpoint_source", "shapenet_synset", "shapenet_models")
EXTRA_BOOL_COLUMNS = ("viewpoint_annotated",)


@dataclass(frozen=True)
class RecordItem:
    """One annotation file to read: the release root, its path relative to it, the release's
    classes and the selected ones."""

    root: str
    rel: str
    known: tuple[str, ...]
    selected: tuple[str, ...]


def plan_records(root: Path, known: tuple[str, ...], selected: list[str]) -> list[RecordItem]:
    """Every ``Annotations/*.mat`` of the release, in path order."""
    folder = Path(root) / ANNOTATIONS
    # one root string and one tuple of classes shared by every item: a record costs its path only
    text, chosen = str(root), tuple(selected)
    return [RecordItem(text, p.relative_to(root).as_posix(), known, chosen) for p in sorted(folder.glob("*.mat"))]


def _row(obj, record, item: RecordItem, image_rel: str, width: int, height: int, out: RecordObjects) -> dict | None:
    base = obj.base
    if base.cls not in item.known:
        out.left_out["class not in Image_sets/classes.txt"] += 1
        return None
    if base.cls not in item.selected:
        out.left_out["class not selected"] += 1
        return None
    box = clipped_box(base.bbox, width, height, base.index, out)
    if box is None:
        return None
    clipped, outside = box
    if not obj.viewpoint_annotated:
        out.notes["objects without a viewpoint (kept, no pose target)"] += 1
    elif not obj.has_viewpoint:
        out.notes["objects with angles but distance 0 or missing (kept, no pose target)"] += 1
    if obj.viewpoint_source in ("coarse", "mixed"):
        out.notes[f"viewpoints read from the _coarse fields ({obj.viewpoint_source})"] += 1
    if obj.azimuth_wrapped:
        out.notes["azimuths outside [0, 360) normalised"] += 1
    for name in obj.defaults:
        out.notes[f"empty {name} given the annotation tool's default"] += 1
    return {
        "image": image_rel, "record": item.rel, "index": base.index, "class": base.cls, "source": SOURCE,
        "bbox": base.bbox, "bbox_clipped": clipped, "box_outside": outside,
        "azimuth": obj.azimuth, "elevation": obj.elevation, "theta": obj.theta, "distance": obj.distance,
        "focal": obj.focal, "viewport": obj.viewport, "px": obj.px, "py": obj.py,
        "azimuth_coarse": obj.azimuth_coarse, "elevation_coarse": obj.elevation_coarse,
        "has_viewpoint": obj.has_viewpoint, "coarse": obj.coarse, "cad_index": base.cad_index,
        "truncated": base.truncated, "occluded": base.occluded, "difficult": base.difficult,
        "has_keypoints": base.has_keypoints,
        "width": width, "height": height, "quarter_turns": 0,
        "record_width": record.imgsize[0] if record.imgsize else 0,
        "record_height": record.imgsize[1] if record.imgsize else 0,
        "viewpoint_source": obj.viewpoint_source, "viewpoint_annotated": obj.viewpoint_annotated,
        "shapenet_synset": obj.shapenet_synset, "shapenet_models": obj.shapenet_models,
    }


def read_record_objects(item: RecordItem) -> RecordObjects:
    """Parse one annotation file and its image header. Module-level: runs in worker processes."""
    from posepipe.io.images import image_info
    from posepipe.objectnet3d.records import read_objectnet3d_record

    root = Path(item.root)
    out = RecordObjects(rel=item.rel)
    try:
        record = read_objectnet3d_record(root / item.rel)
    except InputError as exc:
        out.error = exc.line()
        return out
    image_rel = image_path(Path(item.rel).stem)
    if record.format == "v7.3":
        out.notes["records read as MAT v7.3"] += 1
    try:
        width, height = image_info(root / image_rel).size_for(record.imgsize, 0)
    except InputError as exc:
        out.left_out["image missing or unreadable"] += len(record.objects)
        out.error_image = exc.line()
        return out
    if record.imgsize is not None and tuple(record.imgsize) != (width, height):
        out.notes["images whose imgsize disagrees with the file (file size used)"] += 1
    for obj in record.objects:
        row = _row(obj, record, item, image_rel, width, height, out)
        if row is not None:
            out.rows.append(row)
    return out


def object_columns() -> ObjectColumns:
    """The compact columns :func:`posepipe.pascal3d.annotations.collect_rows` gathers ObjectNet3D's
    rows into: Pascal3D+'s and ObjectNet3D's own."""
    return ObjectColumns(strings=STRING_COLUMNS + EXTRA_STRING_COLUMNS, bools=BOOL_COLUMNS + EXTRA_BOOL_COLUMNS)


def write_objectnet3d_annotations(path: Path, rows: ObjectColumns, root: Path, classes: list[str], strict: bool,
                                  log: Callable[[str], None], notes: Counter, attrs: dict) -> None:
    """Write ``annotations.h5``: the ``objects`` columns of ``rows`` (:func:`object_columns`:
    Pascal3D+'s and ObjectNet3D's own), the CAD models of the ``classes`` that have objects, then
    the root attributes ``attrs`` and ``dataset``."""
    from posepipe.objectnet3d.cad import cad_sources, load_cad_class

    present = set(rows.strings("class"))
    with h5py.File(path, "w", track_order=True) as fh:
        objects = fh.create_group("objects")
        write_object_columns(objects, rows)
        for name in EXTRA_STRING_COLUMNS:
            write_strings(objects, name, rows.strings(name))
        for name in EXTRA_BOOL_COLUMNS:
            objects.create_dataset(name, data=rows.numbers(name).astype(bool).reshape(len(rows)))
        write_cad_models(fh.create_group("cad"), [c for c in classes if c in present],
                         lambda cls: cad_sources(root, cls), lambda cls: load_cad_class(root, cls), root / "CAD",
                         strict, log, notes)
        for key, value in attrs.items():
            fh.attrs[key] = value
        fh.attrs["dataset"] = DATASET
