"""posepipe's own small ShapeNetCore v1 folder: CAD models exported as OBJ + MTL + texture images.

``write_shapenet_folder(root, {cls: [CadModel, ...]}, seed)`` writes, for each model,
``root/<synset>/<model_id>/model.obj``, ``model.mtl`` and ``images/texture<k>.png``: the layout
and file formats of ShapeNetCore v1, so that the ShapeNet reader, its materials and textures are
exercised without the real ShapeNet.

- Frame: ShapeNet's aligned frame (front +X, +Y up), from the Pascal3D+ CAD frame by
  :data:`posepipe.geometry.blender_camera.OBJ_FROM_PASCAL3D`; centred on the box of the vertices
  and scaled to a unit box diagonal, as ShapeNetCore's models are.
- Materials: one per part of the model (``CadModel.face_part``; one for all without parts), in
  ``usemtl`` groups. Parts other than dark and glass get a ``map_Kd`` texture: the part's colour
  (seeded) under a seeded pattern (stripes, checks or blotches), ``texture_size`` pixels square,
  with per-corner ``vt`` coordinates from a box projection (two units of texture per unit of
  length, repeating); dark and glass parts are ``Kd`` colours only.
- Model ids: 32 hex digits, the MD5 of the model's OBJ, MTL and texture bytes, so a model's id
  changes exactly when its files do. Files are written atomically; the same models and seed
  write the same bytes.
"""

from __future__ import annotations

import colorsys
import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from posepipe.core.errors import InputError
from posepipe.core.files import write_bytes_atomically
from posepipe.geometry.blender_camera import OBJ_FROM_PASCAL3D
from posepipe.objectnet3d.layout import render_class_number, synset_table
from posepipe.pascal3d.cad import CadModel
from posepipe.shapenet.layout import ModelRef, check_rendered_class

UNTEXTURED_PARTS = (3, 4)  # posepipe.synth.procedural_cad's DARK and GLASS: Kd colours only
TEXELS_PER_UNIT = 2.0


def shapenet_model_id(*files: bytes) -> str:
    """A ShapeNet-like model id: the MD5 (32 hex digits) of the model's file bytes in order."""
    digest = hashlib.md5()
    for data in files:
        digest.update(len(data).to_bytes(8, "little"))
        digest.update(data)
    return digest.hexdigest()


