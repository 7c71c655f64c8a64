"""Pascal3D+ CAD models: reading ``CAD/{cls}.mat`` (or ``CAD/{cls}/NN.off``), the shared
``meshes/*.json`` files, and writing the release's ``.mat`` layout.

Convention: CAD frame of Pascal3D+: the object's front faces -Y (azimuth 0 sees the front),
    +X is its right, +Z up, extents within about +-0.5 (units of the release, no scale).
Convention: :class:`CadModel` faces are 0-based vertex indices (int64); the ``.mat`` files
    store them 1-based (MATLAB), the ``.off`` and ``.json`` files 0-based.
Convention: a model's position in the list returned by :func:`load_cad_class` is its
    ``cad_index - 1`` (record ``cad_index`` is 1-based).

Release layout of ``CAD/{cls}.mat``: one variable named after the class, a 1 x K struct
array with ``vertices`` (V x 3), ``faces`` (F x 3, 1-based), ``pnames`` (cell of keypoint
names) and one field per keypoint name holding a 1 x 3 point, empty where the model lacks
that keypoint (the release also has ``azimuth``, ``elevation``, ``visibility``, which we do
not need and do not write). MAT v5 files are read with scipy, MAT v7.3 (HDF5) ones with h5py
(:func:`posepipe.pascal3d.records.load_mat`), to the same models.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError


@dataclass
class CadModel:
    """One CAD model. ``vertices`` (V, 3) float64; ``faces`` (F, 3) int64, 0-based;
    ``keypoints`` maps a keypoint name to its (3,) float64 point (only present keypoints).
    ``name`` says where it came from (e.g. ``"car01"``), for messages only.
    ``face_part`` (F,) int64: the part of each face (an index into
    :data:`posepipe.synth.procedural_cad.PARTS`), only for the procedural models (the synthetic
    images colour parts apart); None for models read from a release."""

    vertices: np.ndarray
    faces: np.ndarray
    keypoints: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = ""
    face_part: np.ndarray | None = None

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        self.keypoints = {str(k): np.asarray(v, dtype=np.float64).reshape(3) for k, v in self.keypoints.items()}
        if self.face_part is not None:
            self.face_part = np.ascontiguousarray(self.face_part, dtype=np.int64).reshape(-1)
            if len(self.face_part) != len(self.faces):
                raise ValueError(f"face_part has {len(self.face_part)} entries for {len(self.faces)} faces")


def _check_model(model: CadModel, path: Path, what: str) -> CadModel:
    if len(model.vertices) == 0 or len(model.faces) == 0:
        raise InputError(f"{what} has no vertices or no faces", path=path)
    if not np.all(np.isfinite(model.vertices)):
        raise InputError(f"{what} has non-finite vertices", path=path)
    if model.faces.min() < 0 or model.faces.max() >= len(model.vertices):
        raise InputError(f"{what} has faces indexing vertices outside 1..{len(model.vertices)}", path=path,
                         hint="faces in CAD/{cls}.mat are 1-based")
    return model


# --------------------------------------------------------------------------- .mat

def _names(value) -> list[str]:
    """A MATLAB cell of strings (squeezed by scipy) as a list of str."""
    if isinstance(value, str):
        return [value]
    arr = np.atleast_1d(np.asarray(value, dtype=object))
    return [str(v) for v in arr.ravel() if isinstance(v, str) and v]


def _read_mat_class(path: Path, cls: str) -> list[CadModel]:
    import scipy.io

    try:
        data = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False, mat_dtype=True)
    except NotImplementedError:  # MAT v7.3 (HDF5): read through h5py
        return _read_mat73_class(path, cls)
    except Exception as exc:  # scipy raises ValueError, MatReadError, TypeError on corrupt files
        raise InputError(f"not a readable MAT file ({type(exc).__name__}: {exc})", path=path) from None
    if cls not in data:
        found = ", ".join(k for k in data if not k.startswith("__")) or "nothing"
        raise InputError(f"has no variable {cls!r} (found {found})", path=path)
    structs = np.atleast_1d(np.asarray(data[cls], dtype=object)).ravel()
    models = []
    for i, s in enumerate(structs):
        what = f"CAD model {i + 1} of {cls}"
        fields = getattr(s, "_fieldnames", None)
        if fields is None or "vertices" not in fields or "faces" not in fields:
            raise InputError(f"{what} is not a struct with 'vertices' and 'faces'", path=path)
        names = _names(getattr(s, "pnames", [])) if "pnames" in fields else []
        points = [(name, getattr(s, name)) for name in names if name in fields]
        models.append(_cad_model(s.vertices, s.faces, points, cls, i, path))
    if not models:
        raise InputError(f"variable {cls!r} holds no CAD models", path=path)
    return models


def _cad_model(vertices, faces, points, cls: str, i: int, path: Path) -> CadModel:
    """CAD model ``i`` of class ``cls`` from a struct's ``vertices``, 1-based ``faces`` and its
    keypoints ``points`` ((name, value) pairs), validated; read the same from MAT v5 and v7.3."""
    what = f"CAD model {i + 1} of {cls}"
    try:
        vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        faces_1 = np.asarray(faces, dtype=np.float64).reshape(-1, 3)
    except (ValueError, TypeError):
        raise InputError(f"{what} has vertices or faces that are not N x 3 numbers", path=path) from None
    if not np.all(faces_1 == np.round(faces_1)):
        raise InputError(f"{what} has non-integer faces", path=path)
    keypoints = {}
    for name, value in points:
        point = np.asarray(value, dtype=np.float64).ravel()
        if point.size == 3:
            keypoints[name] = point
        elif point.size != 0:
            raise InputError(f"{what} keypoint {name!r} has {point.size} values, expected 3", path=path)
    model = CadModel(vertices, faces_1.astype(np.int64) - 1, keypoints, name=f"{cls}{i + 1:02d}")
    return _check_model(model, path, what)


def _read_mat73_class(path: Path, cls: str) -> list[CadModel]:
    """``CAD/{cls}.mat`` saved as MAT v7.3: the same struct array, read through h5py
    (:func:`posepipe.pascal3d.records.load_mat`); the same models as the v5 reader gives."""
    from posepipe.pascal3d.records import load_mat

    data = load_mat(path)
    if cls not in data:
        found = ", ".join(k for k in data if not k.startswith("__")) or "nothing"
        raise InputError(f"has no variable {cls!r} (found {found})", path=path)
    structs = data[cls] if isinstance(data[cls], list) else [data[cls]]
    models = []
    for i, s in enumerate(structs):
        what = f"CAD model {i + 1} of {cls}"
        if not isinstance(s, dict) or "vertices" not in s or "faces" not in s:
            raise InputError(f"{what} is not a struct with 'vertices' and 'faces'", path=path)
        pnames = s.get("pnames", [])
        names = [pnames] if isinstance(pnames, str) else [n for n in pnames if isinstance(n, str) and n]
        points = [(name, s[name]) for name in names if name in s and not isinstance(s[name], (str, dict, list))]
        models.append(_cad_model(s["vertices"], s["faces"], points, cls, i, path))
    if not models:
        raise InputError(f"variable {cls!r} holds no CAD models", path=path)
    return models


def read_cad_mat(path: Path | str, cls: str) -> list[CadModel]:
    """The models of one class's CAD ``.mat`` file (variable ``cls``, the release's struct array;
    MAT v5 or v7.3), in ``cad_index`` order."""
    return _read_mat_class(Path(path), cls)


# --------------------------------------------------------------------------- .off

def load_off(path: Path | str, name: str = "") -> CadModel:
    """One OFF mesh (``CAD/{cls}/NN.off``, 0-based faces, triangles) as a :class:`CadModel`
    without keypoints."""
    path = Path(path)
    try:
        text = path.read_text(errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read OFF file: {exc}", path=path) from None
    # Comments start with '#'; some OFF writers put the counts on the "OFF" line itself.
    tokens = " ".join(line.split("#", 1)[0] for line in text.splitlines()).split()
    if not tokens or not tokens[0].upper().endswith("OFF"):
        raise InputError("not an OFF file (no 'OFF' header)", path=path)
    try:
        n_vertices, n_faces = int(tokens[1]), int(tokens[2])
        numbers = np.array(tokens[4:], dtype=np.float64)
    except (IndexError, ValueError):
        raise InputError("malformed OFF file (counts or numbers unreadable)", path=path) from None
    need = 3 * n_vertices
    if numbers.size < need:
        raise InputError(f"OFF file declares {n_vertices} vertices but holds fewer", path=path)
    vertices = numbers[:need].reshape(-1, 3)
    rest = numbers[need:]
    faces = []
    pos = 0
    for _ in range(n_faces):
        if pos >= rest.size:
            raise InputError(f"OFF file declares {n_faces} faces but holds fewer", path=path)
        k = int(rest[pos])
        poly = rest[pos + 1:pos + 1 + k].astype(np.int64)
        if k < 3 or poly.size != k:
            raise InputError("malformed OFF face", path=path)
        # fan-triangulate polygons (the release's files are all triangles)
        faces.extend([poly[0], poly[j], poly[j + 1]] for j in range(1, k - 1))
        pos += 1 + k
    model = CadModel(vertices, np.array(faces, dtype=np.int64).reshape(-1, 3), {}, name=name or path.stem)
    return _check_model(model, path, "OFF mesh")


# --------------------------------------------------------------------------- .json

def load_mesh_json(path: Path | str) -> CadModel:
    """A mesh of ``../shared/pascal3d/meshes/*.json``: ``vertices`` a flat list (x y z ...),
    ``faces`` flat ``[3, a, b, c, ...]`` 0-based (the OFF layout), ``keypoints``
    ``{name: {"x":, "y":, "z":}}``."""
    path = Path(path)
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read mesh JSON: {exc}", path=path) from None
    if not isinstance(data, dict) or "vertices" not in data or "faces" not in data:
        raise InputError("mesh JSON must be an object with 'vertices' and 'faces'", path=path)
    try:
        vertices = np.asarray(data["vertices"], dtype=np.float64)
        faces = np.asarray(data["faces"], dtype=np.int64)
    except (TypeError, ValueError):
        raise InputError("mesh JSON 'vertices' or 'faces' are not flat lists of numbers", path=path) from None
    if vertices.ndim != 1 or vertices.size % 3 or faces.ndim != 1 or faces.size % 4:
        raise InputError("mesh JSON needs flat 'vertices' (3 per vertex) and 'faces' ([3, a, b, c] per face)",
                         path=path)
    faces = faces.reshape(-1, 4)
    if np.any(faces[:, 0] != 3):
        raise InputError("mesh JSON faces must be triangles ([3, a, b, c])", path=path)
    keypoints = {}
    for name, point in (data.get("keypoints") or {}).items():
        try:
            keypoints[name] = np.array([point["x"], point["y"], point["z"]], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise InputError(f"mesh JSON keypoint {name!r} must be {{'x':, 'y':, 'z':}}", path=path) from None
    model = CadModel(vertices.reshape(-1, 3), faces[:, 1:], keypoints, name=path.stem)
    return _check_model(model, path, "mesh")


# --------------------------------------------------------------------------- class loader

def _numbered(paths: list[Path], prefix: str = "") -> list[Path]:
    """Files named ``{prefix}NN.ext`` in the order of NN."""
    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)$")
    hits = [(int(m.group(1)), p) for p in paths if (m := pattern.match(p.stem))]
    return [p for _, p in sorted(hits)]


def cad_sources(root: Path | str, cls: str) -> list[Path]:
    """The files :func:`load_cad_class` would read (for cache digests)."""
    root = Path(root)
    mat = root / "CAD" / f"{cls}.mat"
    if mat.is_file():
        return [mat]
    off = _numbered(list((root / "CAD" / cls).glob("*.off"))) if (root / "CAD" / cls).is_dir() else []
    if off:
        return off
    return _numbered(list((root / "meshes").glob(f"{cls}*.json")), prefix=cls) if (root / "meshes").is_dir() else []


def load_cad_class(root: Path | str, cls: str) -> list[CadModel]:
    """The CAD models of one class, in ``cad_index`` order.

    Reads ``ROOT/CAD/{cls}.mat``; if absent, ``ROOT/CAD/{cls}/NN.off`` (no keypoints: the
    release keeps keypoints in the ``.mat``); if absent too, ``ROOT/meshes/{cls}NN.json``
    (the layout of ``../shared/pascal3d`` for the classes whose ``.mat`` is not stored).
    Raises :class:`InputError` naming the file when it is missing or malformed.
    """
    root = Path(root)
    mat = root / "CAD" / f"{cls}.mat"
    sources = cad_sources(root, cls)
    if not sources:
        raise InputError(f"no CAD models for class {cls!r}", path=mat,
                         hint=f"expected {mat} or {root / 'CAD' / cls}/NN.off")
    if sources[0].suffix == ".mat":
        return _read_mat_class(sources[0], cls)
    if sources[0].suffix == ".off":
        return [load_off(p, name=f"{cls}{p.stem}") for p in sources]
    return [load_mesh_json(p) for p in sources]


# --------------------------------------------------------------------------- writer

def cad_class_struct(cls: str, models: list[CadModel]) -> np.ndarray:
    """The 1 x K MATLAB struct array of the release for ``models`` (for :func:`scipy.io.savemat`).

    ``pnames`` is the union of the models' keypoint names in first-seen order; a model
    lacking one gets an empty field, as in the release.
    """
    if not models:
        raise InputError(f"no CAD models to write for class {cls!r}")
    pnames: list[str] = []
    for m in models:
        pnames.extend(k for k in m.keypoints if k not in pnames)
    clash = {"vertices", "faces", "pnames"} & set(pnames)
    if clash:
        raise InputError(f"keypoint names {sorted(clash)} clash with CAD struct fields")
    dtype = [("vertices", object), ("faces", object), ("pnames", object)] + [(k, object) for k in pnames]
    out = np.empty((1, len(models)), dtype=dtype)
    names = np.empty((1, len(pnames)), dtype=object)
    names[0, :] = pnames
    for i, m in enumerate(models):
        out[0, i]["vertices"] = np.asarray(m.vertices, dtype=np.float64)
        out[0, i]["faces"] = np.asarray(m.faces, dtype=np.float64) + 1.0
        out[0, i]["pnames"] = names
        for k in pnames:
            out[0, i][k] = (np.asarray(m.keypoints[k], dtype=np.float64).reshape(1, 3) if k in m.keypoints
                            else np.zeros((0, 0)))
    return out


def write_cad_class(path: Path | str, cls: str, models: list[CadModel]) -> None:
    """Write ``models`` as the release's ``CAD/{cls}.mat`` (MAT v5, deterministic bytes)."""
    from posepipe.pascal3d.matio import save_mat

    save_mat(path, {cls: cad_class_struct(cls, models)})
