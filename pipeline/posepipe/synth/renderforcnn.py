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
    elevation)`` (:func:`posepipe.geometry.blender_camera.camera_location`) in Blender's world
    frame (z up, the model at the origin).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.blender_camera import camera_location, camera_pose
from posepipe.geometry.render import RayScene, render_view
from posepipe.geometry.shading import Lighting, PointLight
from posepipe.geometry.textured_mesh import TexturedMesh
from posepipe.objectnet3d.layout import render_class_number
from posepipe.shapenet import ModelError
from posepipe.synth.kde import ClassDistribution, View, sample_truncation, sample_view
from posepipe.synth.models import ModelRef, load_mesh, paint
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
MAX_NAME_DRAWS = 100                 # redraws of a sampled view whose name a model already has

# what each of an image's generators draws
VIEW, LIGHTS, COLOURS, TRUNCATION, BACKGROUND = range(5)


def sample_lighting(rng: np.random.Generator) -> Lighting:
    """The lights of ``render_model_views.py``, drawn in its order (environment, count, then each
    light's azimuth, elevation, distance and energy)."""
    environment = float(rng.uniform(*ENVIRONMENT_ENERGY))
    lights = []
    for _ in range(int(rng.integers(LIGHT_COUNT[0], LIGHT_COUNT[1] + 1))):
        azimuth, elevation = rng.uniform(*LIGHT_AZIMUTH), rng.uniform(*LIGHT_ELEVATION)
        distance = rng.uniform(*LIGHT_DISTANCE)
        energy = float(rng.normal(*LIGHT_ENERGY))
        x, y, z = camera_location(azimuth, elevation, distance)  # obj_centened_camera_pos
        lights.append(PointLight((float(x), float(y), float(z)), energy))
    return Lighting(environment, tuple(lights))


def resolution(percentage: int) -> tuple[int, int]:
    """Blender's render size at ``percentage`` of 1920 x 1080 (50: 960 x 540)."""
    return FULL_RESOLUTION[0] * int(percentage) // 100, FULL_RESOLUTION[1] * int(percentage) // 100


def render_rgba(scene: RayScene, view: View, lighting: Lighting, width: int, height: int,
                supersample: int = 1) -> np.ndarray:
    """The one call to the renderer: the mesh of ``scene`` seen from ``view`` by Render-for-CNN's
    camera (:func:`posepipe.geometry.blender_camera.camera_pose`, rolled by ``-theta``), shaded by
    ``lighting``, ``height x width`` RGBA uint8 (alpha the covered fraction of each pixel).

    Convention: ``view`` holds Pascal3D+ angles: the image shows the model at (azimuth, elevation,
    theta), which Render-for-CNN's camera gives at ``(azimuth, elevation, -theta)``
    (``OBJ_FROM_PASCAL3D``); the script that made the published set rolled its camera by
    ``-theta`` for the view line ``theta`` (its 2016 change rolls by ``+theta``), so a name's tilt
    ``(-theta) mod 360`` is minus the image's theta, as its README says of the published set.
    A camera on the vertical axis has no defined roll: an empty image (left out as an empty render).
    """
    try:
        pose = camera_pose(view.azimuth, view.elevation, -view.theta, view.distance)
    except InputError:
        return np.zeros((height, width, 4), dtype=np.uint8)
    return render_view(scene, pose, lighting, width, height, supersample=supersample)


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
    return np.random.default_rng([int(seed), render_class_number(cls), model_key(model_id), int(index), what,
                                  attempt])


# --------------------------------------------------------------------------- one model

@dataclass(frozen=True)
class RecipeSettings:
    """How every image of a run is made (the manifest's keys): ``resolution_percentage`` of
    1920 x 1080; ``truncation`` ``"kde"`` or ``"none"``; ``cluttered_ratio``; ``backgrounds`` the
    absolute background folder ("" for posepipe's procedural backgrounds) and the digest of its
    index (workers check that they see the same images); ``max_faces``: larger models are
    refused; ``supersample``: rays a pixel side (Blender renders 8 anti-aliasing samples)."""

    seed: int
    resolution_percentage: int = 50
    truncation: str = "kde"
    cluttered_ratio: float = 0.8
    backgrounds: str = ""
    backgrounds_digest: str = ""
    jpeg_quality: int = 75
    max_faces: int = 1_000_000
    supersample: int = 1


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


def _scene(ref: ModelRef, mesh: TexturedMesh, rng: np.random.Generator, shared: RayScene | None) -> RayScene:
    """The ray scene of one image: the model's own (built once) or, for a model painted anew each
    image, a scene of that image's colours."""
    return shared if shared is not None else RayScene(paint(ref, mesh, rng))


def render_shard(shard: Shard) -> ShardResult:
    """Render every image of one model (see the module docstring)."""
    ref, settings = shard.model, shard.settings
    try:
        mesh = load_mesh(ref, settings.max_faces)
        shared = RayScene(mesh) if ref.kind == "shapenet" else None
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

        rgba = render_rgba(_scene(ref, mesh, rng(COLOURS), shared), view, sample_lighting(rng(LIGHTS)), width, height,
                           settings.supersample)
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

