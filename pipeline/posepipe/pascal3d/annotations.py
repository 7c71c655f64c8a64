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

from array import array
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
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


BOX_COLUMNS = ("bbox", "bbox_clipped")
_TYPECODES = {np.dtype(np.int32): "i", np.dtype(np.int8): "b", np.dtype(np.int64): "q"}


class ObjectColumns:
    """Rows of objects kept column by column in compact arrays: numbers in :class:`array.array`
    (8 bytes a float, 4 an int32, 1 a flag), strings as UTF-8 bytes in one buffer with their end
    offsets, so that collecting N objects costs about the bytes of their output columns, not a
    dict of Python objects each. ``strings``, ``floats``, ``bools``, ``ints`` (name -> dtype) and
    ``boxes`` (4 floats a row) name the columns; :meth:`append` takes a row dict with them."""

    def __init__(self, strings: Sequence[str] = STRING_COLUMNS, floats: Sequence[str] = FLOAT_COLUMNS,
                 bools: Sequence[str] = BOOL_COLUMNS, ints: dict | None = None, boxes: Sequence[str] = BOX_COLUMNS):
        self._text = {n: bytearray() for n in strings}
        self._ends = {n: array("q") for n in strings}
        self._dtypes = {n: np.dtype(t) for n, t in (INT_COLUMNS if ints is None else ints).items()}
        self._numbers = {n: array("d") for n in (*floats, *boxes)}
        self._numbers.update({n: array("b") for n in bools})
        self._numbers.update({n: array(_TYPECODES[t]) for n, t in self._dtypes.items()})
        self._bools, self._boxes = tuple(bools), tuple(boxes)
        self._floats = tuple(floats)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, row: dict) -> None:
        for name, text in self._text.items():
            text += str(row[name]).encode()
            self._ends[name].append(len(text))
        for name in self._floats:
            self._numbers[name].append(float(row[name]))
        for name in self._boxes:
            self._numbers[name].extend(float(v) for v in row[name])
        for name in self._bools:
            self._numbers[name].append(1 if row[name] else 0)
        for name in self._dtypes:
            self._numbers[name].append(int(row[name]))
        self._n += 1

    def strings(self, name: str) -> list[str]:
        """Column ``name`` as a list of str (made on the call: one column at a time)."""
        text, ends = self._text[name], self._ends[name]
        starts = [0, *ends[:-1]] if len(ends) else []
        return [text[a:b].decode() for a, b in zip(starts, ends)]

    def numbers(self, name: str) -> np.ndarray:
        """Numeric column ``name`` (N,) or a box column (N, 4), in its output dtype."""
        values = np.frombuffer(self._numbers[name], dtype=self._numbers[name].typecode) if self._n else np.zeros(0)
        if name in self._boxes:
            return values.astype(np.float64).reshape(self._n, 4)
        if name in self._bools:
            return values.astype(bool).reshape(self._n)
        return values.astype(self._dtypes.get(name, np.dtype(np.float64))).reshape(self._n)

    def column(self, name: str):
        return self.strings(name) if name in self._text else self.numbers(name)

    def nbytes(self) -> int:
        """The bytes the columns hold (their buffers' used part)."""
        return (sum(len(t) for t in self._text.values()) + sum(a.itemsize * len(a) for a in self._ends.values())
                + sum(a.itemsize * len(a) for a in self._numbers.values()))


def _column(rows, name: str) -> list:
    return rows.column(name) if isinstance(rows, ObjectColumns) else [r[name] for r in rows]


@dataclass
class Collected:
    """The rows of every readable record, in record order, what was left out and the number of
    unreadable records."""

    rows: list[dict] | ObjectColumns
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


def clipped_box(bbox, width: int, height: int, index: int, out: RecordObjects) -> tuple[np.ndarray, bool] | None:
    """A record's 1-based box ``x1 y1 x2 y2`` clipped to the ``width`` x ``height`` image, and
    whether it reached outside it (counted in ``out.notes``); None, counted in ``out.left_out`` and
    described in ``out.bad_boxes``, for no box or a box empty or wholly outside the image."""
    if bbox is None:
        out.left_out["no box"] += 1
        return None
    x1, y1, x2, y2 = bbox
    clipped = np.array([max(x1, 1.0), max(y1, 1.0), min(x2, float(width)), min(y2, float(height))])
    if clipped[2] < clipped[0] or clipped[3] < clipped[1]:
        out.left_out["box empty or wholly outside the image"] += 1
        out.bad_boxes.append(f"object {index}: box x1 y1 x2 y2 = {x1:g} {y1:g} {x2:g} {y2:g} is empty "
                             f"or wholly outside the {width} x {height} image")
        return None
    outside = bool(x1 < 1 or y1 < 1 or x2 > width or y2 > height)
    if outside:
        out.notes["boxes partly outside the image (clipped in bbox_clipped)"] += 1
    return clipped, outside


def _object_row(obj, record, item: RecordItem, image_rel: str, width: int, height: int,
                out: RecordObjects) -> dict | None:
    """The row of one object of the record, or None (counted in ``out.left_out``) when it is left out."""
    if obj.cls not in CLASSES:
        out.left_out["not one of the 12 classes"] += 1
        return None
    if obj.cls != item.cls:
        out.left_out["other class than the record's folder (kept from its own)"] += 1
        return None
    box = clipped_box(obj.bbox, width, height, obj.index, out)
    if box is None:
        return None
    clipped, outside = box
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
                 log: Callable[[str], None], notes: Counter, into: ObjectColumns | None = None) -> Collected:
    """Every readable record's rows in order, each with its split from ``table``; ``notes``
    gathers the records' noted facts. With ``strict`` the first unreadable record or image, or
    empty box, raises its :class:`InputError`; otherwise it is logged as a warning and left out.
    ``into``: the rows go into those columns (kept compact) instead of a list of dicts."""
    rows: list[dict] | ObjectColumns = [] if into is None else into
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
        result.rows = []  # the record's dicts go now: only the columns stay
    return Collected(rows, left_out, skipped_records)


def write_object_columns(group: h5py.Group, rows: list[dict] | ObjectColumns) -> None:
    """The ``objects`` columns of docs/contracts.md ("annotations.h5") from ``rows`` (dicts or
    :class:`ObjectColumns`), and the ``rotation`` of their angles (NaN angles give NaN rows)."""
    n = len(rows)
    for name in STRING_COLUMNS:
        write_strings(group, name, _column(rows, name))
    for name in FLOAT_COLUMNS:
        group.create_dataset(name, data=np.array(_column(rows, name), dtype=np.float64).reshape(n))
    for name in BOOL_COLUMNS:
        group.create_dataset(name, data=np.array(_column(rows, name), dtype=bool).reshape(n))
    for name, dtype in INT_COLUMNS.items():
        group.create_dataset(name, data=np.array(_column(rows, name), dtype=dtype).reshape(n))
    for name in BOX_COLUMNS:
        group.create_dataset(name, data=np.array(_column(rows, name), dtype=np.float64).reshape(n, 4))
    az, el, th = (np.array(_column(rows, k), dtype=np.float64).reshape(n) for k in ANGLE_KEYS)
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
