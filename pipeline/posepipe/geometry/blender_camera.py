"""Render-for-CNN's camera: the Blender 2.7x scene that ``render_model_views.py`` renders.

The view of a model at ``(azimuth, elevation, theta, distance)`` is defined by what that script
does in Blender: the OBJ is imported with Blender's default axes, the camera is placed on a
sphere around the origin (``obj_centened_camera_pos``), turned to look at the origin
(``camPosToQuaternion``) and rolled about its viewing axis (``camRotQuaternion``); the lens,
sensor and image size are those of ``blank.blend``. Each step is written here as a rotation
(derived from the script's formulas, not copied), so that it can be tested against scipy.

Convention: OBJ frame to Blender world: Blender's OBJ import (``axis_forward='-Z'``,
    ``axis_up='Y'``) maps an OBJ point ``(x, y, z)`` to ``(x, -z, y)``: OBJ +Y (up) becomes
    Blender +Z, OBJ -Z becomes Blender +Y (:data:`BLENDER_FROM_OBJ`).
Convention: Blender world frame: right-handed, +Z up; the camera's location for
    ``(azimuth, elevation, distance)`` (degrees, degrees, model units) is
    ``distance * (cos(el) cos(az), cos(el) sin(az), sin(el))``: azimuth 0 elevation 0 is on +X,
    azimuth 90 on +Y, elevation 90 straight above.
Convention: Blender camera frame: the camera looks down its local -Z with +Y up and +X right;
    its ``rotation_quaternion`` (scalar first, ``(w, x, y, z)``, posepipe's quaternion order)
    maps camera-frame vectors to world vectors; composition ``q = q2 * q1`` applies q1 first.
Convention: placement: ``q = tilt(location, theta) * look(location)``; ``look`` is
    ``Rz(yaw) Rx(roll) Q0`` with ``Q0`` the half turn about ``(0, 1, 1) / sqrt(2)`` (a camera
    at the identity of ``Rz Rx`` looks down world -Y with +Z up), ``yaw = atan2(-x, y)`` of the
    location (mod 360) and ``roll`` its elevation; ``tilt`` is the rotation by ``theta``
    degrees about the unit vector from the origin to the camera (right-hand rule).
Convention: image: ``sensor_fit`` AUTO, so the sensor width (32 mm) spans the larger image
    side: ``f_px = lens / sensor_width * max(width, height)``; the principal point is the
    image centre; pixels are 0-based with the centre of pixel (row i, column j) at
    ``(u, v) = (j, i)``, so the centre of the image is ``((width - 1) / 2, (height - 1) / 2)``.
Convention: ShapeNet's aligned models (front +X, +Y up in the OBJ) seen by this camera at
    ``(azimuth, elevation, -theta, d)`` are the Pascal3D+ camera's view at ``(azimuth, elevation,
    theta, d)`` of the same model in the Pascal3D+ CAD frame, ``X_obj = OBJ_FROM_PASCAL3D X_cad``:
    hence Render-for-CNN's file names write ``(-theta) mod 360``.
Convention: :meth:`CameraPose.object_to_camera` gives ``(R, t)`` in posepipe's camera frame
    (x right, y down, z forward; :mod:`posepipe.geometry.camera`): ``X_cam = R X_obj + t``
    with ``R = diag(1, -1, -1) R_q^T B`` (B = :data:`BLENDER_FROM_OBJ`) and
    ``t = -diag(1, -1, -1) R_q^T C``, C the camera's location.

What ``blank.blend`` holds (read from the file's DNA: Camera ``CACamera``, Scene ``SCScene``):
lens 35 mm, sensor 32 x 18 mm, sensor fit AUTO, perspective, no shift, clip 0.1-100; no parent,
constraints or delta transforms on the camera object, unit scale; render 1920 x 1080 at 50 %
(960 x 540), 8 anti-aliasing samples (Mitchell-Netravali filter, size 1.0), colour management
on with view transform Default on an sRGB display. docs/synth.md says how it was read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.so3 import quat_to_rotmat

# OBJ (x, y, z) -> Blender world (x, -z, y): Blender's default OBJ import axes
BLENDER_FROM_OBJ = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# Pascal3D+ CAD frame (front -Y, +Z up) -> ShapeNet's aligned OBJ frame (front +X, +Y up): the frame
# in which Render-for-CNN's camera at (azimuth, elevation, -theta) is the Pascal3D+ camera at
# (azimuth, elevation, theta) (tested); OBJ = B^T P^T CAD with P: Blender world -> CAD
OBJ_FROM_PASCAL3D = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
# Blender camera frame (x right, y up, z backward) -> posepipe camera frame (x right, y down, z forward)
_FLIP_YZ = np.diag([1.0, -1.0, -1.0])
# the half turn about (0, 1, 1)/sqrt(2): a camera looking down world -Y with +Z up
_LOOK_MINUS_Y = np.array([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)])


def quaternion_product(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` (apply b first, then a). Convention: quaternion order
    (posepipe.geometry), scalar first."""
    aw, ax, ay, az = (float(x) for x in a)
    bw, bx, by, bz = (float(x) for x in b)
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def axis_angle_quaternion(axis, degrees: float) -> np.ndarray:
    """The unit quaternion of a rotation by ``degrees`` about ``axis`` (right-hand rule)."""
    axis = np.asarray(axis, dtype=np.float64)
    half = math.radians(float(degrees)) / 2.0
    return np.concatenate([[math.cos(half)], math.sin(half) * axis / np.linalg.norm(axis)])


def camera_location(azimuth: float, elevation: float, distance: float) -> np.ndarray:
    """Blender world position at ``(azimuth, elevation, distance)`` (degrees, degrees, model
    units) around the origin: the camera's and Render-for-CNN's point lights' placement."""
    az, el = math.radians(float(azimuth)), math.radians(float(elevation))
    return float(distance) * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])


