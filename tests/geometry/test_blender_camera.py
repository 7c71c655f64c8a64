"""Render-for-CNN's Blender camera against independent oracles: scipy's Rotation for each
quaternion step, projections written out by hand, the Pascal3D+ camera, blank.blend's DNA, and
Render-for-CNN's reference render (silhouette IoU)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError
from posepipe.geometry.blender_camera import (
    BLENDER_FROM_OBJ,
    OBJ_FROM_PASCAL3D,
    RENDERFORCNN_CAMERA,
    BlenderCamera,
    camera_location,
    camera_pose,
    look_quaternion,
    quaternion_product,
    tilt_quaternion,
)
from posepipe.geometry.so3 import viewpoint_to_rotmat

from helpers.blend import read_blend
from helpers.paths import SHARED

DEMO = SHARED / "renderforcnn" / "demo_render"
BLANK = SHARED / "renderforcnn" / "render_pipeline" / "blank.blend"


def scipy_rotation(q_wxyz) -> Rotation:
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w])


def same_rotation(q_wxyz, rotation: Rotation, atol=1e-12) -> bool:
    return np.allclose(scipy_rotation(q_wxyz).as_matrix(), rotation.as_matrix(), atol=atol)


def test_quaternion_product_is_hamilton_composition():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a, b = Rotation.random(2, random_state=rng.integers(1 << 30))
        qa = np.r_[a.as_quat()[3], a.as_quat()[:3]]
        qb = np.r_[b.as_quat()[3], b.as_quat()[:3]]
        assert same_rotation(quaternion_product(qa, qb), a * b)


def test_camera_location_on_the_sphere():
    assert np.allclose(camera_location(0, 0, 2), [2, 0, 0])
    assert np.allclose(camera_location(90, 0, 2), [0, 2, 0])
    assert np.allclose(camera_location(0, 90, 2), [0, 0, 2], atol=1e-12)
    assert np.allclose(camera_location(45, 30, 1), [math.cos(math.radians(30)) / math.sqrt(2)] * 2 + [0.5])


@pytest.mark.parametrize("azimuth,elevation", [(0, 0), (45, 20), (120, 40), (240, 25), (300, -30), (179, 80)])
def test_look_quaternion_against_scipy(azimuth, elevation):
    """The script's yaw (acos of the horizontal direction's y, mirrored when x > 0) and roll
    (the elevation), composed by scipy: Rz(yaw) Rx(roll), after the half turn about (0, 1, 1)."""
    loc = camera_location(azimuth, elevation, 2.5)
    horizontal = loc[:2] / np.linalg.norm(loc[:2])
    yaw = math.acos(horizontal[1])
    if horizontal[0] > 0:
        yaw = 2 * math.pi - yaw
    half_turn = Rotation.from_rotvec(math.pi * np.array([0, 1, 1]) / math.sqrt(2))
    oracle = Rotation.from_euler("z", yaw) * Rotation.from_euler("x", math.radians(elevation)) * half_turn
    assert same_rotation(look_quaternion(loc), oracle)
    # and what it means: the camera's -Z looks at the origin, its +Y has no sideways lean
    r = scipy_rotation(look_quaternion(loc)).as_matrix()
    assert np.allclose(r @ [0, 0, -1], -loc / np.linalg.norm(loc))
    assert abs(np.dot(r @ [1, 0, 0], [0, 0, 1])) < 1e-12  # the right axis is horizontal
    assert (r @ [0, 1, 0])[2] > 0  # up is up


@pytest.mark.parametrize("theta", [-30.0, 3.0, 90.0])
def test_tilt_is_a_roll_about_the_viewing_axis(theta):
    loc = camera_location(120, 40, 2.5)
    axis = loc / np.linalg.norm(loc)
    assert same_rotation(tilt_quaternion(loc, theta), Rotation.from_rotvec(math.radians(theta) * axis))
    pose = camera_pose(120, 40, theta, 2.5)
    untilted = camera_pose(120, 40, 0, 2.5)
    r, r0 = pose.world_rotation(), untilted.world_rotation()
    assert np.allclose(r @ [0, 0, -1], r0 @ [0, 0, -1])  # same viewing direction
    # q = q2 * q1: the roll is applied after the look, about the world axis toward the camera
    assert np.allclose(r, Rotation.from_rotvec(math.radians(theta) * axis).as_matrix() @ r0)


def test_blender_obj_import_axes():
    """OBJ +Y (up) is Blender +Z, OBJ -Z (forward) is Blender +Y; a rotation."""
    assert np.allclose(BLENDER_FROM_OBJ @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(BLENDER_FROM_OBJ @ [0, 0, -1], [0, 1, 0])
    assert np.allclose(BLENDER_FROM_OBJ @ [1, 0, 0], [1, 0, 0])
    assert np.isclose(np.linalg.det(BLENDER_FROM_OBJ), 1.0)


def test_projection_by_hand_azimuth_0_elevation_0():
    """Camera on +X at distance 3 looking at the origin, Blender +Z up, 35 mm on 32 mm over 960 px:
    f = 1050 px. OBJ (0, 0.3, 0) is Blender (0, 0, 0.3): straight above the centre, 0.3 / 3 * f
    pixels up; OBJ (0, 0, -0.3) is Blender (0, 0.3, 0): the camera's right is world +Y."""
    cam = RENDERFORCNN_CAMERA
    assert (cam.width, cam.height) == (960, 540)
    assert cam.focal_pixels == pytest.approx(1050.0)
    pose = camera_pose(0, 0, 0, 3.0)
    cx, cy = 479.5, 269.5
    got = cam.project([[0, 0, 0], [0, 0.3, 0], [0, 0, -0.3], [0.5, 0, 0]], pose)
    assert np.allclose(got[0], [cx, cy])
    assert np.allclose(got[1], [cx, cy - 0.3 / 3 * 1050])
    assert np.allclose(got[2], [cx + 0.3 / 3 * 1050, cy])
    assert np.allclose(got[3], [cx, cy])  # on the optical axis, nearer
    # theta = 90 rolls the camera counterclockwise about its backward axis: "up" moves to the right
    rolled = cam.project([[0, 0.3, 0]], camera_pose(0, 0, 90, 3.0))[0]
    assert np.allclose(rolled, [cx + 0.3 / 3 * 1050, cy])


