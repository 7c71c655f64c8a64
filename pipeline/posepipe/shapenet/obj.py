"""Wavefront OBJ + MTL files as ShapeNetCore writes them, read into a TexturedMesh.

What is read: ``v`` (x y z; extra values such as vertex colours ignored), ``vt`` (u v; a third
value ignored), ``f`` with any of the corner forms ``v``, ``v/vt``, ``v//vn``, ``v/vt/vn``,
1-based or negative (relative to the vertices and texture coordinates read so far), n-gons
split into a fan of triangles around their first corner; ``usemtl`` (per-face material
groups), ``s`` (smoothing: ``off`` and ``0`` flat, anything else smooth), ``mtllib``. Normals
(``vn``), groups and objects are skipped (the renderer computes normals as Blender does).
From an MTL: ``newmtl``, ``Kd``, ``Ks``, ``Ns``, ``illum``, ``d`` and ``map_Kd`` (options such
as ``-s 1 1 1`` before the file name are skipped). Without ``mtllib``, an MTL of the OBJ's name
beside it is read, as Blender's importer does; a ``usemtl`` name that no MTL defines gets
Blender's default material.

Texture paths as ShapeNet writes them: relative (``./images/x.jpg``, ``../images/x.jpg``),
absolute paths from the authors' machines, Windows separators. A path is looked up relative to
the OBJ's folder first, then by its file name anywhere inside the model's folder (sorted, first
match): what Blender's image search finds there.

Every failure is one :class:`ModelError` naming the file: unreadable or malformed OBJ or MTL,
an index out of range, no faces, more faces than the limit, a texture that is missing or
cannot be decoded.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.textured_mesh import Material, TexturedMesh

DEFAULT_MAX_FACES = 1_000_000


class ModelError(InputError):
    """A model file that cannot be used (bad OBJ or MTL, missing texture, no faces, too big)."""


def _floats(lines: list[bytes], width: int, path: Path, what: str) -> np.ndarray:
    """The first ``width`` numbers after the keyword of each line, (N, width) float64."""
    if not lines:
        return np.zeros((0, width))
    joined = b" ".join(lines)
    tokens = joined.split()
    if len(tokens) == len(lines) * (width + 1):  # one shape for all: the fast path
        table = np.array(tokens, dtype=object).reshape(len(lines), width + 1)[:, 1:]
    else:
        rows = []
        for line in lines:
            parts = line.split()[1:width + 1]
            if len(parts) < width:
                raise ModelError(f"a {what} line has fewer than {width} numbers: {line[:60]!r}", path=path)
            rows.append(parts)
        table = np.array(rows, dtype=object)
    try:
        return table.astype(np.float64)
    except ValueError as err:
        raise ModelError(f"a {what} line is not numbers ({err})", path=path) from None


def _corner_indices(corners: list[bytes], path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The vertex and texture indices (as written, 0 where absent) of face corners ``a[/b[/c]]``."""
    slashes = np.fromiter((c.count(b"/") for c in corners), dtype=np.int64, count=len(corners))
    vert = np.zeros(len(corners), dtype=np.int64)
    tex = np.zeros(len(corners), dtype=np.int64)
    for k in np.unique(slashes):
        if k > 2:
            raise ModelError(f"a face corner has {k} '/' (forms: v, v/vt, v//vn, v/vt/vn)", path=path)
        where = np.flatnonzero(slashes == k)
        text = b" ".join(corners[i] for i in where).replace(b"//", b"/0/").replace(b"/", b" ")
        try:
            values = np.array(text.split(), dtype=np.int64).reshape(len(where), k + 1)
        except ValueError:
            raise ModelError("a face corner is not an index (forms: v, v/vt, v//vn, v/vt/vn)", path=path) from None
        vert[where] = values[:, 0]
        if k >= 1:
            tex[where] = values[:, 1]
    return vert, tex


def _resolve(written: np.ndarray, count_before: np.ndarray, total: int, path: Path, what: str) -> np.ndarray:
    """1-based or negative OBJ indices to 0-based ones; -1 where absent (0)."""
    out = np.where(written > 0, written - 1, count_before + written)
    out = np.where(written == 0, -1, out)
    bad = (written != 0) & ((out < 0) | (out >= total))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ModelError(f"a face refers to {what} {int(written[i])} but the file has {total} {what}s", path=path)
    return out