def look_quaternion(location) -> np.ndarray:
    """The orientation of a camera at ``location`` looking at the origin with world +Z up
    (``camPosToQuaternion``): ``Rz(yaw) Rx(roll) Q0``.

    The script's yaw is ``acos(y / r_xy)``, replaced by ``360 - yaw`` when ``x > 0``, i.e.
    ``atan2(-x, y)`` mod 360; its roll is ``acos`` of the cosine of the elevation, negated below
    the horizon, i.e. the elevation itself. A camera straight above or below the origin
    (``x = y = 0``) has no defined yaw: refused.
    """
    x, y, z = (float(c) for c in location)
    r = math.sqrt(x * x + y * y + z * z)
    r_xy = math.hypot(x, y)
    if r == 0.0 or r_xy <= 1e-12 * r:
        raise InputError("a camera on the vertical axis (elevation +-90) has no defined orientation in "
                         "Render-for-CNN's placement; use an elevation inside (-90, 90)")
    yaw = math.degrees(math.atan2(-x, y)) % 360.0
    roll = math.degrees(math.atan2(z, r_xy))
    q = quaternion_product(axis_angle_quaternion([0.0, 0.0, 1.0], yaw), axis_angle_quaternion([1.0, 0.0, 0.0], roll))
    return quaternion_product(q, _LOOK_MINUS_Y)


def tilt_quaternion(location, theta: float) -> np.ndarray:
    """The in-plane rotation ``camRotQuaternion``: ``theta`` degrees about the unit vector
    from the origin toward the camera (right-hand rule), applied after :func:`look_quaternion`."""
    return axis_angle_quaternion(np.asarray(location, dtype=np.float64), theta)


@dataclass(frozen=True)
class CameraPose:
    """A Blender camera's placement: ``location`` (world, model units) and
    ``quaternion`` (camera to world, ``(w, x, y, z)``)."""

    location: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]

    def world_rotation(self) -> np.ndarray:
        """The camera-to-world rotation matrix of :attr:`quaternion` (columns: the camera's
        +X (right), +Y (up) and +Z (backward) axes in the world)."""
        return quat_to_rotmat(np.asarray(self.quaternion, dtype=np.float64))

    def object_to_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R, t)`` with ``X_cam = R X_obj + t`` for OBJ-frame points, posepipe's camera
        frame (x right, y down, z forward)."""
        world_to_camera = _FLIP_YZ @ self.world_rotation().T
        rot = world_to_camera @ BLENDER_FROM_OBJ
        return rot, -world_to_camera @ np.asarray(self.location, dtype=np.float64)

    def world_to_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R, t)`` with ``X_cam = R X_world + t`` for Blender world points (e.g. lights)."""
        world_to_camera = _FLIP_YZ @ self.world_rotation().T
        return world_to_camera, -world_to_camera @ np.asarray(self.location, dtype=np.float64)


def camera_pose(azimuth: float, elevation: float, theta: float, distance: float) -> CameraPose:
    """Render-for-CNN's camera for one view (degrees, degrees, degrees, model units): at
    :func:`camera_location`, oriented by ``tilt(theta) * look``."""
    if not float(distance) > 0.0:
        raise InputError(f"camera distance must be positive, got {distance}")
    loc = camera_location(azimuth, elevation, distance)
    q = quaternion_product(tilt_quaternion(loc, theta), look_quaternion(loc))
    return CameraPose(tuple(float(c) for c in loc), tuple(float(c) for c in q))  # type: ignore[arg-type]


@dataclass(frozen=True)
class BlenderCamera:
    """A Blender perspective camera and its render size (defaults: ``blank.blend``'s)."""

    lens_mm: float = 35.0
    sensor_width_mm: float = 32.0
    sensor_height_mm: float = 18.0
    resolution_x: int = 1920
    resolution_y: int = 1080
    resolution_percentage: int = 50

    @property
    def width(self) -> int:
        return int(self.resolution_x * self.resolution_percentage // 100)

    @property
    def height(self) -> int:
        return int(self.resolution_y * self.resolution_percentage // 100)

    @property
    def focal_pixels(self) -> float:
        """Sensor fit AUTO: the sensor width spans the larger side of the image."""
        return self.lens_mm / self.sensor_width_mm * max(self.width, self.height)

    @property
    def principal(self) -> tuple[float, float]:
        """The image centre in 0-based pixel coordinates."""
        return (self.width - 1) / 2.0, (self.height - 1) / 2.0

    def at_size(self, width: int, height: int) -> BlenderCamera:
        """The same lens and sensor rendering ``width x height`` pixels (100 %)."""
        if width <= 0 or height <= 0:
            raise InputError(f"render size must be positive, got {width} x {height}")
        return BlenderCamera(self.lens_mm, self.sensor_width_mm, self.sensor_height_mm, int(width), int(height), 100)

    def project(self, points_obj, pose: CameraPose) -> np.ndarray:
        """OBJ-frame points (N, 3) to 0-based pixels (N, 2) of this camera at ``pose``."""
        rot, t = pose.object_to_camera()
        cam = np.asarray(points_obj, dtype=np.float64).reshape(-1, 3) @ rot.T + t
        if np.any(cam[:, 2] <= 0):
            raise InputError("points behind the camera cannot be projected")
        cx, cy = self.principal
        f = self.focal_pixels
        return np.stack([f * cam[:, 0] / cam[:, 2] + cx, f * cam[:, 1] / cam[:, 2] + cy], 1)


RENDERFORCNN_CAMERA = BlenderCamera()
