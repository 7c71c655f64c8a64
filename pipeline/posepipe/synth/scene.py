"""Pieces of the synthetic images shared by ``synth pascal3d`` and ``synth renderforcnn``:
the pose prior, the CAD models of a run, object colours, cluttered backgrounds, rendering
one object with the official camera, and the camera "look" of the final image.

Convention: Pascal3D+ viewpoints in degrees (azimuth, elevation, theta); the official
    camera of :mod:`posepipe.geometry.camera` (``X_cam = R X + (0, 0, distance)``, R the camera
    rotation (posepipe.geometry), ``u = focal * viewport * x / z + px``, 1-based pixels).
Convention: images are float RGB in [0, 1] until :func:`finish_image` makes uint8.
Deterministic: every function takes a :class:`numpy.random.Generator` made by the caller
from the manifest seed and the item index; nothing reads global random state.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.camera import Viewpoint
from posepipe.geometry.render import RenderResult, SceneObject, render
from posepipe.pascal3d.cad import CadModel, load_cad_class
from posepipe.synth.procedural_cad import BODY, DARK, FRONT, GLASS, PARTS, REAR, TRIM, procedural_model

PRIOR_FILE = "pose_prior.json"


# --------------------------------------------------------------------------- poses

@lru_cache(maxsize=1)
def pose_prior() -> dict:
    """The per-class pose prior shipped in ``pipeline/posepipe/data/pose_prior.json`` (see
    ``bench/pose_prior.py`` for how it was derived from the real labels)."""
    return json.loads(resources.files("posepipe.data").joinpath(PRIOR_FILE).read_text())


def sample_pose(rng: np.random.Generator, cls: str) -> tuple[float, float, float]:
    """(azimuth, elevation, theta) in degrees from the class prior.

    Convention: azimuth in [0, 360) from the 24-bin mixture (a bin by weight, uniform inside);
    elevation normal(mean, std) clipped to the class's [1st, 99th] percentile range; theta
    normal(0, theta_std) clipped to +-theta_max.
    """
    p = pose_prior()["classes"][cls]
    weights = np.asarray(p["azimuth_hist"], dtype=np.float64)
    width = 360.0 / len(weights)
    k = rng.choice(len(weights), p=weights / weights.sum())
    azimuth = float((k + rng.uniform()) * width) % 360.0
    elevation = float(np.clip(rng.normal(p["elevation_mean"], p["elevation_std"]),
                              p["elevation_min"], p["elevation_max"]))
    theta = float(np.clip(rng.normal(0.0, p["theta_std"]), -p["theta_max"], p["theta_max"]))
    return azimuth, elevation, theta


# --------------------------------------------------------------------------- models

@lru_cache(maxsize=64)
def class_models(cad_root: str, cls: str, count: int) -> tuple[tuple[CadModel, np.ndarray], ...]:
    """The run's models of ``cls`` as ``(CadModel, face_part)`` pairs in ``cad_index`` order.

    ``cad_root == ""``: the first ``count`` procedural models; otherwise every model of
    ``ROOT/CAD/{cls}.mat`` (or ``NN.off``) with all faces in part ``body``. Cached per process:
    worker processes load each class once.
    """
    if not cad_root:
        return tuple((m, m.face_part) for m in (procedural_model(cls, i) for i in range(count)))
    models = load_cad_class(Path(cad_root), cls)
    return tuple((m, np.zeros(len(m.faces), dtype=np.int64)) for m in models)


def model_radius(model: CadModel) -> float:
    """Largest distance of a vertex from the CAD origin (CAD units)."""
    return float(np.linalg.norm(model.vertices, axis=1).max())


def training_indices(n_models: int, heldout: list[int], cls: str) -> list[int]:
    """0-based model indices the training (ImageNet / rendered) part may use: all but the
    1-based ``heldout`` ones. Raises :class:`InputError` when nothing is left."""
    keep = [i for i in range(n_models) if i + 1 not in set(heldout)]
    if not keep:
        raise InputError(f"heldout_cad {sorted(heldout)} holds out every CAD model of {cls!r} "
                         f"({n_models} models)", hint="hold out fewer CAD indices")
    return keep


# --------------------------------------------------------------------------- colours

def _hsv(h, s, v) -> np.ndarray:
    px = np.array([[[h * 179.0, s * 255.0, v * 255.0]]], dtype=np.float32)
    return cv2.cvtColor(px.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def part_palette(rng: np.random.Generator) -> np.ndarray:
    """RGB in [0, 1] of each part in :data:`~posepipe.synth.procedural_cad.PARTS` for one object:
    a random body colour, a darker or grey trim, a light front (lamps), near-black dark
    parts, blue-grey glass, a red rear."""
    palette = np.zeros((len(PARTS), 3))
    body = _hsv(rng.uniform(), rng.uniform(0.2, 0.9), rng.uniform(0.35, 0.95))
    palette[BODY] = body
    palette[TRIM] = body * rng.uniform(0.45, 0.7) if rng.uniform() < 0.5 else np.full(3, rng.uniform(0.4, 0.8))
    palette[FRONT] = _hsv(rng.uniform(0.1, 0.17), rng.uniform(0.0, 0.5), 1.0)
    palette[DARK] = np.full(3, rng.uniform(0.05, 0.18))
    palette[GLASS] = _hsv(rng.uniform(0.55, 0.65), rng.uniform(0.2, 0.5), rng.uniform(0.2, 0.45))
    palette[REAR] = _hsv(rng.uniform(0.97, 1.0), rng.uniform(0.7, 1.0), rng.uniform(0.6, 0.9))
    return palette


def face_colors(face_part: np.ndarray, palette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(F, 3) colours: the part colour with a small per-face brightness jitter (a faceted,
    less synthetic look)."""
    jitter = rng.uniform(0.93, 1.07, size=(len(face_part), 1))
    return np.clip(palette[face_part] * jitter, 0.0, 1.0)