def _aligned_vertices(model: CadModel) -> np.ndarray:
    v = np.asarray(model.vertices, dtype=np.float64) @ OBJ_FROM_PASCAL3D.T
    lo, hi = v.min(0), v.max(0)
    diagonal = float(np.linalg.norm(hi - lo))
    if not diagonal > 0:
        raise InputError(f"model {model.name or '?'} has no extent; cannot export it")
    return (v - (lo + hi) / 2.0) / diagonal


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A seeded texture (size, size, 3) uint8 RGB: a colour under a pattern."""
    hue, sat, val = rng.uniform(0, 1), rng.uniform(0.25, 0.8), rng.uniform(0.45, 0.95)
    base = np.array(colorsys.hsv_to_rgb(hue, sat, val))
    other = np.array(colorsys.hsv_to_rgb((hue + rng.uniform(-0.08, 0.08)) % 1.0, sat, val * rng.uniform(0.5, 0.8)))
    yy, xx = np.mgrid[0:size, 0:size] / size
    kind = int(rng.integers(3))
    if kind == 0:  # stripes
        freq, angle = int(rng.integers(2, 7)), rng.uniform(0, np.pi)
        weight = 0.5 + 0.5 * np.sin(2 * np.pi * freq * (xx * np.cos(angle) + yy * np.sin(angle)))
    elif kind == 1:  # checks
        n = int(rng.integers(2, 6))
        weight = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float64)
    else:  # blotches: a few periodic bumps
        weight = np.zeros_like(xx)
        for _ in range(6):
            cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.08, 0.25)
            dx = np.minimum(np.abs(xx - cx), 1 - np.abs(xx - cx))
            dy = np.minimum(np.abs(yy - cy), 1 - np.abs(yy - cy))
            weight = np.maximum(weight, np.exp(-(dx * dx + dy * dy) / (2 * r * r)))
    rgb = base[None, None] * (1 - weight[..., None]) + other[None, None] * weight[..., None]
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def _box_uvs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-corner UVs (F, 3, 2): each face projected along its normal's largest axis."""
    corners = vertices[faces]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    axis = np.argmax(np.abs(normal), axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # the two other axes
    uv = np.take_along_axis(corners, np.repeat(keep[:, None, :], 3, axis=1), axis=2)
    return uv * TEXELS_PER_UNIT


def _model_files(model: CadModel, rng: np.random.Generator, texture_size: int) -> tuple[bytes, bytes, list[bytes]]:
    v = _aligned_vertices(model)
    faces = np.asarray(model.faces, dtype=np.int64)
    parts = np.zeros(len(faces), np.int64) if model.face_part is None else np.asarray(model.face_part, np.int64)
    uvs = _box_uvs(v, faces)
    mtl = ["# posepipe ShapeNetCore-layout export", ""]
    obj = ["# posepipe ShapeNetCore-layout export", "mtllib model.mtl", "o model"]
    obj += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    textures: list[bytes] = []
    groups = []
    for part in np.unique(parts):
        name = f"material_{int(part)}"
        textured = int(part) not in UNTEXTURED_PARTS
        hue = rng.uniform(0, 1)
        kd = colorsys.hsv_to_rgb(hue, rng.uniform(0.1, 0.6), rng.uniform(0.1, 0.35) if not textured else 0.64)
        mtl += [f"newmtl {name}", "Ns 96.078431", "Ka 0.000000 0.000000 0.000000",
                "Kd {:.6f} {:.6f} {:.6f}".format(*kd), "Ks 0.500000 0.500000 0.500000", "d 1.000000", "illum 2"]
        if textured:
            image = _texture(rng, texture_size)
            ok, png = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9])
            if not ok:  # pragma: no cover - cv2 always encodes a uint8 image
                raise InputError("could not encode a texture")
            mtl.append(f"map_Kd ./images/texture{len(textures)}.png")
            textures.append(png.tobytes())
        mtl.append("")
        groups.append((name, textured, np.flatnonzero(parts == part)))
    vt_count = 0
    for name, textured, idx in groups:
        obj += [f"usemtl {name}", "s off"]
        if textured:
            obj += [f"vt {u:.6f} {w:.6f}" for u, w in uvs[idx].reshape(-1, 2)]
            corners = vt_count + 1 + np.arange(3 * len(idx)).reshape(-1, 3)
            obj += [f"f {a + 1}/{ta} {b + 1}/{tb} {c + 1}/{tc}" for (a, b, c), (ta, tb, tc) in zip(faces[idx], corners)]
            vt_count += 3 * len(idx)
        else:
            obj += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces[idx]]
    return ("\n".join(obj) + "\n").encode(), ("\n".join(mtl) + "\n").encode(), textures


def write_shapenet_folder(root: Path | str, models: Mapping[str, Sequence[CadModel]], seed: int = 0,
                          texture_size: int = 64) -> dict[str, list[ModelRef]]:
    """Write ``models`` (by class) as a ShapeNetCore v1 folder under ``root``; the written models
    by class, in the order given. Deterministic bytes for the same models, seed and size."""
    root = Path(root)
    if texture_size < 2:
        raise InputError(f"texture size must be at least 2 pixels, got {texture_size}")
    written: dict[str, list[ModelRef]] = {}
    synsets = synset_table()
    for cls, cad_models in models.items():
        check_rendered_class(cls)
        refs = []
        for index, model in enumerate(cad_models):
            rng = np.random.default_rng([int(seed), render_class_number(cls), index])
            obj, mtl, textures = _model_files(model, rng, int(texture_size))
            model_id = shapenet_model_id(obj, mtl, *textures)
            folder = root / synsets[cls] / model_id
            (folder / "images").mkdir(parents=True, exist_ok=True)
            for k, data in enumerate(textures):
                write_bytes_atomically(folder / "images" / f"texture{k}.png", data)
            write_bytes_atomically(folder / "model.mtl", mtl)
            write_bytes_atomically(folder / "model.obj", obj)
            refs.append(ModelRef(cls, synsets[cls], model_id, folder / "model.obj"))
        written[cls] = refs
    return written
