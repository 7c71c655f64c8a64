"""The models a ``synth renderforcnn`` run renders, class by class.

Four sources (:data:`SOURCES`):

- ``shapenet``: a ShapeNetCore folder, v1 (``ROOT/<synset>/<model_id>/model.obj`` + ``model.mtl``
  + ``images/``) or v2 (``ROOT/<synset>/<model_id>/models/model_normalized.obj`` + ``.mtl``,
  textures beside it), the synsets of Render-for-CNN's 12 classes;
- ``builtin``: posepipe's own ShapeNetCore-layout folder, its procedural models exported as OBJ +
  MTL (:func:`write_builtin_folder`): the default, so that the ShapeNet reader runs on every run;
- ``procedural``: the procedural models themselves, untextured, a random colour a part and image;
- ``cad``: the Pascal3D+ CAD models of ``--cad-root``, a random colour a model and image.

Every source gives meshes in the ShapeNet OBJ frame (y up), which the renderer places as
Render-for-CNN's Blender import does; the Pascal3D+ CAD frame (front toward -Y, z up) maps to it
by :func:`obj_frame` so that the Pascal3D+ angles of a CAD model are Render-for-CNN's angles.

Convention: OBJ frame from the Pascal3D+ CAD frame ``(x, y, z) -> (-y, z, -x)``: Blender imports an
    OBJ with ``(x, y, z) -> (x, -z, y)``, and Render-for-CNN's camera at azimuth 0 sits on
    Blender's +x axis where the Pascal3D+ camera sits on the CAD frame's -y axis.
Convention: model ids: ShapeNet's folder names; the built-in and CAD models' the MD5 of their
    vertex (float64) and face (int64) bytes in the Pascal3D+ CAD frame (as before).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from posepipe.core.errors import InputError
from posepipe.pascal3d.cad import CadModel
from posepipe.pascal3d.layout import CLASS_OF_SYNSET, CLASSES, SYNSETS
from posepipe.synth.procedural_cad import procedural_model
from posepipe.synth.scene import class_models, face_colors, part_palette

SOURCES = ("shapenet", "builtin", "procedural", "cad")
V1_OBJ = "model.obj"
V2_OBJ = "models/model_normalized.obj"


class ModelError(InputError):
    """A model that cannot be rendered (bad OBJ, missing texture, no faces, too many faces)."""


@dataclass(frozen=True)
class ModelRef:
    """One model to render: its class, id (the ``md5`` of Render-for-CNN's names), source kind,
    the OBJ file (``shapenet`` / ``builtin``) or CAD root (``cad``), and its 0-based index among
    the CAD / procedural models of its class (-1 for ShapeNet)."""

    cls: str
    model_id: str
    kind: str
    path: str = ""
    index: int = -1

    @property
    def synset(self) -> str:
        return SYNSETS[self.cls]


@dataclass(frozen=True)
class Mesh:
    """A mesh to render in the OBJ frame: vertices (V, 3) float64, faces (F, 3) int64, each face's
    RGB in [0, 1] (the renderer's materials until the textured renderer takes the OBJ's own)."""

    vertices: np.ndarray
    faces: np.ndarray
    face_color: np.ndarray


def model_md5(model: CadModel) -> str:
    """MD5 of the model's vertex (float64) and face (int64) bytes."""
    h = hashlib.md5()
    h.update(np.ascontiguousarray(model.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(model.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def obj_frame(points: np.ndarray) -> np.ndarray:
    """Pascal3D+ CAD-frame points to the OBJ frame (see the module's conventions)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([-p[:, 1], p[:, 2], -p[:, 0]], axis=1)


# --------------------------------------------------------------------------- finding models

def shapenet_obj(folder: Path) -> Path | None:
    """The OBJ of a ShapeNet model folder (v1, else v2), or None."""
    for rel in (V1_OBJ, V2_OBJ):
        if (folder / rel).is_file():
            return folder / rel
    return None


def find_shapenet_models(root: Path, classes: list[str]) -> dict[str, list[ModelRef]]:
    """The models of ``classes`` under a ShapeNetCore root, sorted by model id. A root with no
    synset folder of Render-for-CNN's 12 classes is refused in one line naming it; model folders
    without an OBJ are kept (loading them fails and reports them one by one)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("ShapeNet folder not found", path=root, hint="--shapenet takes a ShapeNetCore v1 or v2 root")
    if not any((root / s).is_dir() for s in CLASS_OF_SYNSET):
        raise InputError("not a ShapeNetCore folder: no synset folder of the 12 classes (e.g. 02958343 for car)",
                         path=root, hint="--shapenet takes the folder that holds the synset folders")
    out: dict[str, list[ModelRef]] = {}
    for cls in classes:
        folder = root / SYNSETS[cls]
        ids = sorted(p.name for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
        out[cls] = [ModelRef(cls, mid, "shapenet", str(shapenet_obj(folder / mid) or folder / mid / V1_OBJ))
                    for mid in ids]
    return out


def builtin_models(cls: str, count: int, heldout: list[int]) -> list[tuple[int, CadModel]]:
    """The procedural models ``0..count-1`` of ``cls`` but the 1-based ``heldout`` ones."""
    return [(i, procedural_model(cls, i)) for i in range(count) if i + 1 not in set(heldout)]


def procedural_refs(cls: str, count: int, heldout: list[int]) -> list[ModelRef]:
    return [ModelRef(cls, model_md5(m), "procedural", "", i) for i, m in builtin_models(cls, count, heldout)]


def cad_refs(cad_root: str, cls: str, heldout: list[int]) -> list[ModelRef]:
    models = class_models(cad_root, cls, 0)
    return [ModelRef(cls, model_md5(m), "cad", cad_root, i) for i, (m, _) in enumerate(models)
            if i + 1 not in set(heldout)]


def select(models: list[ModelRef], count: int, seed: int) -> list[ModelRef]:
    """A seeded sample of ``count`` models of one class (all when ``count`` is 0 or more than
    there are), in model-id order."""
    if count <= 0 or count >= len(models):
        return list(models)
    cls = models[0].cls
    chosen = np.random.default_rng([int(seed), CLASSES.index(cls), 7]).choice(len(models), size=count, replace=False)
    return [models[i] for i in sorted(chosen.tolist())]


# --------------------------------------------------------------------------- posepipe's own folder

def _mtl(parts: np.ndarray) -> str:
    lines = []
    for part in sorted(set(parts.tolist())):
        lines += [f"newmtl part{part}", "Kd 0.700000 0.700000 0.700000", "Ks 0.500000 0.500000 0.500000",
                  "Ns 96.078431", "illum 2", ""]
    return "\n".join(lines)


def _obj(vertices: np.ndarray, faces: np.ndarray, parts: np.ndarray) -> str:
    lines = ["mtllib model.mtl"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    for part in sorted(set(parts.tolist())):
        lines.append(f"usemtl part{part}")
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces[parts == part]]
    return "\n".join(lines) + "\n"


def write_builtin_folder(root: Path, classes: list[str], count: int, heldout: list[int]) -> dict[str, list[str]]:
    """Write the procedural models ``0..count-1`` of ``classes`` but the held-out ones as a
    ShapeNetCore v1 folder (``ROOT/<synset>/<md5>/model.obj`` + ``model.mtl``, the OBJ frame);
    returns ``{class: [model ids]}``."""
    out = {}
    for cls in classes:
        ids = []
        for _, model in builtin_models(cls, count, heldout):
            mid = model_md5(model)
            folder = Path(root) / SYNSETS[cls] / mid
            folder.mkdir(parents=True, exist_ok=True)
            parts = model.face_part if model.face_part is not None else np.zeros(len(model.faces), np.int64)
            (folder / "model.obj").write_text(_obj(obj_frame(model.vertices), model.faces, parts))
            (folder / "model.mtl").write_text(_mtl(parts))
            ids.append(mid)
        out[cls] = ids
    return out


# --------------------------------------------------------------------------- loading

def _geometry_color(geometry) -> np.ndarray:
    material = getattr(geometry.visual, "material", None)
    kd = np.asarray(getattr(material, "main_color", [178, 178, 178, 255])[:3], dtype=np.float64) / 255.0
    image = getattr(material, "image", None)
    if image is not None:
        kd = kd * np.asarray(image.convert("RGB"), dtype=np.float64).reshape(-1, 3).mean(axis=0) / 255.0
    return kd


def _check_textures(obj: Path) -> None:
    """Every ``map_Kd`` of the OBJ's MTL files must be a readable image (trimesh would go on
    without it)."""
    from posepipe.io.images import read_image_rgb

    for line in obj.read_text(errors="replace").splitlines():
        if not line.startswith("mtllib "):
            continue
        mtl = obj.parent / line.split(None, 1)[1].strip()
        if not mtl.is_file():
            raise ModelError("material library not found", path=mtl)
        for entry in mtl.read_text(errors="replace").splitlines():
            words = entry.split()
            if words and words[0] == "map_Kd" and len(words) > 1:
                texture = mtl.parent / words[-1]
                try:
                    read_image_rgb(texture)
                except InputError as exc:
                    raise ModelError(f"unreadable texture: {exc.message}", path=texture) from None


@lru_cache(maxsize=2)
def _load_obj(path: str, max_faces: int) -> Mesh:
    import trimesh

    file = Path(path)
    if not file.is_file():
        raise ModelError("model has no OBJ file (model.obj or models/model_normalized.obj)", path=file.parent)
    _check_textures(file)
    try:
        loaded = trimesh.load(file, process=False)
    except Exception as exc:
        raise ModelError(f"cannot read the OBJ: {exc.__class__.__name__}: {exc}", path=file) from None
    geometries = list(loaded.geometry.values()) if hasattr(loaded, "geometry") else [loaded]
    geometries = [g for g in geometries if len(getattr(g, "faces", ()))]
    if not geometries:
        raise ModelError("the OBJ has no faces", path=file)
    vertices, faces, colors, base = [], [], [], 0
    g: Any
    for g in geometries:
        vertices.append(np.asarray(g.vertices, dtype=np.float64))
        faces.append(np.asarray(g.faces, dtype=np.int64) + base)
        colors.append(np.tile(_geometry_color(g), (len(g.faces), 1)))
        base += len(g.vertices)
    count = sum(len(f) for f in faces)
    if count > max_faces:
        raise ModelError(f"the OBJ has {count} faces, more than max_faces = {max_faces}", path=file)
    return Mesh(np.concatenate(vertices), np.concatenate(faces), np.concatenate(colors))


def load_mesh(ref: ModelRef, max_faces: int) -> Mesh:
    """The mesh of a model (OBJ frame). Raises :class:`ModelError` naming the file for a model
    that cannot be rendered."""
    if ref.kind in ("shapenet", "builtin"):
        return _load_obj(ref.path, max_faces)
    model = procedural_model(ref.cls, ref.index) if ref.kind == "procedural" else \
        class_models(ref.path, ref.cls, 0)[ref.index][0]
    return Mesh(obj_frame(model.vertices), model.faces, np.full((len(model.faces), 3), 0.7))


def paint(ref: ModelRef, mesh: Mesh, rng: np.random.Generator) -> Mesh:
    """The mesh of one image: the procedural models' parts and a CAD model get random colours
    (one a part and image, as the procedural models always had); OBJ models keep their own."""
    if ref.kind == "procedural":
        parts = procedural_model(ref.cls, ref.index).face_part
        assert parts is not None
        return Mesh(mesh.vertices, mesh.faces, face_colors(parts, part_palette(rng), rng))
    if ref.kind == "cad":
        zeros = np.zeros(len(mesh.faces), dtype=np.int64)
        return Mesh(mesh.vertices, mesh.faces, face_colors(zeros, part_palette(rng), rng))
    return mesh