def random_light(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A light direction (camera frame, from the light toward the scene, mostly from above
    and in front) and an ambient level."""
    light = np.array([rng.uniform(-0.8, 0.8), rng.uniform(0.2, 1.0), rng.uniform(0.4, 1.2)])
    return light / np.linalg.norm(light), float(rng.uniform(0.25, 0.45))


# --------------------------------------------------------------------------- backgrounds

def background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A cluttered background (H, W, 3) float32 in [0, 1]: a two-colour gradient, low-frequency
    texture, and random rectangles, ellipses, polygons and lines, blurred a little."""
    top, bottom = rng.uniform(0.1, 0.95, size=3), rng.uniform(0.05, 0.8, size=3)
    t = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None, None]
    img = (top * (1 - t) + bottom * t).astype(np.float32) * np.ones((1, width, 1), np.float32)
    # low-frequency texture, mostly brightness with a little colour
    shape = (max(2, height // 24), max(2, width // 24))
    coarse = (rng.uniform(-0.12, 0.12, size=shape + (1,)) + rng.uniform(-0.04, 0.04, size=shape + (3,)))
    img += cv2.resize(coarse.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
    canvas = np.ascontiguousarray(np.clip(img, 0, 1) * 255).astype(np.uint8)
    scale = max(width, height)
    for _ in range(int(rng.integers(6, 18))):
        color = tuple(int(c) for c in rng.integers(0, 256, size=3))
        kind = rng.integers(0, 4)
        x, y = int(rng.integers(-width // 4, width)), int(rng.integers(-height // 4, height))
        size = int(rng.uniform(0.05, 0.45) * scale)
        if kind == 0:
            cv2.rectangle(canvas, (x, y), (x + size, y + int(size * rng.uniform(0.3, 2.0))), color, -1)
        elif kind == 1:
            cv2.ellipse(canvas, (x, y), (max(1, size // 2), max(1, int(size * rng.uniform(0.2, 0.6)))),
                        float(rng.uniform(0, 180)), 0, 360, color, -1)
        elif kind == 2:
            pts = (np.array([x, y]) + rng.integers(-size, size + 1, size=(int(rng.integers(3, 6)), 2))).astype(np.int32)
            cv2.fillPoly(canvas, [pts], color)
        else:
            end = (x + int(rng.integers(-size, size + 1)), y + int(rng.integers(-size, size + 1)))
            cv2.line(canvas, (x, y), end, color, int(rng.integers(1, 6)))
    canvas = cv2.GaussianBlur(canvas, (0, 0), float(rng.uniform(0.6, 2.5)))
    return canvas.astype(np.float32) / 255.0


# --------------------------------------------------------------------------- rendering

def render_object(model: CadModel, colors: np.ndarray, viewpoint: Viewpoint, width: int, height: int,
                  light: np.ndarray, ambient: float, object_id: int = 0) -> RenderResult:
    """Render one model alone with its record's official camera into a ``width x height`` image.

    The principal point of the 0-based pixel grid is ``(px - 1, py - 1)`` (the record's px, py
    are 1-based), so a CAD point projected with :func:`posepipe.geometry.camera.project_points` lands on
    the pixel whose 1-based centre it names.
    """
    obj = SceneObject(model.vertices, model.faces, viewpoint.rotmat(), viewpoint.translation(),
                      object_id=object_id, face_colors=colors)
    return render([obj], width, height, viewpoint.focal_pixels, (viewpoint.px - 1.0, viewpoint.py - 1.0),
                  light=light, ambient=ambient)


def finish_image(rgb: np.ndarray, rng: np.random.Generator, grayscale: bool = False) -> np.ndarray:
    """The camera look: a slight blur (soft, anti-aliased edges), sensor noise, uint8.

    Returns (H, W, 3) uint8 RGB, or (H, W) uint8 when ``grayscale``.
    """
    img = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), float(rng.uniform(0.5, 0.9)))
    img = img + rng.normal(0.0, rng.uniform(0.005, 0.025), size=img.shape).astype(np.float32)
    out = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if grayscale:
        return cv2.cvtColor(out, cv2.COLOR_RGB2GRAY)
    return out


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of a uint8 RGB (H, W, 3) or grayscale (H, W) image (deterministic)."""
    bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 images
        raise RuntimeError("JPEG encoding failed")
    return data.tobytes()