def test_render_for_cnn_view_is_the_pascal3d_view_with_theta_negated():
    """Render-for-CNN's camera at (a, e, -t) on the aligned OBJ frame is the official Pascal3D+
    camera at (a, e, t) on the CAD frame: why its file names write (-theta) mod 360."""
    for a, e, t in [(30, 20, 10), (120, -10, -25), (250, 45, 5), (0, 0, 0)]:
        rot, trans = camera_pose(a, e, -t, 2.0).object_to_camera()
        assert np.allclose(rot @ OBJ_FROM_PASCAL3D, viewpoint_to_rotmat(a, e, t), atol=1e-12)
        assert np.allclose(trans, [0, 0, 2.0], atol=1e-12)
    assert np.isclose(np.linalg.det(OBJ_FROM_PASCAL3D), 1.0)
    assert np.allclose(OBJ_FROM_PASCAL3D @ [0, -1, 0], [1, 0, 0])  # front -Y -> ShapeNet's front +X


def test_vertical_camera_and_bad_distance_are_refused():
    with pytest.raises(InputError, match="vertical axis"):
        camera_pose(10, 90, 0, 2)
    with pytest.raises(InputError, match="positive"):
        camera_pose(10, 10, 0, 0)


def test_at_size_keeps_the_field_of_view():
    small = RENDERFORCNN_CAMERA.at_size(480, 270)
    assert small.focal_pixels == pytest.approx(RENDERFORCNN_CAMERA.focal_pixels / 2)
    portrait = BlenderCamera().at_size(300, 600)
    assert portrait.focal_pixels == pytest.approx(35 / 32 * 600)  # AUTO: the larger side


@pytest.mark.skipif(not BLANK.exists(), reason="../shared/renderforcnn absent")
def test_the_defaults_are_what_blank_blend_holds():
    blend = read_blend(BLANK)
    camera = blend.struct("CA", "Camera")
    scene = blend.struct("SC", "Scene")
    obj = next(o for o in blend.structs("OB", "Object") if o["id.name"] == b"OBCamera")
    assert blend.version == "271"
    assert camera["type"] == 0 and camera["sensor_fit"] == 0  # perspective, AUTO
    assert camera["lens"] == pytest.approx(RENDERFORCNN_CAMERA.lens_mm)
    assert camera["sensor_x"] == pytest.approx(RENDERFORCNN_CAMERA.sensor_width_mm)
    assert camera["sensor_y"] == pytest.approx(RENDERFORCNN_CAMERA.sensor_height_mm)
    assert (camera["shiftx"], camera["shifty"]) == (0.0, 0.0)
    assert (scene["r.xsch"], scene["r.ysch"], scene["r.size"]) == (
        RENDERFORCNN_CAMERA.resolution_x, RENDERFORCNN_CAMERA.resolution_y, RENDERFORCNN_CAMERA.resolution_percentage)
    assert scene["view_settings.view_transform"] == b"Default"
    assert scene["display_settings.display_device"] == b"sRGB"
    assert obj["size"] == (1.0, 1.0, 1.0) and obj["dscale"] == (1.0, 1.0, 1.0)
    assert obj.pointer("parent") == 0 and obj.pointer("constraints.first") == 0


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.mark.skipif(not (DEMO / "sample_model" / "model.obj").exists(), reason="../shared/renderforcnn absent")
def test_reference_render_silhouette():
    """The reference render is one of the four views of sample_viewpoints.txt, rendered by the
    2015 render_model_views.py, which rolled the camera by -theta (the 2016 fix of its tilt
    labels made it +theta and the file name (-theta) mod 360). Best view: 120 40 3 2.5, IoU 0.999
    (measured); the other views score below 0.6, and the same line with +theta 0.71."""
    from posepipe.geometry.render import RayScene, render_view
    from posepipe.shapenet import load_model, read_views
    from posepipe.shapenet.layout import ModelRef

    ref = cv2.imread(str(DEMO / "ref_output" / "demo_images" / "chair001" / "demo_img.png"), cv2.IMREAD_UNCHANGED)
    assert ref.shape == (540, 960, 4)
    ref_mask = ref[..., 3] >= 128
    mesh = load_model(ModelRef("chair", "03001627", "sample_model", DEMO / "sample_model" / "model.obj"))
    scene = RayScene(mesh)
    views = read_views(DEMO / "sample_viewpoints.txt")
    ious = [silhouette_iou(render_view(scene, camera_pose(v.azimuth, v.elevation, -v.theta, v.distance))[..., 3] >= 128,
                           ref_mask) for v in views]
    best = int(np.argmax(ious))
    assert (views[best].azimuth, views[best].elevation, views[best].theta, views[best].distance) == (120, 40, 3, 2.5)
    assert ious[best] >= 0.99
    assert sorted(ious)[-2] < 0.8
