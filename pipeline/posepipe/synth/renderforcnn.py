"""Render-for-CNN's recipe, one model at a time: views, lights, render, crop, background, name.

A work item is one model (:class:`Shard`): :func:`render_shard` renders its images and returns
their file names and JPEG bytes (:class:`ShardResult`); the stage installs each model's folder at
once (:mod:`posepipe.synth.shards`). Every image is a function of (seed, class, model, index)
alone: its generators are :func:`image_rng` of those and of what is drawn (view, lights,
colours, truncation, background), so the bytes do not depend on the worker, the order or the
backend.

For each image, as Render-for-CNN's ``render_model_views.py``, ``crop_gray.m`` and
``overlay_background.m`` do:

1. the view: a line of ``--views`` or a draw of the class's density (:mod:`posepipe.synth.kde`);
2. the lights (:func:`sample_lighting`, the ranges of ``global_variables.py.example``):
   environment energy U(0, 1); 0 to 6 point lights, each at azimuth U(0, 360), elevation
   U(-90, 90), distance U(8, 20) from the model's centre, energy N(2, 2);
3. the render, 1920 x 1080 at ``resolution_percentage`` (50: 960 x 540), RGBA, alpha the
   silhouette (:func:`render_rgba`);
4. the crop to the silhouette box stretched by a truncation drawn from the class's density
   (``--truncation kde``) or the box itself (``none``) (:func:`posepipe.synth.overlay.crop_box`);
5. the background (:func:`posepipe.synth.overlay.overlay`) and JPEG quality 75 (MATLAB's
   ``imwrite`` default);
6. the name (:func:`image_name`): ``{synset}_{model}_a{az}_e{el}_t{tilt}_d{dist}.jpg`` with
   ``%03d`` of Python 3's ``round`` of azimuth, elevation, ``tilt = (-theta) % 360`` and the
   distance, exactly as ``render_model_views.py`` writes them (``.jpg`` as the overlay writes).
   Two views of a model that round to one name: Render-for-CNN overwrites the first; posepipe
   draws the sampled view again (``--views`` lines: the later one is left out and counted).

Convention: views in degrees (Pascal3D+ azimuth, elevation, theta) and the camera distance in
    the model's units; point lights at ``obj_centened_camera_pos(distance, azimuth,
    elevation)`` in Blender's world frame (z up, the model at the origin).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.render import SceneObject, render
from posepipe.geometry.so3 import viewpoint_to_rotmat
from posepipe.pascal3d.layout import CLASSES, SYNSETS
from posepipe.synth.kde import ClassDistribution, View, sample_truncation, sample_view
from posepipe.synth.models import Mesh, ModelError, ModelRef, load_mesh, paint
from posepipe.synth.overlay import crop, crop_box, index_backgrounds, overlay
from posepipe.synth.scene import background, encode_jpeg

# global_variables.py.example
LIGHT_COUNT = (0, 6)                 # random.randint(0, 6): both ends included
LIGHT_AZIMUTH = (0.0, 360.0)
LIGHT_ELEVATION = (-90.0, 90.0)
LIGHT_DISTANCE = (8.0, 20.0)
LIGHT_ENERGY = (2.0, 2.0)            # mean, standard deviation
ENVIRONMENT_ENERGY = (0.0, 1.0)
FULL_RESOLUTION = (1920, 1080)       # blank.blend's render size, rendered at its percentage
LENS_MM, SENSOR_MM = 35.0, 32.0      # Blender's default camera (blank.blend's)
MAX_NAME_DRAWS = 100                 # redraws of a sampled view whose name a model already has

# what each of an image's generators draws
VIEW, LIGHTS, COLOURS, TRUNCATION, BACKGROUND = range(5)


@dataclass(frozen=True)
class PointLight:
    """A point light: position in Blender's world frame (the model at the origin), energy."""

    position: tuple[float, float, float]
    energy: float


@dataclass(frozen=True)
class Lighting:
    """The lights of one render: environment light energy and the point lights."""

    environment_energy: float
    lights: tuple[PointLight, ...]


def obj_centened_camera_pos(distance: float, azimuth: float, elevation: float) -> tuple[float, float, float]:
    """Render-for-CNN's placement (its function's name) in Blender's world frame: degrees."""
    a, e = np.radians(azimuth), np.radians(elevation)
    return (float(distance * np.cos(a) * np.cos(e)), float(distance * np.sin(a) * np.cos(e)),
            float(distance * np.sin(e)))