def _texture_file(written: str, obj_dir: Path, model_dir: Path, mtl_path: Path) -> Path:
    """Where a ``map_Kd`` file is: relative to the OBJ's folder, else by name inside the model folder."""
    name = written.replace("\\", "/")
    candidate = (obj_dir / name) if not os.path.isabs(name) else Path(name)
    try:
        inside = candidate.resolve().is_relative_to(model_dir.resolve())
    except OSError:
        inside = False
    if inside and candidate.is_file():
        return candidate
    base = name.rsplit("/", 1)[-1]
    found = sorted(p for p in model_dir.rglob(base) if p.is_file()) if base else []
    if not found:
        raise ModelError(f"texture {written!r} not found in the model folder {model_dir}", path=mtl_path)
    return found[0]


def _read_texture(path: Path, cache: dict[Path, np.ndarray]) -> np.ndarray:
    if path not in cache:
        data = np.fromfile(path, dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        if image is None:
            raise ModelError("texture image cannot be decoded", path=path)
        cache[path] = np.ascontiguousarray(image[:, :, ::-1])
    return cache[path]


def _map_file(line: bytes) -> str:
    """The file name of a ``map_Kd`` line (options ``-o u v``, ``-s ...``, ``-clamp on`` skipped)."""
    parts = line.split()[1:]
    takes = {b"-blendu": 1, b"-blendv": 1, b"-bm": 1, b"-boost": 1, b"-cc": 1, b"-clamp": 1, b"-imfchan": 1,
             b"-mm": 2, b"-o": 3, b"-s": 3, b"-t": 3, b"-texres": 1, b"-type": 1}
    i = 0
    while i < len(parts) and parts[i].lower() in takes:
        n = takes[parts[i].lower()]
        i += 1
        # -o, -s and -t take one to three numbers
        while n and i < len(parts) and parts[i].lstrip(b"-").replace(b".", b"", 1).isdigit():
            i += 1
            n -= 1
        if n == takes.get(parts[i - 1].lower(), -1):  # a one-value option such as -clamp on
            i += 1
    return b" ".join(parts[i:]).decode("utf-8", "replace")


def read_mtl(path: Path, model_dir: Path, textures: dict[Path, np.ndarray]) -> dict[str, Material]:
    """The materials of one MTL file, by name."""
    try:
        text = path.read_bytes()
    except OSError as err:
        raise ModelError(f"cannot read the material library ({err.strerror or err})", path=path) from None
    found: dict[str, Material] = {}
    current: Material | None = None

    def numbers(parts: list[bytes], n: int) -> list[float]:
        try:
            values = [float(x) for x in parts[1:n + 1]]
        except ValueError:
            values = []
        if len(values) < n:
            raise ModelError(f"bad {parts[0].decode(errors='replace')} line in material {current.name!r}"
                             if current else "bad line", path=path)
        return values

    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(b"#"):
            continue
        parts = line.split()
        key = parts[0].lower()
        if key == b"newmtl":
            name = b" ".join(parts[1:]).decode("utf-8", "replace")
            current = found[name] = Material(name)
        elif current is None:
            continue
        elif key == b"kd":
            current.kd = tuple(numbers(parts, 3))  # type: ignore[assignment]
        elif key == b"ks":
            current.ks = tuple(numbers(parts, 3))  # type: ignore[assignment]
        elif key == b"ns":
            current.ns = numbers(parts, 1)[0]
        elif key == b"d":
            current.dissolve = numbers(parts, 1)[0]
        elif key == b"illum":
            current.illum = int(numbers(parts, 1)[0])
        elif key == b"map_kd":
            written = _map_file(line)
            if written:
                file = _texture_file(written, path.parent, model_dir, path)
                current.texture = _read_texture(file, textures)
                current.texture_path = str(file)
    return found


def read_obj(path: Path | str, model_dir: Path | str | None = None,
             max_faces: int = DEFAULT_MAX_FACES) -> TexturedMesh:
    """An OBJ file and its materials as a :class:`TexturedMesh` (triangles, OBJ frame).

    ``model_dir``: the folder that holds the model and its textures (default: the OBJ's folder).
    """
    path = Path(path)
    model_dir = Path(model_dir) if model_dir is not None else path.parent
    try:
        text = path.read_bytes()
    except OSError as err:
        raise ModelError(f"cannot read the model ({err.strerror or err})", path=path) from None
    v_lines: list[bytes] = []
    vt_lines: list[bytes] = []
    face_lines: list[bytes] = []
    face_mat: list[int] = []
    face_smooth: list[bool] = []
    face_nv: list[int] = []
    face_nt: list[int] = []
    libs: list[str] = []
    mat_names: list[str] = []
    mat_index: dict[str, int] = {}
    current_mat, smooth = -1, False
    for raw in text.splitlines():
        line = raw.strip()
        head = line[:2]
        if head == b"v ":
            v_lines.append(line)
        elif head == b"f ":
            face_lines.append(line)
            face_mat.append(current_mat)
            face_smooth.append(smooth)
            face_nv.append(len(v_lines))
            face_nt.append(len(vt_lines))
        elif head == b"vt":
            vt_lines.append(line)
        elif line.startswith(b"usemtl"):
            name = line[6:].strip().decode("utf-8", "replace")
            if name not in mat_index:
                mat_index[name] = len(mat_names)
                mat_names.append(name)
            current_mat = mat_index[name]
        elif head == b"s " or line == b"s":
            smooth = line[1:].strip().lower() not in (b"off", b"0", b"")
        elif line.startswith(b"mtllib"):
            libs.append(line[6:].strip().decode("utf-8", "replace"))
        elif head == b"f\t" or head == b"v\t":
            raise ModelError("tab after a keyword is not supported; use a space", path=path)
    if not face_lines:
        raise ModelError("the model has no faces", path=path)
    vertices = _floats(v_lines, 3, path, "v")
    uv_table = _floats(vt_lines, 2, path, "vt")
    corners_per_face = []
    corners: list[bytes] = []
    for line in face_lines:
        toks = line.split()[1:]
        if len(toks) < 3:
            raise ModelError(f"a face has fewer than 3 corners: {line[:60]!r}", path=path)
        corners_per_face.append(len(toks))
        corners.extend(toks)
    counts = np.array(corners_per_face, dtype=np.int64)
    n_tri = int((counts - 2).sum())
    if n_tri > max_faces:
        raise ModelError(f"the model has {n_tri} triangles, more than the limit of {max_faces}", path=path)
    v_written, t_written = _corner_indices(corners, path)
    v_idx = _resolve(v_written, np.repeat(np.array(face_nv), counts), len(vertices), path, "vertex")
    if (v_idx < 0).any():
        raise ModelError("a face corner has no vertex index", path=path)
    t_idx = _resolve(t_written, np.repeat(np.array(face_nt), counts), len(uv_table), path, "texture coordinate")
    # fan triangulation: corners (0, k, k + 1) of each face
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    face_of_tri = np.repeat(np.arange(len(counts)), counts - 2)
    k = np.arange(n_tri) - np.repeat(np.cumsum(counts - 2) - (counts - 2), counts - 2) + 1
    first, second, third = starts[face_of_tri], starts[face_of_tri] + k, starts[face_of_tri] + k + 1
    corner_ids = np.stack([first, second, third], 1)
    faces = v_idx[corner_ids]
    tex = t_idx[corner_ids]
    uvs = np.full((n_tri, 3, 2), np.nan)
    has = tex >= 0
    uvs[has] = uv_table[tex[has]]

    materials, mat_of_name = _materials(path, model_dir, libs, mat_names)
    fm = np.array(face_mat, dtype=np.int64)[face_of_tri]
    lookup = np.array([mat_of_name[n] for n in mat_names] + [0], dtype=np.int64)  # -1 (no usemtl) -> last
    face_material = lookup[fm]
    return TexturedMesh(vertices, faces, face_material, uvs, tuple(materials),
                        np.array(face_smooth, dtype=bool)[face_of_tri], source=str(path))


def _materials(path: Path, model_dir: Path, libs: list[str], used: list[str]) -> tuple[list[Material], dict[str, int]]:
    """The materials in face order: material 0 is Blender's default (faces without ``usemtl``
    and names no MTL defines), then one per used name."""
    if not libs and path.with_suffix(".mtl").is_file():
        libs = [path.with_suffix(".mtl").name]
    textures: dict[Path, np.ndarray] = {}
    defined: dict[str, Material] = {}
    for lib in libs:
        lib_path = path.parent / lib.replace("\\", "/")
        if not lib_path.is_file():
            raise ModelError(f"material library {lib!r} not found", path=path)
        defined.update(read_mtl(lib_path, model_dir, textures))
    materials = [Material("(default)")]
    index = {}
    for name in used:
        index[name] = len(materials)
        materials.append(defined.get(name, Material(name)))
    return materials, index
