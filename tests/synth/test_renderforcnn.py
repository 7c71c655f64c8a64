"""posepipe.synth.renderforcnn: Render-for-CNN's names, lights and images-a-model, the renderer's
frame, and one model's images as a function of (seed, class, model, index)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from posepipe.geometry.camera import Viewpoint
from posepipe.geometry.render import RayScene
from posepipe.geometry.shading import Lighting
from posepipe.geometry.so3 import viewpoint_to_rotmat
from posepipe.geometry.textured_mesh import TexturedMesh
from posepipe.pascal3d.cad import CadModel
from posepipe.shapenet import View
from posepipe.synth.kde import DensitySettings, class_distributions
from posepipe.synth.models import ModelRef, load_mesh, model_md5, obj_frame
from posepipe.synth.procedural_cad import procedural_model
from posepipe.synth.renderforcnn import (
    RecipeSettings,
    Shard,
    image_name,
    images_per_model,
    render_rgba,
    render_shard,
    resolution,
    sample_lighting,
    theta_of_tilt,
)
from posepipe.synth.scene import render_object

from helpers.paths import SHARED

MD5 = "ab" * 16


def test_names_are_render_model_views_names():
    # round() is Python 3's (halves to even), %03d keeps the sign, tilt = (-theta) % 360 before rounding
    assert image_name("02958343", MD5, View(45, 20, 0, 2.0)) == f"02958343_{MD5}_a045_e020_t000_d002.jpg"
    assert image_name("02958343", MD5, View(2.5, -3.5, 3, 2.5)) == f"02958343_{MD5}_a002_e-04_t357_d002.jpg"
    assert image_name("02958343", MD5, View(359.7, 0.4, 0.3, 0.01)) == f"02958343_{MD5}_a360_e000_t360_d000.jpg"
    assert image_name("03001627", MD5, View(120, 40, -3, 12.6)) == f"03001627_{MD5}_a120_e040_t003_d013.jpg"


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.integers(-179, 180))
def test_tilt_is_minus_theta_mod_360_and_inverts(theta):
    tilt = (-theta) % 360
    assert theta_of_tilt(tilt) == theta
    np.testing.assert_allclose(viewpoint_to_rotmat(30, 10, theta_of_tilt(tilt)), viewpoint_to_rotmat(30, 10, -tilt),
                               atol=1e-12)


def test_lights_are_drawn_in_the_ranges_of_global_variables():
    draws = [sample_lighting(np.random.default_rng(i)) for i in range(3000)]
    counts = np.bincount([len(d.points) for d in draws], minlength=8)
    assert counts[7] == 0 and np.all(counts[:7] > 300)  # 0 to 6, both included
    environment = np.array([d.environment for d in draws])
    assert environment.min() >= 0 and environment.max() <= 1 and abs(environment.mean() - 0.5) < 0.02
    lights = [light for d in draws for light in d.points]
    positions = np.array([light.position for light in lights])
    distance = np.linalg.norm(positions, axis=1)
    assert distance.min() >= 8 and distance.max() <= 20
    elevation = np.degrees(np.arcsin(positions[:, 2] / distance))  # U(-90, 90) in degrees, not on the sphere
    assert abs(np.mean(np.abs(elevation) < 45) - 0.5) < 0.03
    energy = np.array([light.energy for light in lights])
    assert abs(energy.mean() - 2) < 0.1 and abs(energy.std() - 2) < 0.1 and (energy < 0).any()


def test_images_per_model_spread_evenly_and_sum_to_the_total():
    assert images_per_model(10, 4) == [3, 3, 2, 2]
    assert images_per_model(3, 5) == [1, 1, 1, 0, 0]
    assert sum(images_per_model(200000, 6778)) == 200000


def test_resolution_is_blenders_percentage():
    assert resolution(50) == (960, 540) and resolution(100) == (1920, 1080) and resolution(12) == (230, 129)


def test_a_view_renders_the_pascal3d_view_of_the_cad_frame():
    """A procedural model (Pascal3D+ CAD frame) in the OBJ frame, rendered at a View, has the
    silhouette of the model rendered with the Pascal3D+ camera at the same angles (the official
    camera, an independent oracle): the angles of the names are the Pascal3D+ angles of the CAD
    models, and a name's tilt is minus the image's theta (prepare renderforcnn reads it so)."""
    model = procedural_model("car", 0)
    vertices = obj_frame(model.vertices)
    # the same model centred and scaled as the OBJ frame's (a signed permutation keeps the box's diagonal)
    centre = (model.vertices.max(0) + model.vertices.min(0)) / 2
    centred = CadModel((model.vertices - centre) / np.linalg.norm(np.ptp(model.vertices, axis=0)), model.faces)
    scene = RayScene(TexturedMesh.plain(vertices, model.faces))
    width, height = 240, 160
    focal = 35.0 / 32.0 * width  # blank.blend's 35 mm lens on its 32 mm sensor
    ious = []
    for az, el, th in [(0, 10, 0), (90, 20, 8), (215, -5, -12)]:
        rgba = render_rgba(scene, View(az, el, th, 2.5), Lighting(0.5), width, height)
        vp = Viewpoint(az, el, th, 2.5, focal=focal / 3000.0, viewport=3000.0, px=(width + 1) / 2, py=(height + 1) / 2)
        ref = render_object(centred, np.full((len(model.faces), 3), 0.5), vp, width, height, np.array([0, 0, 1.0]),
                            0.5)
        ours = rgba[:, :, 3] > 0
        ious.append((ours & ref.mask).sum() / (ours | ref.mask).sum())
    assert min(ious) > 0.98, ious
    # the other sign of theta is another image
    flipped = render_rgba(scene, View(215, -5, 12, 2.5), Lighting(0.5), width, height)[:, :, 3] > 0
    assert (flipped & ours).sum() / (flipped | ours).sum() < 0.95


@pytest.fixture(scope="module")
def shard():
    model = procedural_model("car", 1)
    ref = ModelRef("car", model_md5(model), "procedural", "", 1)
    dist = class_distributions(["car"], None, DensitySettings())["car"]
    return Shard(ref, 5, dist, RecipeSettings(seed=3, resolution_percentage=12))


def test_a_models_images_are_a_function_of_seed_class_model_and_index(shard):
    five = render_shard(shard)
    assert len(five.files) + five.empty == 5 and len({n for n, _ in five.files}) == len(five.files)
    assert render_shard(shard).files == five.files
    three = render_shard(Shard(shard.model, 3, shard.distribution, shard.settings))
    assert three.files == five.files[:len(three.files)]  # image k does not depend on how many follow
    other = render_shard(Shard(shard.model, 5, shard.distribution, RecipeSettings(seed=4, resolution_percentage=12)))
    assert not {n for n, _ in other.files} & {n for n, _ in five.files}


def test_views_lines_render_at_their_angles_and_duplicates_are_counted(shard):
    views = (View(45, 20, 0, 2.0), View(45.2, 19.8, -0.1, 2.1), View(120, 40, 3, 2.5))
    result = render_shard(Shard(shard.model, 0, shard.distribution, shard.settings, views))
    names = [n for n, _ in result.files]
    assert result.duplicates == 1 and names == [image_name("02958343", shard.model.model_id, views[0]),
                                                 image_name("02958343", shard.model.model_id, views[2])]


def test_a_model_that_fails_to_load_renders_nothing_and_says_why(shard, tmp_path):
    (tmp_path / "model.obj").write_text("v 0 0 0\nv 1 0 0\n")  # no faces
    ref = ModelRef("car", "deadbeef", "shapenet", str(tmp_path / "model.obj"))
    result = render_shard(Shard(ref, 3, shard.distribution, shard.settings))
    assert result.files == () and "no faces" in result.error and str(tmp_path / "model.obj") in result.error
    with pytest.raises(Exception, match="no faces"):
        load_mesh(ref, 100)


DEMO = SHARED / "renderforcnn" / "demo_render"


@pytest.mark.skipif(not (DEMO / "sample_model" / "model.obj").is_file(), reason="../shared/renderforcnn is absent")
def test_the_view_line_of_the_reference_render_gives_its_silhouette():
    """Render-for-CNN's demo render is the line '120 40 3 2.5' of its sample_viewpoints.txt, made by
    the script that made the published set: the recipe's View of that line, on its ShapeNet chair,
    has the reference's silhouette (and the line read with the other sign of theta does not)."""
    import cv2

    from posepipe.shapenet import ModelRef as ShapeNetRef
    from posepipe.shapenet import load_model

    alpha = cv2.imread(str(DEMO / "ref_output" / "demo_images" / "chair001" / "demo_img.png"), cv2.IMREAD_UNCHANGED)
    reference = alpha[:, :, 3] >= 128
    obj = DEMO / "sample_model" / "model.obj"
    mesh = load_model(ShapeNetRef("chair", "03001627", "21bfb150cfc23accb01c58badc8bbc39", obj))
    scene = RayScene(mesh)

    def iou(view: View) -> float:
        ours = render_rgba(scene, view, Lighting(1.0), 960, 540)[:, :, 3] >= 128
        return (ours & reference).sum() / (ours | reference).sum()

    assert iou(View(120, 40, 3, 2.5)) > 0.99
    assert iou(View(120, 40, -3, 2.5)) < 0.8