def sample_lighting(rng: np.random.Generator) -> Lighting:
    """The lights of ``render_model_views.py``, drawn in its order (environment, count, then each
    light's azimuth, elevation, distance and energy)."""
    environment = float(rng.uniform(*ENVIRONMENT_ENERGY))
    lights = []
    for _ in range(int(rng.integers(LIGHT_COUNT[0], LIGHT_COUNT[1] + 1))):
        azimuth, elevation = rng.uniform(*LIGHT_AZIMUTH), rng.uniform(*LIGHT_ELEVATION)
        distance = rng.uniform(*LIGHT_DISTANCE)
        energy = float(rng.normal(*LIGHT_ENERGY))
        lights.append(PointLight(obj_centened_camera_pos(distance, azimuth, elevation), energy))
    return Lighting(environment, tuple(lights))


def resolution(percentage: int) -> tuple[int, int]:
    """Blender's render size at ``percentage`` of 1920 x 1080 (50: 960 x 540)."""
    return FULL_RESOLUTION[0] * int(percentage) // 100, FULL_RESOLUTION[1] * int(percentage) // 100


def render_rgba(mesh: Mesh, view: View, lighting: Lighting, width: int, height: int) -> np.ndarray:
    """The one call to the renderer: ``mesh`` (OBJ frame) seen from ``view`` by Render-for-CNN's
    camera, ``height x width`` RGBA uint8 (alpha 255 on the silhouette, 0 and black elsewhere).

    Until the textured renderer lands this uses posepipe's ray caster with the Pascal3D+ camera
    of the same view (the OBJ frame turned back to the CAD frame), Blender's default focal length
    (35 mm on a 32 mm sensor), the principal point at the centre, one Lambert light (the
    strongest point light's direction) and an ambient term of the environment energy.
    """
    p = np.asarray(mesh.vertices, dtype=np.float64)
    cad = np.stack([-p[:, 2], -p[:, 0], p[:, 1]], axis=1)  # OBJ frame -> Pascal3D+ CAD frame
    rotation = viewpoint_to_rotmat(view.azimuth, view.elevation, view.theta, "camera")
    translation = np.array([0.0, 0.0, view.distance])
    direction = np.array([0.3, -0.5, 1.0])
    brightest = max(lighting.lights, key=lambda light: light.energy, default=None)
    if brightest is not None and brightest.energy > 0:
        bx, by, bz = brightest.position
        direction = -(rotation @ np.array([by, -bx, bz]) + translation)  # Blender -> CAD -> camera frame
    ambient = float(np.clip(0.25 + 0.5 * lighting.environment_energy, 0.0, 1.0))
    focal = LENS_MM / SENSOR_MM * width
    out = np.zeros((height, width, 4), dtype=np.uint8)
    try:
        result = render([SceneObject(cad, mesh.faces, rotation, translation, face_colors=mesh.face_color)], width,
                        height, focal, (width / 2.0 - 0.5, height / 2.0 - 0.5), light=direction, ambient=ambient)
    except InputError:  # the camera inside the model's extent: nothing Render-for-CNN would keep
        return out
    out[:, :, :3] = np.clip(np.round(result.color * 255.0), 0, 255).astype(np.uint8)
    out[:, :, 3] = np.where(result.mask, 255, 0).astype(np.uint8)
    return out


# --------------------------------------------------------------------------- names and generators

def image_name(synset: str, model_id: str, view: View) -> str:
    """``render_model_views.py``'s name of a view (``.jpg``, as ``overlay_background.m`` writes)."""
    tilt = (-view.theta) % 360
    return (f"{synset}_{model_id}_a{round(view.azimuth):03d}_e{round(view.elevation):03d}_t{round(tilt):03d}"
            f"_d{round(view.distance):03d}.jpg")


def theta_of_tilt(tilt: float) -> float:
    """Pascal3D+ theta (degrees, in (-180, 180]) of a Render-for-CNN tilt = (-theta) mod 360."""
    t = (-float(tilt)) % 360.0
    return t - 360.0 if t > 180.0 else t


def model_key(model_id: str) -> int:
    """A model id as 64 bits of its MD5 (a generator's seed word)."""
    return int(hashlib.md5(model_id.encode()).hexdigest()[:16], 16)


def image_rng(seed: int, cls: str, model_id: str, index: int, what: int, attempt: int = 0) -> np.random.Generator:
    """The generator of draw ``what`` (:data:`VIEW`, ...) of image ``index`` of a model."""
    return np.random.default_rng([int(seed), CLASSES.index(cls), model_key(model_id), int(index), what, attempt])


# --------------------------------------------------------------------------- one model

