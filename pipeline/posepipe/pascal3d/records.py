"""Parsing Pascal3D+ annotation records (``Annotations/{cls}_{source}/*.mat``), MAT v5 and v7.3.

A record holds ``record`` with ``filename``, ``imgsize`` (``[width height depth]``) and
``objects``: one struct when the image has one object, a struct array otherwise. Field sets
differ between files; every field read here may be missing.

Loading: MAT v5 through ``scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False,
mat_dtype=True)`` (``mat_dtype`` so integer-valued fields come back as float64, not uint8 that
wraps when negated); MAT v7.3 (HDF5) through h5py, converted to the same plain structure.

Convention: angles in degrees as stored (azimuth, elevation, theta of the Pascal3D+ viewpoint);
    ``bbox`` x1 y1 x2 y2 1-based inclusive, as stored; ``cad_index`` 1-based (0 = none);
    ``imgsize`` is ``(width, height)``.
Convention: viewpoint. An empty or missing ``viewpoint`` means no 3D annotation (angles NaN,
    ``has_viewpoint`` False). ``distance == 0`` (or missing) means only the coarse angles were
    annotated: ``azimuth``/``elevation`` are then ``azimuth_coarse``/``elevation_coarse``,
    ``theta`` is 0, ``distance`` 0 and ``has_viewpoint`` False; ``coarse`` says so.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from posepipe.core.errors import InputError

_HINT = "re-download the release's file, or remove it"


@dataclass
class ObjectRecord:
    """One entry of ``record.objects`` (``index`` is its 0-based position there)."""

    index: int
    cls: str
    bbox: np.ndarray | None  # (4,) float64 or None when absent / malformed
    truncated: bool = False
    occluded: bool = False
    difficult: bool = False
    has_keypoints: bool = False  # an ``anchors`` struct with at least one keypoint field
    cad_index: int = 0
    has_viewpoint: bool = False
    coarse: bool = False  # only azimuth_coarse / elevation_coarse were annotated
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


@dataclass
class Record:
    path: Path
    filename: str
    imgsize: tuple[int, int] | None  # (width, height), None when absent
    objects: list[ObjectRecord] = field(default_factory=list)
    format: str = "v5"  # "v5" or "v7.3"


# --------------------------------------------------------------------------- loading to plain values

def _plain_v5(value: Any) -> Any:
    """scipy's mat_struct / object arrays to dicts / lists; numbers stay numpy."""
    from scipy.io.matlab import mat_struct

    if isinstance(value, mat_struct):
        return {name: _plain_v5(getattr(value, name)) for name in value._fieldnames}
    if isinstance(value, np.ndarray) and value.dtype == object:
        return [_plain_v5(v) for v in value.reshape(-1)]
    if isinstance(value, np.ndarray) and value.dtype.names:  # struct_as_record leftovers
        return [{n: _plain_v5(v[n]) for n in value.dtype.names} for v in value.reshape(-1)]
    return value


def _h5_attr(obj, name: str) -> str:
    value = obj.attrs.get(name)
    if value is None:
        return ""
    return value.decode() if isinstance(value, bytes) else str(value)


def _plain_h5(obj, root) -> Any:
    """A MATLAB v7.3 value (h5py group / dataset) to the structure :func:`_plain_v5` returns."""
    import h5py

    if isinstance(obj, h5py.Group):
        names = list(obj.keys())
        fields = {n: obj[n] for n in names}
        # a struct array stores each field as an array of references, one per element
        ref_fields = [n for n, v in fields.items() if isinstance(v, h5py.Dataset) and v.dtype == h5py.ref_dtype]
        if ref_fields and len(ref_fields) == len(fields):
            count = fields[ref_fields[0]].size
            if count != 1 or _h5_attr(obj, "MATLAB_class") == "struct":
                elements = []
                for i in range(count):
                    elements.append({n: _plain_h5(root[fields[n][()].reshape(-1, order="F")[i]], root)
                                     for n in names})
                return elements[0] if count == 1 else elements
        return {n: _plain_h5(v, root) for n, v in fields.items()}
    cls = _h5_attr(obj, "MATLAB_class")
    if obj.attrs.get("MATLAB_empty", 0):
        return "" if cls == "char" else np.zeros(0)
    data = obj[()]
    if obj.dtype == h5py.ref_dtype:  # a cell array; one element is that element, as scipy's squeeze_me
        items = [_plain_h5(root[ref], root) for ref in data.reshape(-1, order="F")]
        return items[0] if len(items) == 1 else items
    if cls == "char":
        return "".join(chr(c) for c in np.asarray(data).T.reshape(-1))
    array = np.asarray(data).T  # MATLAB is column-major: h5py sees the transpose
    if cls == "logical":
        array = array.astype(bool)
    else:
        array = array.astype(np.float64)
    array = np.squeeze(array)
    return array.item() if array.ndim == 0 else array


def load_mat(path: Path | str) -> dict:
    """The variables of a MAT file as plain values (dicts, lists, numpy arrays, str, float).

    MAT v5 via scipy (options in the module docstring); v7.3 via h5py. Raises
    :class:`InputError` naming the file when it is neither.
    """
    import scipy.io

    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise InputError("annotation file not found", path=path) from None
    if size == 0:
        raise InputError("annotation file is empty (0 bytes)", path=path, hint=_HINT)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # damaged files are reported as one InputError line below
            raw = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False, mat_dtype=True)
        return {k: _plain_v5(v) for k, v in raw.items() if not k.startswith("__")} | {"__format__": "v5"}
    except NotImplementedError:  # "Please use HDF reader for matlab v7.3 files"
        pass
    except Exception as exc:  # scipy raises ValueError, TypeError, OSError... for damaged files
        if not _is_hdf5(path):
            raise InputError(f"not a readable MAT file: {_short(exc)}", path=path, hint=_HINT) from None
    return _load_v73(path)


