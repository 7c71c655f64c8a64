"""The ObjectNet3D toolbox's detection result files: reading and writing them.

``VOCevaldetview_validation.m`` of the toolbox (yuxng/ObjectNet3D_toolbox) reads, for each class
of ``Image_sets/classes.txt``, one text file ``detections_<class>.txt`` in a result folder, with
``textscan(fid, '%s %f %f %f %f %f %f %f %f')``: one detection a line, nine fields separated by
white space::

    <image id> <x1> <y1> <x2> <y2> <score> <azimuth> <elevation> <theta>

``image id`` is the image's name without ``.JPEG`` (an id of ``Image_sets/val.txt``); the box is
the record's ``bbox`` form; the angles are the viewpoint the toolbox turns into
``rotation_matrix(azimuth, elevation, theta)`` and compares with the record's, whose degrees it
converts to radians first: the file's angles are radians.

:func:`read_toolbox_detections` reads a folder of those files (or one of them) into the
:class:`posepipe.pascal3d.detections.Detections` table (angles in degrees there);
:func:`toolbox_detection_files` makes them (``posepipe synth objectnet3d`` writes a folder of them).

Convention: boxes ``x1 y1 x2 y2`` in 1-based inclusive pixels (as the records' ``bbox``).
Convention: angles in radians in the files (any range: the toolbox only builds rotations of
    them), degrees in :class:`~posepipe.pascal3d.detections.Detections`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError
from posepipe.pascal3d.detections import Detections

FORMAT = "objectnet3d"
PREFIX = "detections_"
SUFFIX = ".txt"
FIELDS = ("image", "x1", "y1", "x2", "y2", "score", "azimuth", "elevation", "theta")


def file_name(cls: str) -> str:
    """``detections_<cls>.txt``, the toolbox's name of a class's result file."""
    return f"{PREFIX}{cls}{SUFFIX}"


def class_files(path: Path) -> dict[str, Path]:
    """``{class: file}`` of the result folder ``path`` (its ``detections_<class>.txt``), or of the
    one file ``path`` names; an :class:`InputError` when there is none."""
    path = Path(path)
    if path.is_file():
        if not (path.name.startswith(PREFIX) and path.name.endswith(SUFFIX)):
            raise InputError(f"is not a toolbox detections file (expected the name {file_name('<class>')})",
                             path=path)
        return {path.name[len(PREFIX):-len(SUFFIX)]: path}
    if not path.is_dir():
        raise InputError("detections folder not found", path=path)
    found = {p.name[len(PREFIX):-len(SUFFIX)]: p for p in sorted(path.glob(file_name("*"))) if p.is_file()}
    if not found:
        raise InputError(f"holds no {file_name('<class>')} files (the ObjectNet3D toolbox's detection results)",
                         path=path)
    return found


def read_class_file(path: Path) -> tuple[list[str], np.ndarray]:
    """The image ids and the (M, 8) numbers (box, score, radians) of one ``detections_<class>.txt``;
    blank lines are skipped; anything else than nine fields with eight finite numbers after the
    image id is an :class:`InputError` naming the line."""
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError:
        raise InputError("is not a text file", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read the detections: {exc.strerror}", path=path) from None
    images: list[str] = []
    values: list[list[float]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != len(FIELDS):
            raise InputError(f"line {number}: {len(fields)} fields, expected {len(FIELDS)} "
                             f"({' '.join(FIELDS)}; angles in radians)", path=path)
        try:
            numbers = [float(v) for v in fields[1:]]
        except ValueError:
            raise InputError(f"line {number}: a non-numeric value in {' '.join(FIELDS[1:])}", path=path) from None
        if not all(math.isfinite(v) for v in numbers):
            raise InputError(f"line {number}: a NaN or infinite value", path=path)
        x1, y1, x2, y2 = numbers[:4]
        if x2 < x1 or y2 < y1:
            raise InputError(f"line {number}: x2 < x1 or y2 < y1 ({x1:g} {y1:g} {x2:g} {y2:g})", path=path,
                             hint="boxes are x1 y1 x2 y2, 1-based inclusive pixels")
        images.append(fields[0])
        values.append(numbers)
    return images, np.asarray(values, dtype=np.float64).reshape(-1, len(FIELDS) - 1)


def read_toolbox_detections(path: Path | str, classes: Sequence[str]) -> Detections:
    """The detections of the result folder (or file) ``path`` for the known ``classes``, rows in
    class order (the order of ``classes``), then file order; ``Detections.classes`` lists the
    classes that have a file (each is evaluated, a file without lines has no detections). A file
    of a class not in ``classes`` is an :class:`InputError`."""
    files = class_files(Path(path))
    unknown = sorted(set(files) - set(classes))
    if unknown:
        raise InputError(f"{file_name(unknown[0])}: class {unknown[0]!r} is not a class of the annotations",
                         path=files[unknown[0]], hint=f"classes: {', '.join(classes)}")
    images: list[str] = []
    cls_col: list[str] = []
    parts = []
    held = [c for c in classes if c in files]
    for cls in held:
        ids, numbers = read_class_file(files[cls])
        images += ids
        cls_col += [cls] * len(ids)
        parts.append(numbers)
    v = np.concatenate(parts) if parts else np.zeros((0, 8))
    degrees = np.rad2deg(v[:, 5:8])
    return Detections(image=np.asarray(images, dtype=object), cls=np.asarray(cls_col, dtype=object),
                      bbox=v[:, :4].copy(), score=v[:, 4].copy(), classes=held, azimuth=degrees[:, 0].copy(),
                      elevation=degrees[:, 1].copy(), theta=degrees[:, 2].copy())


def toolbox_detection_files(rows: Mapping[str, Sequence[tuple]]) -> dict[str, bytes]:
    """``{detections_<class>.txt: bytes}`` for each class of ``rows`` (``{class: [(image id, x1,
    y1, x2, y2, score, azimuth, elevation, theta), ...]}``, angles in degrees, written as radians)."""
    files = {}
    for cls, items in rows.items():
        lines = []
        for image, x1, y1, x2, y2, score, az, el, th in items:
            radians = (math.radians(az), math.radians(el), math.radians(th))
            lines.append(f"{image} {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} {score:.6f} "
                         + " ".join(f"{r:.6f}" for r in radians) + "\n")
        files[file_name(cls)] = "".join(lines).encode()
    return files
