"""A PASCAL3D+ release's records as rows of objects, written into ``annotations.h5``.

:func:`plan_records` lists the annotation files of the selected classes and sources;
:func:`read_record_objects` parses one record and its image header into rows (in worker
processes); :func:`collect_rows` gathers the rows in record order, with their split, and what
was left out; :func:`write_annotations` writes the file of docs/contracts.md
("annotations.h5"): the ``objects`` columns and the ``cad`` models.

Convention: angles in degrees; pixels 1-based in ``bbox``/``bbox_clipped``; ``rotation``:
    camera, column vectors (posepipe.geometry).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.so3 import viewpoint_to_rotmat
from posepipe.io.h5 import write_strings
from posepipe.names import ANGLE_KEYS
from posepipe.pascal3d.layout import CLASSES, annotation_dir, image_dir, image_extension
from posepipe.pascal3d.splits import SplitTable

FLOAT_COLUMNS = ANGLE_KEYS + ("distance", "focal", "viewport", "px", "py", "azimuth_coarse", "elevation_coarse")
BOOL_COLUMNS = ("box_outside", "has_viewpoint", "coarse", "truncated", "occluded", "difficult", "has_keypoints")
INT_COLUMNS = {"index": np.int32, "cad_index": np.int32, "width": np.int32, "height": np.int32,
               "record_width": np.int32, "record_height": np.int32, "quarter_turns": np.int8}
STRING_COLUMNS = ("image", "record", "class", "source", "split")


@dataclass(frozen=True)
class RecordItem:
    """One annotation file to read: the release root, its path relative to it, its class and
    source folder, and the quarter turns (clockwise) its image is decoded with."""

    root: str
    rel: str
    cls: str
    source: str
    turns: int


@dataclass
class RecordObjects:
    """What one record gave: its object rows, counts of objects left out and of facts noted, and
    the one-line problems (the record unreadable, its image unreadable, empty boxes)."""

    rel: str
    rows: list[dict] = field(default_factory=list)
    left_out: Counter = field(default_factory=Counter)
    notes: Counter = field(default_factory=Counter)
    error: str | None = None
    error_image: str | None = None
    bad_boxes: list[str] = field(default_factory=list)


@dataclass
class Collected:
    """The rows of every readable record, in record order, what was left out and the number of
    unreadable records."""

    rows: list[dict]
    left_out: Counter
    skipped_records: int


def plan_records(root: Path, classes: list[str], sources: list[str],
                 rotations: dict[str, int]) -> tuple[list[RecordItem], set[tuple[str, str]]]:
    """The annotation files of every class and source folder present, in path order, and the
    ``(class, source)`` folders present. ``rotations``: ``{image path: quarter turns}``."""
    items = []
    present: set[tuple[str, str]] = set()
    for cls in classes:
        for source in sources:
            folder = root / annotation_dir(cls, source)
            if not folder.is_dir():
                continue
            present.add((cls, source))
            for path in sorted(folder.glob("*.mat")):
                rel = path.relative_to(root).as_posix()
                image_rel = f"{image_dir(cls, source)}/{path.stem}"
                turns = next((t for p, t in rotations.items() if Path(p).with_suffix("").as_posix() == image_rel), 0)
                items.append(RecordItem(str(root), rel, cls, source, turns))
    return items, present


def _oriented_size(image_path: Path, imgsize, turns: int) -> tuple[int, int]:
    """The (width, height) :func:`posepipe.io.images.read_image_rgb` will return, from the header only."""
    from posepipe.io.images import image_info

    return image_info(image_path).size_for(imgsize, turns)


def _object_row(obj, record, item: RecordItem, image_rel: str, width: int, height: int,
                out: RecordObjects) -> dict | None:
    """The row of one object of the record, or None (counted in ``out.left_out``) when it is left out."""
    if obj.cls not in CLASSES:
        out.left_out["not one of the 12 classes"] += 1
        return None
    if obj.cls != item.cls:
        out.left_out["other class than the record's folder (kept from its own)"] += 1
        return None
    if obj.bbox is None:
        out.left_out["no box"] += 1
        return None
    x1, y1, x2, y2 = obj.bbox
    clipped = np.array([max(x1, 1.0), max(y1, 1.0), min(x2, float(width)), min(y2, float(height))])
    if clipped[2] < clipped[0] or clipped[3] < clipped[1]:
        out.left_out["box empty or wholly outside the image"] += 1
        out.bad_boxes.append(f"object {obj.index}: box x1 y1 x2 y2 = {x1:g} {y1:g} {x2:g} {y2:g} is empty "
                             f"or wholly outside the {width} x {height} image")
        return None
    outside = bool(x1 < 1 or y1 < 1 or x2 > width or y2 > height)
    if outside:
        out.notes["boxes partly outside the image (clipped in bbox_clipped)"] += 1
    if obj.coarse:
        out.notes["objects with coarse angles only (distance 0)"] += 1
    return {
        "image": image_rel, "record": item.rel, "index": obj.index, "class": item.cls, "source": item.source,
        "bbox": obj.bbox, "bbox_clipped": clipped, "box_outside": outside,
        "azimuth": obj.azimuth, "elevation": obj.elevation, "theta": obj.theta, "distance": obj.distance,
        "focal": obj.focal, "viewport": obj.viewport, "px": obj.px, "py": obj.py,
        "azimuth_coarse": obj.azimuth_coarse, "elevation_coarse": obj.elevation_coarse,
        "has_viewpoint": obj.has_viewpoint, "coarse": obj.coarse, "cad_index": obj.cad_index,
        "truncated": obj.truncated, "occluded": obj.occluded, "difficult": obj.difficult,
        "has_keypoints": obj.has_keypoints,
        "width": width, "height": height, "quarter_turns": item.turns,
        "record_width": record.imgsize[0] if record.imgsize else 0,
        "record_height": record.imgsize[1] if record.imgsize else 0,
    }


def read_record_objects(item: RecordItem) -> RecordObjects:
    """Parse one annotation file and its image header. Module-level: runs in worker processes."""
    from posepipe.pascal3d.records import read_record

    root = Path(item.root)
    out = RecordObjects(rel=item.rel)
    try:
        record = read_record(root / item.rel)
    except InputError as exc:
        out.error = exc.line()
        return out
    filename = Path(record.filename).name if record.filename else Path(item.rel).stem + image_extension(item.source)
    image_rel = f"{image_dir(item.cls, item.source)}/{filename}"
    if record.format == "v7.3":
        out.notes["records read as MAT v7.3"] += 1
    try:
        width, height = _oriented_size(root / image_rel, record.imgsize, item.turns)
    except InputError as exc:
        out.left_out["image missing or unreadable"] += len(record.objects)
        out.error_image = exc.line()
        return out
    if record.imgsize is not None and tuple(record.imgsize) != (width, height):
        out.notes["images whose imgsize disagrees with the file (file size used)"] += 1
    for obj in record.objects:
        row = _object_row(obj, record, item, image_rel, width, height, out)
        if row is not None:
            out.rows.append(row)
    return out


def collect_rows(results: Iterable[RecordObjects], root: Path, table: SplitTable, strict: bool,
                 log: Callable[[str], None], notes: Counter) -> Collected:
    """Every readable record's rows in order, each with its split from ``table``; ``notes``
    gathers the records' noted facts. With ``strict`` the first unreadable record or image, or
    empty box, raises its :class:`InputError`; otherwise it is logged as a warning and left out."""
    rows: list[dict] = []
    left_out: Counter = Counter()
    skipped_records = 0
    for result in results:
        if result.error:
            if strict:
                raise InputError(result.error.split(": ", 1)[-1], path=root / result.rel,
                                 hint="run without --strict to skip unreadable records")
            log(f"warning: skipped {result.error}")
            skipped_records += 1
            continue
        if result.error_image is not None:
            if strict:
                raise InputError(result.error_image)
            log(f"warning: objects of {result.rel} left out: {result.error_image}")
        for problem in result.bad_boxes:
            if strict:
                raise InputError(problem, path=root / result.rel, hint="run without --strict to leave such objects out")
            log(f"warning: {root / result.rel}: {problem}; object left out")
        left_out.update(result.left_out)
        notes.update(result.notes)
        for row in result.rows:
            row["split"] = table.split_of(row["class"], row["source"], Path(row["record"]).stem)
            rows.append(row)
    return Collected(rows, left_out, skipped_records)


def write_object_columns(group: h5py.Group, rows: list[dict]) -> None:
    """The ``objects`` columns of docs/contracts.md ("annotations.h5") from ``rows``, and the
    ``rotation`` of their angles (NaN angles give NaN rows)."""
    n = len(rows)
    for name in STRING_COLUMNS:
        write_strings(group, name, [r[name] for r in rows])
    for name in FLOAT_COLUMNS:
        group.create_dataset(name, data=np.array([r[name] for r in rows], dtype=np.float64).reshape(n))
    for name in BOOL_COLUMNS:
        group.create_dataset(name, data=np.array([r[name] for r in rows], dtype=bool).reshape(n))
    for name, dtype in INT_COLUMNS.items():
        group.create_dataset(name, data=np.array([r[name] for r in rows], dtype=dtype).reshape(n))
    for name in ("bbox", "bbox_clipped"):
        group.create_dataset(name, data=np.array([r[name] for r in rows], dtype=np.float64).reshape(n, 4))
    az, el, th = (np.array([r[k] for r in rows], dtype=np.float64).reshape(n) for k in ANGLE_KEYS)
    rotation = viewpoint_to_rotmat(az, el, th, "camera").reshape(n, 3, 3)  # NaN angles give NaN rows
    group.create_dataset("rotation", data=rotation)


def write_cad_models(group: h5py.Group, classes: list[str], sources: Callable[[str], list[Path]],
                     load: Callable[[str], list], where: Path, strict: bool, log, notes: Counter) -> None:
    """The ``cad`` group: ``{cls}/{cad_index}`` with ``vertices``, ``faces``, ``keypoints/`` and
    the ``name`` attribute, for each class whose ``sources(cls)`` are not empty, the models
    from ``load(cls)``. A class without models is noted and logged; an unreadable one too, or
    with ``strict`` its :class:`InputError` is raised. ``where``: the CAD folder, for messages."""
    for cls in classes:
        if not sources(cls):
            notes[f"classes without CAD models ({cls} ...)"] += 1
            log(f"warning: no CAD models for class {cls} under {where}")
            continue
        try:
            models = load(cls)
        except InputError as exc:
            if strict:
                raise
            log(f"warning: skipped CAD models of {cls}: {exc.line()}")
            notes["unreadable CAD files"] += 1
            continue
        cls_group = group.create_group(cls)
        for i, model in enumerate(models, 1):
            g = cls_group.create_group(str(i))
            g.create_dataset("vertices", data=model.vertices)
            g.create_dataset("faces", data=model.faces)
            kp = g.create_group("keypoints")
            for name in sorted(model.keypoints):
                kp.create_dataset(name, data=model.keypoints[name])
            g.attrs["name"] = model.name


def _write_cad(group: h5py.Group, root: Path, classes: list[str], strict: bool, log, notes: Counter) -> None:
    from posepipe.pascal3d.cad import cad_sources, load_cad_class

    write_cad_models(group, classes, lambda cls: cad_sources(root, cls), lambda cls: load_cad_class(root, cls),
                     root / "CAD", strict, log, notes)


def write_annotations(path: Path, rows: list[dict], root: Path, strict: bool, log: Callable[[str], None],
                      notes: Counter, attrs: dict) -> None:
    """Write ``annotations.h5``: the ``objects`` columns of ``rows``, then the CAD models of their
    classes from the release ``root`` (a class without readable models is noted and logged, or
    with ``strict`` raises), then the root attributes ``attrs``."""
    with h5py.File(path, "w", track_order=True) as fh:
        write_object_columns(fh.create_group("objects"), rows)
        _write_cad(fh.create_group("cad"), root, sorted({r["class"] for r in rows}, key=CLASSES.index), strict,
                   log, notes)
        for key, value in attrs.items():
            fh.attrs[key] = value