def _is_hdf5(path: Path) -> bool:
    with open(path, "rb") as fh:
        head = fh.read(1024)
    return b"\x89HDF\r\n\x1a\n" in head


def _load_v73(path: Path) -> dict:
    import h5py

    try:
        with h5py.File(path, "r") as fh:
            out = {k: _plain_h5(fh[k], fh) for k in fh.keys() if not k.startswith("#")}
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise InputError(f"not a readable MAT v7.3 file: {_short(exc)}", path=path, hint=_HINT) from None
    out["__format__"] = "v7.3"
    return out


def _short(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:200] if text else type(exc).__name__


# --------------------------------------------------------------------------- record fields

def _number(value: Any, default: float = math.nan) -> float:
    """A scalar field as float; empty / non-numeric / missing values give ``default``."""
    if value is None or isinstance(value, (str, dict, list)):
        return default
    array = np.asarray(value)
    if array.size != 1 or not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
        return default
    return float(array.reshape(-1)[0])


def _flag(value: Any) -> bool:
    number = _number(value, 0.0)
    return bool(number) if np.isfinite(number) else False


def _text(value: Any) -> str:
    if isinstance(value, str):
        return value.strip()
    if isinstance(value, bytes):
        return value.decode(errors="replace").strip()
    return ""


def _bbox(value: Any) -> np.ndarray | None:
    if value is None or isinstance(value, (str, dict, list)):
        return None
    box = np.asarray(value, dtype=np.float64).reshape(-1)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        return None
    return box


def _has_keypoints(anchors: Any) -> bool:
    """Whether ``anchors`` is a struct with at least one keypoint field (visible or not): an
    object annotated with keypoints; ``anchors = []`` is an object without them."""
    if isinstance(anchors, list):  # a 1x1 struct array in some writers
        anchors = anchors[0] if len(anchors) == 1 else None
    return isinstance(anchors, dict) and len(anchors) > 0


def _parse_object(index: int, fields: dict) -> ObjectRecord:
    obj = ObjectRecord(index=index, cls=_text(fields.get("class")), bbox=_bbox(fields.get("bbox")),
                       truncated=_flag(fields.get("truncated")), occluded=_flag(fields.get("occluded")),
                       difficult=_flag(fields.get("difficult")), has_keypoints=_has_keypoints(fields.get("anchors")))
    cad = _number(fields.get("cad_index"), 0.0)
    obj.cad_index = int(cad) if np.isfinite(cad) and cad >= 1 else 0
    viewpoint = fields.get("viewpoint")
    if isinstance(viewpoint, list):  # a 1x1 struct array in some writers
        viewpoint = viewpoint[0] if len(viewpoint) == 1 and isinstance(viewpoint[0], dict) else None
    if not isinstance(viewpoint, dict) or not viewpoint:
        return obj
    get = lambda name: _number(viewpoint.get(name))  # noqa: E731
    obj.azimuth_coarse, obj.elevation_coarse = get("azimuth_coarse"), get("elevation_coarse")
    obj.focal, obj.viewport, obj.px, obj.py = get("focal"), get("viewport"), get("px"), get("py")
    distance = get("distance")
    fine = [get("azimuth"), get("elevation"), get("theta")]
    if np.isfinite(distance) and distance != 0 and all(np.isfinite(fine)):
        obj.azimuth, obj.elevation, obj.theta = fine
        obj.distance = distance
        obj.has_viewpoint = True
    elif np.isfinite(obj.azimuth_coarse) and np.isfinite(obj.elevation_coarse):
        obj.azimuth, obj.elevation, obj.theta, obj.distance = obj.azimuth_coarse, obj.elevation_coarse, 0.0, 0.0
        obj.coarse = True
    return obj


def parse_record(variables: dict, path: Path | str) -> Record:
    """A :class:`Record` from the plain variables of an annotation file."""
    path = Path(path)
    record = variables.get("record")
    if isinstance(record, list) and len(record) == 1:
        record = record[0]
    if not isinstance(record, dict):
        raise InputError("no 'record' struct in the annotation file", path=path, hint=_HINT)
    imgsize = record.get("imgsize")
    size = None
    if imgsize is not None and not isinstance(imgsize, (str, dict, list)):
        values = np.asarray(imgsize, dtype=np.float64).reshape(-1)
        if values.size >= 2 and np.all(np.isfinite(values[:2])) and np.all(values[:2] > 0):
            size = (int(values[0]), int(values[1]))
    objects = record.get("objects")
    if isinstance(objects, dict):  # squeeze_me turns a single-object array into the struct itself
        objects = [objects]
    elif objects is None or isinstance(objects, (str, np.ndarray)):
        objects = []  # missing or empty: no objects
    parsed = [_parse_object(i, o) for i, o in enumerate(objects) if isinstance(o, dict)]
    return Record(path=path, filename=_text(record.get("filename")), imgsize=size, objects=parsed,
                  format=str(variables.get("__format__", "v5")))


def read_record(path: Path | str) -> Record:
    """Load and parse one annotation file (MAT v5 or v7.3). Raises :class:`InputError` naming it."""
    return parse_record(load_mat(path), path)
