"""Render-for-CNN's renderer, chosen by measurement: the Embree ray caster against pyrender.

Usage: ``.venv/bin/python bench/renderers.py [--repeats N]`` (pyrender, PyOpenGL >= 3.1.5 and
Mesa's OSMesa, ``apt-get install libosmesa6``, for the second candidate; skipped when absent).

Measures, in one run, on one core (``LP_NUM_THREADS=0``: Mesa's llvmpipe draws in the calling
thread), at Render-for-CNN's output size (960 x 540):
1. images per second per core of ``posepipe.geometry.render.render_view`` (Embree, Blender
   Internal's shading, textures by UV at the hit) and of pyrender on OSMesa (OpenGL in software,
   its own metallic-roughness shading), on the same models and views: Render-for-CNN's demo
   chair (5,356 faces, textured) and second model (55,610 faces) from ``../shared/renderforcnn``
   when present, and a procedural car exported by ``posepipe.shapenet.write_shapenet_folder``;
   four views each, one point light and environment light; the mesh is prepared once per model
   (the scene build is not counted), each image read back as an RGBA array;
2. each candidate's silhouette IoU against Render-for-CNN's reference render (the reference
   test of tests/geometry/test_blender_camera.py);
3. the OBJ reader: ``posepipe.shapenet.read_obj`` against ``trimesh.load`` on an OBJ of
   327,680 textured faces written here (ShapeNet files have up to a few hundred thousand).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("LP_NUM_THREADS", "0")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np
import record

from posepipe.geometry.blender_camera import BLENDER_FROM_OBJ, RENDERFORCNN_CAMERA, camera_pose
from posepipe.geometry.render import RayScene, render_view
from posepipe.geometry.shading import Lighting, PointLight
from posepipe.shapenet import read_obj, write_shapenet_folder
from posepipe.synth.procedural_cad import procedural_model

DEMO = Path(__file__).resolve().parents[2] / "shared" / "renderforcnn" / "demo_render"
VIEWS = [(45, 20, 0, 2.0), (120, 40, 3, 2.5), (0, 10, 0, 3.0), (240, 25, 2, 2.4)]
LIGHTING = Lighting(0.5, (PointLight((6.0, -4.0, 8.0), 3.0),))


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


class PyrenderCandidate:
    """pyrender on OSMesa: the model in Blender's world frame, Render-for-CNN's intrinsics."""

    def __init__(self):
        import pyrender
        import trimesh

        self.pyrender, self.trimesh = pyrender, trimesh
        cam = RENDERFORCNN_CAMERA
        self.renderer = pyrender.OffscreenRenderer(cam.width, cam.height)
        cx, cy = cam.principal
        # OpenGL's pixel centres are at +0.5; posepipe's principal point is 0-based
        self.camera = pyrender.IntrinsicsCamera(cam.focal_pixels, cam.focal_pixels, cx + 0.5, cy + 0.5,
                                                znear=0.1, zfar=100.0)

    def scene(self, obj_path: Path):
        loaded = self.trimesh.load(str(obj_path), force="scene", process=False)
        scene = self.pyrender.Scene(ambient_light=[LIGHTING.environment] * 3, bg_color=[0, 0, 0, 0])
        world = np.eye(4)
        world[:3, :3] = BLENDER_FROM_OBJ
        for geometry in loaded.geometry.values():
            scene.add(self.pyrender.Mesh.from_trimesh(geometry, smooth=False), pose=world)
        for light in LIGHTING.points:
            pose = np.eye(4)
            pose[:3, 3] = light.position
            scene.add(self.pyrender.PointLight(intensity=light.energy * 10), pose=pose)
        node = scene.add(self.camera, pose=np.eye(4))
        return scene, node

    def render(self, prepared, view) -> np.ndarray:
        scene, node = prepared
        pose = camera_pose(*view)
        m = np.eye(4)
        m[:3, :3] = pose.world_rotation()  # OpenGL's camera looks down -Z with +Y up: Blender's
        m[:3, 3] = pose.location
        scene.set_pose(node, m)
        color, depth = self.renderer.render(scene)
        return np.dstack([color, np.where(depth > 0, 255, 0).astype(np.uint8)])


class EmbreeCandidate:
    def scene(self, obj_path: Path):
        return RayScene(read_obj(obj_path))

    def render(self, prepared, view) -> np.ndarray:
        return render_view(prepared, camera_pose(*view), LIGHTING)


def models(tmp: Path) -> list[tuple[str, Path]]:
    found = []
    if (DEMO / "sample_model" / "model.obj").exists():
        found += [("demo chair (5,356 faces, textured)", DEMO / "sample_model" / "model.obj"),
                  ("demo model 2 (55,610 faces)", DEMO / "sample_model2" / "model.obj")]
    refs = write_shapenet_folder(tmp, {"car": [procedural_model("car", 0)]})
    found.append((f"procedural car ({len(procedural_model('car', 0).faces)} faces, textured)", refs["car"][0].obj_path))
    return found


def reference_iou(candidate, prepared) -> float | None:
    ref_path = DEMO / "ref_output" / "demo_images" / "chair001" / "demo_img.png"
    if not ref_path.exists():
        return None
    ref = cv2.imread(str(ref_path), cv2.IMREAD_UNCHANGED)[..., 3] >= 128
    # the reference predates Render-for-CNN's tilt fix: its camera rolled by -theta
    mask = candidate.render(prepared, (120, 40, -3, 2.5))[..., 3] >= 128
    return float((mask & ref).sum() / (mask | ref).sum())


def big_obj(path: Path) -> int:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=7)
    v, f = sphere.vertices, sphere.faces
    lines = ["mtllib model.mtl", "o big"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += [f"vt {(x + 1) / 2:.6f} {(y + 1) / 2:.6f}" for x, y, _ in v]
    lines += ["usemtl a", "s 1"] + [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")
    (path.parent / "model.mtl").write_text("newmtl a\nKd 0.5 0.5 0.5\n")
    return len(f)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    candidates: dict[str, EmbreeCandidate | PyrenderCandidate] = {"embree (posepipe render_view)": EmbreeCandidate()}
    try:
        candidates["pyrender on OSMesa"] = PyrenderCandidate()
    except Exception as err:
        print(f"pyrender on OSMesa: not available ({type(err).__name__}: {err})")
    with tempfile.TemporaryDirectory() as tmp:
        print(f"images of {RENDERFORCNN_CAMERA.width} x {RENDERFORCNN_CAMERA.height}, one core, best of "
              f"{args.repeats}, views {VIEWS}")
        rates: dict[str, list[float]] = {name: [] for name in candidates}
        for label, path in models(Path(tmp)):
            for name, cand in candidates.items():
                prepared = cand.scene(path)
                cand.render(prepared, VIEWS[0])  # warm-up
                seconds = best_of(lambda c=cand, p=prepared: [c.render(p, v) for v in VIEWS], args.repeats)
                rate = len(VIEWS) / seconds
                rates[name].append(rate)
                print(f"{label:38s} {name:30s} {rate:7.2f} images/s/core ({seconds / len(VIEWS) * 1e3:6.1f} ms each)")
                if "chair" in label:
                    iou = reference_iou(cand, prepared)
                    print(f"{'':38s} {name:30s} reference silhouette IoU {iou:.4f}")
        for name, r in rates.items():
            print(f"mean over models, {name}: {np.mean(r):.2f} images/s/core")
        obj = Path(tmp) / "big" / "model.obj"
        obj.parent.mkdir()
        faces = big_obj(obj)
        import trimesh

        ours = best_of(lambda: read_obj(obj), args.repeats)
        theirs = best_of(lambda: trimesh.load(str(obj), force="mesh", process=False), args.repeats)
        print(f"OBJ of {faces} faces with vt: posepipe read_obj {ours:.2f} s, trimesh.load {theirs:.2f} s "
              f"({theirs / ours:.1f}x)")


if __name__ == "__main__":
    sys.exit(record.run("renderers", main))
