"""Small ShapeNetCore folders written by the tests: boxes as OBJ + MTL (+ a texture image), in the
v1 layout (``ROOT/<synset>/<id>/model.obj``, ``images/``) or the v2 one
(``ROOT/<synset>/<id>/models/model_normalized.obj``)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from posepipe.pascal3d.layout import SYNSETS


def box_obj(size=(0.6, 0.3, 0.25), texture: str | None = None) -> tuple[str, str]:
    """An OBJ (y up) and its MTL: a box of ``size`` (x, y, z) centred at 0, two materials, UVs."""
    sx, sy, sz = (s / 2 for s in size)
    corners = [(x, y, z) for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = ["mtllib model.mtl"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in corners]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    for k, (a, b, c, d) in enumerate(quads):
        lines.append(f"usemtl {'skin' if k < 3 else 'paint'}")
        lines += [f"f {a + 1}/1 {b + 1}/2 {c + 1}/3", f"f {a + 1}/1 {c + 1}/3 {d + 1}/4"]
    mtl = ["newmtl skin", "Kd 0.8 0.2 0.2", "Ks 0.5 0.5 0.5", "Ns 96"]
    if texture:
        mtl.append(f"map_Kd {texture}")
    mtl += ["", "newmtl paint", "Kd 0.2 0.3 0.8", "Ks 0.5 0.5 0.5", "Ns 96", ""]
    return "\n".join(lines) + "\n", "\n".join(mtl)


def write_model(folder: Path, version: int = 1, textured: bool = True, size=(0.6, 0.3, 0.25)) -> Path:
    """One model folder; returns its OBJ."""
    base = folder if version == 1 else folder / "models"
    base.mkdir(parents=True, exist_ok=True)
    texture = ("./images/texture0.jpg" if version == 1 else "texture0.jpg") if textured else None
    obj, mtl = box_obj(size, texture)
    (base / ("model.obj" if version == 1 else "model_normalized.obj")).write_text(obj)
    (base / ("model.mtl" if version == 1 else "model_normalized.mtl")).write_text(mtl.replace("model.mtl", ""))
    if version == 2:  # v2's OBJ names its own MTL
        path = base / "model_normalized.obj"
        path.write_text(path.read_text().replace("mtllib model.mtl", "mtllib model_normalized.mtl"))
    if texture:
        image = (np.indices((16, 16)).sum(0) % 2 * 200 + 30).astype(np.uint8)
        target = base / texture
        target.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(target), np.dstack([image, image // 2, 255 - image]))
    return base / ("model.obj" if version == 1 else "model_normalized.obj")


def write_shapenet(root: Path, models: dict[str, int], version: int = 1) -> dict[str, list[str]]:
    """``{class: count}`` boxes of slightly different sizes a class; returns ``{class: ids}``."""
    out = {}
    for cls, count in models.items():
        ids = []
        for k in range(count):
            mid = f"{k:02d}{cls[:4]}{'f' * 24}"[:32]
            write_model(Path(root) / SYNSETS[cls] / mid, version, size=(0.6 + 0.05 * k, 0.3, 0.25 + 0.02 * k))
            ids.append(mid)
        out[cls] = sorted(ids)
    return out
