"""Symmetry-aware rotation errors: each class's symmetry about its up axis and the error that
does not count a turn of the object that leaves it looking the same.

The table is data, ``pipeline/posepipe/data/class_symmetries.csv`` (ObjectNet3D's 100 classes,
Pascal3D+'s 12 among them, each with its source); :func:`class_symmetries` reads it once.

Convention: column vectors (posepipe.geometry); in both conventions the azimuth is the
    right-most factor (camera ``... Rz(-azimuth)``, paper ``... Rz(azimuth)``), so a turn of
    the object by phi about its up axis (the CAD frame's +Z) is the right product ``R Rz(phi)``:
    the symmetry group G of a class acts on the right, and the symmetry-aware error of a
    prediction A against the truth B is ``min over S in G of angle(A^T B S)`` (the geodesic
    angle, posepipe.evaluation.metrics), in degrees.
Convention: a continuous symmetry (G = every Rz(phi)) has the closed form: the angle between
    the up axes ``A e_z`` and ``B e_z`` (the third columns), ``atan2(|a x b|, a . b)``. Every
    ``A^T B Rz(phi)`` maps e_z to ``A^T B e_z``; the rotations that map e_z to a vector v are
    exactly that family, and the least of their angles is the angle between e_z and v.
Convention: a discrete symmetry of order n (G = Rz(360 k / n), k = 0 .. n-1): the least of
    the n geodesic angles. A class without symmetry (order 1), or one the table does not list,
    keeps the plain error.
Convention: the ``spectral-norm`` evaluator divides the symmetry-aware angle by sqrt(2), as it
    does the plain one (posepipe.evaluation.metrics).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from posepipe.core.errors import InputError, check_shape
from posepipe.evaluation import metrics as M
from posepipe.geometry.so3 import rot_z, rotmat_geodesic_distance

TABLE = "class_symmetries.csv"  # in posepipe.data
TABLE_PATH = f"pipeline/posepipe/data/{TABLE}"  # the same file as the checkout names it (docs, metrics.json)

NONE = "none"
CONTINUOUS = "continuous"
DISCRETE = "discrete"
KINDS = (NONE, CONTINUOUS, DISCRETE)
SOURCES = ("peers", "pascal3d-cad", "none-stated")  # the table's header says what each one is


@dataclass(frozen=True)
class ClassSymmetry:
    """One row of the table: ``kind`` (:data:`KINDS`), ``order`` (the turns of a discrete
    symmetry; 1 for none; None for continuous), ``sources`` (:data:`SOURCES`) and ``note``."""

    cls: str
    kind: str
    order: int | None
    sources: tuple[str, ...]
    note: str = ""

    @property
    def symmetric(self) -> bool:
        return self.kind != NONE

    def describe(self) -> str:
        """``continuous about the up axis`` / ``2-fold about the up axis`` / ``none``."""
        if self.kind == CONTINUOUS:
            return "continuous about the up axis"
        if self.kind == DISCRETE:
            return f"{self.order}-fold about the up axis"
        return NONE

    def record(self) -> dict:
        """The row as ``metrics.json`` states it."""
        return {"symmetry": self.kind, "order": self.order, "source": "; ".join(self.sources), "note": self.note}


def parse_table(text: str, where: str = TABLE) -> dict[str, ClassSymmetry]:
    """The rows of a symmetry table (comment lines ``#`` skipped), checked: a known kind, an
    order that fits it, known sources, no class twice. Raises :class:`InputError` naming the row."""
    lines = [line for line in text.splitlines() if line.strip() and not line.startswith("#")]
    table: dict[str, ClassSymmetry] = {}
    for n, row in enumerate(csv.DictReader(io.StringIO("\n".join(lines))), start=1):
        cls, kind, order_text = row["class"].strip(), row["symmetry"].strip(), (row["order"] or "").strip()
        at = f"{where}: row {n} ({cls})"
        if kind not in KINDS:
            raise InputError(f"{at}: unknown symmetry {kind!r}", hint=f"one of {', '.join(KINDS)}")
        order = int(order_text) if order_text else None
        expected_order = {NONE: order == 1, CONTINUOUS: order is None, DISCRETE: order is not None and order >= 2}
        if not expected_order[kind]:
            raise InputError(f"{at}: order {order_text!r} does not fit symmetry {kind!r}",
                             hint="none: 1; continuous: empty; discrete: 2 or more")
        sources = tuple(s.strip() for s in row["source"].split(";") if s.strip())
        unknown = [s for s in sources if s not in SOURCES]
        if not sources or unknown:
            raise InputError(f"{at}: source {row['source']!r} is not one of {', '.join(SOURCES)}")
        if cls in table:
            raise InputError(f"{at}: class listed twice")
        table[cls] = ClassSymmetry(cls, kind, order, sources, (row.get("note") or "").strip())
    return table


@lru_cache(maxsize=1)
def class_symmetries() -> dict[str, ClassSymmetry]:
    """Every class of :data:`TABLE` -> its :class:`ClassSymmetry`, in the table's order."""
    return parse_table(resources.files("posepipe.data").joinpath(TABLE).read_text())


def symmetry_of(cls: str) -> ClassSymmetry:
    """The symmetry of ``cls``; a class the table does not list has none (its plain error)."""
    return class_symmetries().get(str(cls), ClassSymmetry(str(cls), NONE, 1, ("none-stated",)))


def up_axis_angle(predicted, true) -> np.ndarray:
    """The angle (radians, [0, pi]) between the up axes (third columns) of rotations (..., 3, 3):
    the geodesic error minimised over every turn about the up axis (the conventions above)."""
    a = np.asarray(predicted, dtype=np.float64)
    b = np.asarray(true, dtype=np.float64)
    check_shape("predicted", a, (3, 3))
    check_shape("true", b, (3, 3))
    up_a, up_b = a[..., :, 2], b[..., :, 2]
    return np.arctan2(np.linalg.norm(np.cross(up_a, up_b), axis=-1), np.sum(up_a * up_b, axis=-1))


def symmetric_geodesic(predicted, true, symmetry: ClassSymmetry) -> np.ndarray:
    """``min over S in G of angle(A^T B S)`` (radians) of rotations (..., 3, 3), G the group of
    ``symmetry`` (the conventions above)."""
    if symmetry.kind == CONTINUOUS:
        return up_axis_angle(predicted, true)
    b = np.asarray(true, dtype=np.float64)
    if symmetry.kind == NONE:
        return rotmat_geodesic_distance(predicted, b)
    turns = rot_z(360.0 * np.arange(int(symmetry.order or 1)) / float(symmetry.order or 1))  # (n, 3, 3)
    angles = [rotmat_geodesic_distance(predicted, b @ s) for s in turns]
    return np.min(np.stack(angles, -1), axis=-1)


def symmetric_errors_deg(predicted, true, classes: Sequence[str], error: str = M.GEODESIC) -> np.ndarray:
    """Per object (N,): the symmetry-aware error (degrees, by the evaluator ``error``) of its
    class's symmetry; the plain error for a class without one."""
    if error not in M.ERRORS:
        raise InputError(f"unknown error measure {error!r}", hint=f"one of {', '.join(M.ERRORS)}")
    predicted = np.asarray(predicted, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    labels = np.asarray([str(c) for c in classes], dtype=object)
    out = np.rad2deg(rotmat_geodesic_distance(predicted, true))
    for cls in sorted(set(labels.tolist())):
        symmetry = symmetry_of(cls)
        if symmetry.symmetric:
            rows = labels == cls
            out[rows] = np.rad2deg(symmetric_geodesic(predicted[rows], true[rows], symmetry))
    return out / math.sqrt(2.0) if error == M.SPECTRAL_NORM else out


def symmetric_classes(classes: Sequence[str]) -> list[str]:
    """The classes of ``classes`` (first-seen order) that have a symmetry."""
    seen: dict[str, None] = {}
    for c in classes:
        seen.setdefault(str(c), None)
    return [c for c in seen if symmetry_of(c).symmetric]
