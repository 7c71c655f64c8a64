"""Parsing ObjectNet3D annotation records (``Annotations/<id>.mat``), MAT v5 and v7.3.

The record schema is Pascal3D+'s (``record.filename``, ``record.imgsize``, ``record.objects``
with ``class``, ``bbox``, ``truncated``, ``occluded``, ``difficult``, ``cad_index``,
``viewpoint``), read through :func:`posepipe.pascal3d.records.load_mat` and
:func:`~posepipe.pascal3d.records.parse_record` (v7.3 files through h5py); one record holds objects
of several classes. What differs is the viewpoint, read here as the toolbox reads it
(``VOCevaldetview_validation.m``, ``show_pose_annotations.m``, ``annotate_pose.m``):

Convention: angles in degrees. ``azimuth`` is the ``azimuth`` field where it is present and not
    empty, else ``azimuth_coarse`` (the annotation tool writes its angles there, from MATLAB's
    ``view``, which gives azimuths in (-180, 180]); ``elevation`` likewise. ``viewpoint_source``
    says which: ``"fine"`` (both from the fine fields), ``"coarse"`` (both from the ``_coarse``
    fields), ``"mixed"``, or ``""`` (no viewpoint).
Convention: azimuths (``azimuth`` and ``azimuth_coarse``) are normalised to [0, 360); the
    rotation they give is unchanged.
Convention: an empty or missing ``viewpoint`` means no viewpoint (``viewpoint_annotated`` False,
    angles NaN): the toolbox's evaluation ignores such objects for the pose metrics. A viewpoint
    whose ``distance`` is 0 or missing has angles but no 3D annotation (``has_viewpoint`` False,
    ``coarse`` True, as Pascal3D+'s coarse-only objects): no pose target for training.
Convention: empty fields take the annotation tool's defaults: ``theta`` 0, ``viewport`` 2000,
    ``focal`` 1, ``px`` / ``py`` the box centre; each default applied is listed in ``defaults``.
Convention: ``shapenet_synset`` and ``shapenet_models`` (``;``-joined) are the first entry of the
    object's ``shapenet`` field (synset and selected ShapeNetCore models), "" where absent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from posepipe.objectnet3d.layout import DEFAULT_VIEWPORT
from posepipe.pascal3d.records import ObjectRecord, load_mat, parse_record


@dataclass
class Objectnet3dObject:
    """One object of a record: the fields Pascal3D+'s parser reads (``base``) and the viewpoint
    as ObjectNet3D's toolbox reads it."""

    base: ObjectRecord
    viewpoint_annotated: bool = False
    has_viewpoint: bool = False
    coarse: bool = False
    viewpoint_source: str = ""
    azimuth: float = math.nan
    elevation: float = math.nan
    theta: float = math.nan
    distance: float = math.nan
    focal: float = math.nan
    viewport: float = math.nan
    px: float = math.nan
    py: float = math.nan
    azimuth_coarse: float = math.nan
    elevation_coarse: float = math.nan
    shapenet_synset: str = ""
    shapenet_models: str = ""
    defaults: list[str] = field(default_factory=list)  # fields given the tool's default
    azimuth_wrapped: bool = False  # the stored azimuth was outside [0, 360)


@dataclass
class Objectnet3dRecord:
    path: Path
    filename: str
    imgsize: tuple[int, int] | None
    objects: list[Objectnet3dObject]
    format: str


def normalise_azimuth(degrees: float) -> float:
    """``degrees`` in [0, 360) (NaN stays NaN); -0.0 and values a rounding below 360 give 0."""
    if not math.isfinite(degrees):
        return degrees
    out = degrees % 360.0
    return 0.0 if out >= 360.0 or out == 0.0 else out


def _number(value: Any) -> float:
    if value is None or isinstance(value, (str, dict, list)):
        return math.nan
    array = np.asarray(value)
    if array.size != 1 or not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
        return math.nan
    return float(array.reshape(-1)[0])


def _text(value: Any) -> str:
    return value.strip() if isinstance(value, str) else ""


