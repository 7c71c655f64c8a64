"""The models a ``synth renderforcnn`` run renders, class by class.

Four sources (:data:`SOURCES`):

- ``shapenet``: a ShapeNetCore folder, v1 or v2 (:func:`posepipe.shapenet.find_models`), the
  synsets of Render-for-CNN's 12 classes;
- ``builtin``: posepipe's own ShapeNetCore-layout folder of its procedural models, OBJ + MTL +
  textures (:func:`write_builtin_folder`, :func:`posepipe.shapenet.write_shapenet_folder`): the
  default, so that the ShapeNet reader, materials and textures run on every run;
- ``procedural``: the procedural models themselves, untextured, a random colour a part and image;
- ``cad``: the Pascal3D+ CAD models of ``--cad-root``, a random colour a model and image.

Every source gives a :class:`~posepipe.geometry.textured_mesh.TexturedMesh` in ShapeNet's aligned
OBJ frame, which Render-for-CNN's camera (:mod:`posepipe.geometry.blender_camera`) places as its
Blender import does. The procedural and CAD models come from the Pascal3D+ CAD frame by
``OBJ_FROM_PASCAL3D``, centred and scaled to a unit box diagonal as ShapeNetCore's models (and
posepipe's export of them) are.

Convention: model ids: ShapeNet's folder names (posepipe's own folder: the MD5 of a model's
    files); the untextured procedural and CAD models' the MD5 of their vertex (float64) and face
    (int64) bytes in the Pascal3D+ CAD frame.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.blender_camera import OBJ_FROM_PASCAL3D
from posepipe.geometry.textured_mesh import Material, TexturedMesh
from posepipe.objectnet3d.layout import render_class_number, synset_table
from posepipe.pascal3d.cad import CadModel
from posepipe.shapenet import ModelError, find_models, load_model, write_shapenet_folder
from posepipe.shapenet import ModelRef as ShapeNetRef
from posepipe.synth.objectnet3d import drawn_as
from posepipe.synth.procedural_cad import PARTS, procedural_model
from posepipe.synth.scene import class_models, part_palette

SOURCES = ("shapenet", "builtin", "procedural", "cad")
BUILTIN_TEXTURE_SEED = 0     # the built-in models' textures, the same for every dataset seed (as their shapes)
BUILTIN_TEXTURE_SIZE = 64

__all__ = ["SOURCES", "ModelError", "ModelRef", "builtin_models", "cad_refs", "find_shapenet_models", "load_mesh",
           "model_md5", "obj_frame", "paint", "procedural_refs", "select", "write_builtin_folder"]


@dataclass(frozen=True)
class ModelRef:
    """One model to render: its class, id (the ``md5`` of Render-for-CNN's names), source kind
    (``shapenet`` for any OBJ folder, ``procedural``, ``cad``), the OBJ file (``shapenet``) or the
    CAD root (``cad``), and its 0-based index among the CAD / procedural models of its class."""

    cls: str
    model_id: str
    kind: str
    path: str = ""
    index: int = -1

    @property
    def synset(self) -> str:
        return synset_table()[self.cls]


def model_md5(model: CadModel) -> str:
    """MD5 of the model's vertex (float64) and face (int64) bytes."""
    h = hashlib.md5()
    h.update(np.ascontiguousarray(model.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(model.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def obj_frame(points: np.ndarray) -> np.ndarray:
    """Pascal3D+ CAD-frame points in ShapeNet's aligned OBJ frame, centred on their box and scaled
    to a unit box diagonal."""
    v = np.asarray(points, dtype=np.float64) @ OBJ_FROM_PASCAL3D.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    return (v - (lo + hi) / 2.0) / float(np.linalg.norm(hi - lo))


# --------------------------------------------------------------------------- finding models

def _ref(shapenet: ShapeNetRef) -> ModelRef:
    return ModelRef(shapenet.cls, shapenet.model_id, "shapenet", str(shapenet.obj_path))


def find_shapenet_models(root: Path, classes: list[str]) -> dict[str, list[ModelRef]]:
    """The models of ``classes`` under a ShapeNetCore root (:func:`posepipe.shapenet.find_models`),
    sorted by model id; a folder that is not ShapeNet is one line naming it."""
    return {cls: [_ref(r) for r in refs] for cls, refs in find_models(root, classes).items()}


def builtin_models(cls: str, count: int, heldout: list[int]) -> list[tuple[int, CadModel]]:
    """The procedural models ``0..count-1`` of ``cls`` but the 1-based ``heldout`` ones."""
    return [(i, procedural_model(drawn_as(cls), i)) for i in range(count) if i + 1 not in set(heldout)]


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
    chosen = np.random.default_rng([int(seed), render_class_number(cls), 7]).choice(len(models), size=count,
                                                                                    replace=False)
    return [models[i] for i in sorted(chosen.tolist())]


def write_builtin_folder(root: Path, classes: list[str], count: int, heldout: list[int]) -> dict[str, list[str]]:
    """Write the procedural models ``0..count-1`` of ``classes`` but the held-out ones as a
    ShapeNetCore v1 folder (:func:`posepipe.shapenet.write_shapenet_folder`: OBJ + MTL + PNG
    textures, ShapeNet's aligned frame); returns ``{class: [model ids]}`` in model order."""
    models = {cls: [m for _, m in builtin_models(cls, count, heldout)] for cls in classes}
    written = write_shapenet_folder(root, models, seed=BUILTIN_TEXTURE_SEED, texture_size=BUILTIN_TEXTURE_SIZE)
    return {cls: [r.model_id for r in refs] for cls, refs in written.items()}


# --------------------------------------------------------------------------- loading

def load_mesh(ref: ModelRef, max_faces: int) -> TexturedMesh:
    """The mesh of a model (OBJ frame). Raises :class:`~posepipe.shapenet.ModelError` naming the
    file for a model that cannot be rendered."""
    if ref.kind == "shapenet":
        return load_model(ShapeNetRef(ref.cls, ref.synset, ref.model_id, Path(ref.path)), max_faces=max_faces)
    if ref.kind not in ("procedural", "cad"):
        raise InputError(f"unknown model source {ref.kind!r}")
    model = procedural_model(drawn_as(ref.cls), ref.index) if ref.kind == "procedural" else \
        class_models(ref.path, ref.cls, 0)[ref.index][0]
    parts = model.face_part if ref.kind == "procedural" and model.face_part is not None else \
        np.zeros(len(model.faces), dtype=np.int64)
    return TexturedMesh(obj_frame(model.vertices), model.faces, parts, np.full((len(model.faces), 3, 2), np.nan),
                        tuple(Material(name) for name in PARTS))


def paint(ref: ModelRef, mesh: TexturedMesh, rng: np.random.Generator) -> TexturedMesh:
    """The mesh of one image: the procedural models' parts and a CAD model get random ``Kd``
    colours (a palette of :func:`posepipe.synth.scene.part_palette` an image, as the procedural
    models always had); OBJ models keep their own materials."""
    if ref.kind == "shapenet":
        return mesh
    palette = part_palette(rng)
    materials = tuple(Material(name, kd=(float(r), float(g), float(b)), ks=(0.5, 0.5, 0.5), ns=96.078431, illum=2)
                      for name, (r, g, b) in zip(PARTS, palette))
    return TexturedMesh(mesh.vertices, mesh.faces, mesh.face_material, mesh.uvs, materials)