@dataclass(frozen=True)
class RecipeSettings:
    """How every image of a run is made (the manifest's keys): ``resolution_percentage`` of
    1920 x 1080; ``truncation`` ``"kde"`` or ``"none"``; ``cluttered_ratio``; ``backgrounds`` the
    absolute background folder ("" for posepipe's procedural backgrounds) and the digest of its
    index (workers check that they see the same images); ``max_faces``: larger models are
    refused."""

    seed: int
    resolution_percentage: int = 50
    truncation: str = "kde"
    cluttered_ratio: float = 0.8
    backgrounds: str = ""
    backgrounds_digest: str = ""
    jpeg_quality: int = 75
    max_faces: int = 500000


@dataclass(frozen=True)
class Shard:
    """One work item: a model, how many images to draw for it (or the views to render), its
    class's densities and the run's settings."""

    model: ModelRef
    count: int
    distribution: ClassDistribution
    settings: RecipeSettings
    views: tuple[View, ...] | None = None

    @property
    def planned(self) -> int:
        return len(self.views) if self.views is not None else self.count


@dataclass(frozen=True)
class ShardResult:
    """What one model gave: ``files`` ``(name, JPEG bytes)`` in index order; ``empty``: renders
    with no silhouette (no image, as Render-for-CNN); ``duplicates``: ``--views`` lines whose name
    an earlier line has; ``scaled``: backgrounds scaled up (no image large enough); ``error``:
    the line of a model that could not be loaded (nothing rendered)."""

    model: ModelRef
    planned: int
    files: tuple[tuple[str, bytes], ...] = ()
    empty: int = 0
    duplicates: int = 0
    scaled: int = 0
    error: str | None = None


def _backgrounds(settings: RecipeSettings):
    if not settings.backgrounds:
        return None
    index = index_backgrounds(settings.backgrounds)
    if index.digest != settings.backgrounds_digest:
        raise InputError("the background folder changed during the run (or a worker sees other files)",
                         path=settings.backgrounds)
    return index


def _view(shard: Shard, index: int, used: set[str]) -> tuple[View, str] | None:
    """The view of image ``index`` and its name; None for a ``--views`` line whose name is taken."""
    ref, settings = shard.model, shard.settings
    if shard.views is not None:
        view = shard.views[index]
        name = image_name(ref.synset, ref.model_id, view)
        return None if name in used else (view, name)
    for attempt in range(MAX_NAME_DRAWS):
        view = sample_view(shard.distribution, image_rng(settings.seed, ref.cls, ref.model_id, index, VIEW, attempt))
        name = image_name(ref.synset, ref.model_id, view)
        if name not in used:
            return view, name
    raise InputError(f"model {ref.model_id} of {ref.cls}: {MAX_NAME_DRAWS} draws of image {index}'s view all give "
                     "names the model already has; render fewer images a model")


def render_shard(shard: Shard) -> ShardResult:
    """Render every image of one model (see the module docstring)."""
    ref, settings = shard.model, shard.settings
    try:
        mesh = load_mesh(ref, settings.max_faces)
    except ModelError as exc:
        return ShardResult(ref, shard.planned, error=exc.line())
    backgrounds = _backgrounds(settings)
    width, height = resolution(settings.resolution_percentage)
    files: list[tuple[str, bytes]] = []
    used: set[str] = set()
    empty = duplicates = scaled = 0
    for index in range(shard.planned):
        drawn = _view(shard, index, used)
        if drawn is None:
            duplicates += 1
            continue
        view, name = drawn
        used.add(name)

        def rng(what: int, index: int = index) -> np.random.Generator:
            return image_rng(settings.seed, ref.cls, ref.model_id, index, what)

        rgba = render_rgba(paint(ref, mesh, rng(COLOURS)), view, sample_lighting(rng(LIGHTS)), width, height)
        cut = sample_truncation(shard.distribution, rng(TRUNCATION)) if settings.truncation == "kde" \
            else (0.0, 0.0, 0.0, 0.0)
        box = crop_box(rgba[:, :, 3], cut)
        if box is None:
            empty += 1
            continue
        image, upscaled = overlay(crop(rgba, box), rng(BACKGROUND), settings.cluttered_ratio, backgrounds,
                                  procedural=background)
        scaled += int(upscaled)
        files.append((name, encode_jpeg(image, settings.jpeg_quality)))
    return ShardResult(ref, shard.planned, tuple(files), empty, duplicates, scaled)


def images_per_model(total: int, models: int) -> list[int]:
    """``total`` images over ``models`` models: ``total // models`` each, one more for the first
    ``total % models`` (Render-for-CNN gives each ``total // models`` and drops the rest)."""
    base, extra = divmod(int(total), int(models))
    return [base + (1 if i < extra else 0) for i in range(models)]


__all__ = ["SYNSETS", "Lighting", "PointLight", "RecipeSettings", "Shard", "ShardResult", "View", "image_name",
           "images_per_model", "render_rgba", "render_shard", "resolution", "sample_lighting", "theta_of_tilt"]