def _raw_objects(variables: dict) -> list[dict]:
    """The object structs of the record in the order :func:`parse_record` indexes them."""
    record = variables.get("record")
    if isinstance(record, list) and len(record) == 1:
        record = record[0]
    objects = record.get("objects") if isinstance(record, dict) else None
    if isinstance(objects, dict):
        return [objects]
    return objects if isinstance(objects, list) else []


def _shapenet(value: Any) -> tuple[str, str]:
    if isinstance(value, list):
        value = value[0] if value and isinstance(value[0], dict) else None
    if not isinstance(value, dict):
        return "", ""
    selected = value.get("selected")
    names = [selected] if isinstance(selected, str) else [s for s in selected if isinstance(s, str)] \
        if isinstance(selected, list) else []
    return _text(value.get("synset")), ";".join(n.strip() for n in names if n.strip())


def parse_object(base: ObjectRecord, fields: dict) -> Objectnet3dObject:
    """The ObjectNet3D reading of one object struct (the conventions of the module docstring)."""
    obj = Objectnet3dObject(base=base)
    obj.shapenet_synset, obj.shapenet_models = _shapenet(fields.get("shapenet"))
    viewpoint = fields.get("viewpoint")
    if isinstance(viewpoint, list):
        viewpoint = viewpoint[0] if len(viewpoint) == 1 and isinstance(viewpoint[0], dict) else None
    if not isinstance(viewpoint, dict) or not viewpoint:
        return obj
    get = lambda name: _number(viewpoint.get(name))  # noqa: E731
    obj.azimuth_coarse, obj.elevation_coarse = get("azimuth_coarse"), get("elevation_coarse")
    sources = []
    angles = []
    for fine, coarse in (("azimuth", obj.azimuth_coarse), ("elevation", obj.elevation_coarse)):
        value = get(fine)
        if math.isfinite(value):
            sources.append("fine")
        else:
            value = coarse
            sources.append("coarse" if math.isfinite(coarse) else "")
        angles.append(value)
    if "" in sources:  # an angle in neither field: no viewpoint to read
        return obj
    obj.viewpoint_source = sources[0] if sources[0] == sources[1] else "mixed"
    obj.viewpoint_annotated = True
    raw_azimuth = angles[0]
    obj.azimuth, obj.elevation = normalise_azimuth(raw_azimuth), angles[1]
    obj.azimuth_wrapped = not (0.0 <= raw_azimuth < 360.0)
    obj.azimuth_coarse = normalise_azimuth(obj.azimuth_coarse)
    box = base.bbox
    centre = (math.nan, math.nan) if box is None else ((box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0)
    for name, default in (("theta", 0.0), ("viewport", DEFAULT_VIEWPORT), ("focal", 1.0), ("px", centre[0]),
                          ("py", centre[1])):
        value = get(name)
        if not math.isfinite(value):
            value = default
            obj.defaults.append(name)
        setattr(obj, name, value)
    obj.distance = get("distance")
    obj.has_viewpoint = math.isfinite(obj.distance) and obj.distance != 0.0 and math.isfinite(obj.theta)
    obj.coarse = not obj.has_viewpoint
    if not math.isfinite(obj.distance):
        obj.distance = 0.0
    return obj


def parse_objectnet3d_record(variables: dict, path: Path | str) -> Objectnet3dRecord:
    """An :class:`Objectnet3dRecord` from the plain variables of an annotation file (raises
    :class:`~posepipe.core.errors.InputError` naming it when it holds no record)."""
    base = parse_record(variables, path)
    raw = [o for o in _raw_objects(variables) if isinstance(o, dict)]
    objects = [parse_object(b, raw[i]) for i, b in enumerate(base.objects)]
    return Objectnet3dRecord(path=base.path, filename=base.filename, imgsize=base.imgsize, objects=objects,
                             format=base.format)


def read_objectnet3d_record(path: Path | str) -> Objectnet3dRecord:
    """Load and parse one ObjectNet3D annotation file (MAT v5 or v7.3)."""
    return parse_objectnet3d_record(load_mat(path), path)
