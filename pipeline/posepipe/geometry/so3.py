"""SO(3) geometry for posepipe in NumPy; :mod:`posepipe.geometry.so3_torch` has the same maps,
under the same names, in PyTorch.

Convention: column vectors, units, elementary, camera, paper, flip, quaternion order,
    axis-angle (posepipe.geometry: each is written out there once).

The functions use scipy's :class:`~scipy.spatial.transform.Rotation` where it is correct.
Geodesic distances are named ``<repr>_geodesic_distance`` (``rotmat_``, ``quat_``, ``rotvec_``),
in radians, in [0, pi].
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError, check_shape
from posepipe.names import CONVENTIONS, convention_suffix

FLIP = np.diag([-1.0, 1.0, 1.0])


# --------------------------------------------------------------------------- numpy

def _check_convention(convention: str) -> None:
    if convention not in CONVENTIONS:
        raise InputError(f"unknown rotation convention {convention!r}; expected one of {CONVENTIONS}")


def rot_z(deg) -> np.ndarray:
    """Rotation about z by ``deg`` degrees, shape (..., 3, 3).

    Convention: elementary, units (posepipe.geometry); degrees.
    """
    a = np.deg2rad(np.asarray(deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    return _elementary(a.shape, ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


def rot_x(deg) -> np.ndarray:
    """Rotation about x by ``deg`` degrees, shape (..., 3, 3).

    Convention: elementary, units (posepipe.geometry); degrees.
    """
    a = np.deg2rad(np.asarray(deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    return _elementary(a.shape, ((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c)))


def _elementary(shape: tuple, rows) -> np.ndarray:
    """A (*shape, 3, 3) stack whose entry (i, j) is ``rows[i][j]`` (an array of ``shape`` or a
    constant), written in place: the same values as stacking them, without numpy's stacks."""
    out = np.empty(shape + (3, 3))
    for i, row in enumerate(rows):
        for j, value in enumerate(row):
            out[..., i, j] = value
    return out


def viewpoint_to_rotmat(azimuth, elevation, theta, convention: str = "camera") -> np.ndarray:
    """Pascal3D+ viewpoint angles to a rotation matrix, shape (..., 3, 3).

    Convention: camera or paper, by ``convention`` (posepipe.geometry); degrees in.
    """
    _check_convention(convention)
    az, el, th = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (azimuth, elevation, theta)))
    if convention == "camera":
        return rot_z(-th) @ rot_x(90.0 + el) @ rot_z(-az)
    return rot_z(th) @ rot_x(el) @ rot_z(az)


def rotmat_to_viewpoint(rotmat, convention: str = "camera") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`viewpoint_to_rotmat`: (azimuth, elevation, theta) in degrees.

    Convention: camera or paper (posepipe.geometry); degrees; azimuth in [0, 360), theta in
        (-180, 180]; ``camera``: elevation in [-90, 90]; ``paper``: elevation in [0, 180]
        (the triple (az + 180, -el, theta + 180)
        is the same rotation, so the sign of the paper's elevation is not recoverable).
        At gimbal lock (elevation = +-90 camera, 0 or 180 paper) azimuth takes all of the
        shared rotation and theta is 0.
    """
    _check_convention(convention)
    rotmat = np.asarray(rotmat, dtype=np.float64)
    check_shape("rotmat", rotmat, (3, 3))
    flat = rotmat.reshape(-1, 3, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock is handled as documented
        # intrinsic ZXZ: R = Rz(a) Rx(b) Rz(c)
        abc = Rotation.from_matrix(flat).as_euler("ZXZ", degrees=True)
    a, b, c = abc[:, 0], abc[:, 1], abc[:, 2]
    if convention == "camera":
        theta, elevation, azimuth = -a, b - 90.0, -c
    else:
        theta, elevation, azimuth = a, b, c
    # scipy puts the whole in-plane part into the first angle at gimbal lock; move it to azimuth
    locked = np.isclose(np.sin(np.deg2rad(b)), 0.0, atol=1e-9)
    if np.any(locked):
        sign = np.where(np.cos(np.deg2rad(b)) > 0, 1.0, -1.0)
        azimuth = np.where(locked, azimuth + sign * theta, azimuth)
        theta = np.where(locked, 0.0, theta)
    shape = rotmat.shape[:-2]
    return (
        np.mod(azimuth, 360.0).reshape(shape),
        elevation.reshape(shape),
        wrap_degrees(theta).reshape(shape),
    )


def wrap_degrees(deg) -> np.ndarray:
    """Wrap angles to (-180, 180]. Convention: degrees."""
    d = np.mod(np.asarray(deg, dtype=np.float64) + 180.0, 360.0) - 180.0
    return np.where(d == -180.0, 180.0, d)


def rotvec_to_rotmat(rotvec) -> np.ndarray:
    """Exponential map, axis-angle (..., 3) to rotation matrix (..., 3, 3).

    Convention: axis-angle (posepipe.geometry), radians.
    """
    rotvec = np.asarray(rotvec, dtype=np.float64)
    check_shape("rotvec", rotvec, (3,))
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(rotvec.shape[:-1] + (3, 3))


def rotmat_to_rotvec(rotmat) -> np.ndarray:
    """Logarithm map, rotation matrix (..., 3, 3) to axis-angle (..., 3), angle in [0, pi].

    Convention: axis-angle (posepipe.geometry), radians. At angle pi the result is one of
    ``r`` and ``-r`` (never the zero vector).
    """
    rotmat = np.asarray(rotmat, dtype=np.float64)
    check_shape("rotmat", rotmat, (3, 3))
    return Rotation.from_matrix(rotmat.reshape(-1, 3, 3)).as_rotvec().reshape(rotmat.shape[:-2] + (3,))


def rotmat_to_quat(rotmat) -> np.ndarray:
    """Rotation matrix (..., 3, 3) to canonical unit quaternion (..., 4).

    Convention: quaternion order (posepipe.geometry), canonical ``w >= 0``.
    """
    rotmat = np.asarray(rotmat, dtype=np.float64)
    check_shape("rotmat", rotmat, (3, 3))
    xyzw = Rotation.from_matrix(rotmat.reshape(-1, 3, 3)).as_quat()
    return canonical_quat(xyzw[:, [3, 0, 1, 2]]).reshape(rotmat.shape[:-2] + (4,))


def quat_to_rotmat(quat) -> np.ndarray:
    """Quaternion (..., 4), not necessarily unit, to rotation matrix (..., 3, 3).

    Convention: quaternion order (posepipe.geometry); q and -q give the same matrix.
    """
    quat = np.asarray(quat, dtype=np.float64)
    check_shape("quat", quat, (4,))
    xyzw = quat.reshape(-1, 4)[:, [1, 2, 3, 0]]
    return Rotation.from_quat(xyzw).as_matrix().reshape(quat.shape[:-1] + (3, 3))


def canonical_quat(quat) -> np.ndarray:
    """Unit quaternion on the hemisphere ``w >= 0`` (ties at w = 0 broken by the first
    nonzero of x, y, z being positive).

    Convention: quaternion order (posepipe.geometry).
    """
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    lead = np.where(np.abs(q[..., 0]) > 1e-12, q[..., 0],
                    np.where(np.abs(q[..., 1]) > 1e-12, q[..., 1],
                             np.where(np.abs(q[..., 2]) > 1e-12, q[..., 2], q[..., 3])))
    return np.where((lead < 0)[..., None], -q, q)


def quat_to_rotvec(quat) -> np.ndarray:
    """Quaternion (..., 4) to axis-angle (..., 3).

    Convention: quaternion order, axis-angle (posepipe.geometry); radians.
    """
    return rotmat_to_rotvec(quat_to_rotmat(quat))


def rotvec_to_quat(rotvec) -> np.ndarray:
    """Axis-angle (..., 3) to canonical quaternion (..., 4).

    Convention: axis-angle, quaternion order (posepipe.geometry); radians.
    """
    return rotmat_to_quat(rotvec_to_rotmat(rotvec))


def rotmat_geodesic_distance(rotmat_a, rotmat_b) -> np.ndarray:
    """Geodesic angle ``arccos((tr(A^T B) - 1) / 2)`` in radians, in [0, pi], shape (...).

    Convention: units (posepipe.geometry): radians.

    Computed as ``atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2)`` with ``M = A^T B``, which equals
    the arccos form and stays accurate near 0 and pi.
    """
    a = np.asarray(rotmat_a, dtype=np.float64)
    b = np.asarray(rotmat_b, dtype=np.float64)
    check_shape("rotmat_a", a, (3, 3))
    check_shape("rotmat_b", b, (3, 3))
    m = np.swapaxes(a, -1, -2) @ b
    cos = (np.trace(m, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    sin = np.linalg.norm(vee, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def quat_geodesic_distance(quat_a, quat_b) -> np.ndarray:
    """Geodesic angle ``2 arccos(|<qa, qb>|)`` in radians between unit quaternions.

    Convention: quaternion order (posepipe.geometry); q and -q are the same rotation.
    """
    qa = np.asarray(quat_a, dtype=np.float64)
    qb = np.asarray(quat_b, dtype=np.float64)
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    qb = qb / np.linalg.norm(qb, axis=-1, keepdims=True)
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(qa * qb, axis=-1)), 0.0, 1.0))


def rotvec_geodesic_distance(rotvec_a, rotvec_b) -> np.ndarray:
    """Geodesic angle in radians between the rotations of two axis-angle vectors, shape (...).

    Convention: axis-angle (posepipe.geometry); radians.
    """
    return rotmat_geodesic_distance(rotvec_to_rotmat(rotvec_a), rotvec_to_rotmat(rotvec_b))


def flip_rotmat(rotmat) -> np.ndarray:
    """Rotation of the horizontally flipped image: ``S R S``.

    Convention: flip (posepipe.geometry).
    """
    rotmat = np.asarray(rotmat, dtype=np.float64)
    return FLIP @ rotmat @ FLIP


def flip_viewpoint(azimuth, elevation, theta):
    """Viewpoint of the horizontally flipped image: (-azimuth mod 360, elevation, -theta).

    Convention: flip (posepipe.geometry); degrees.
    """
    return np.mod(-np.asarray(azimuth, dtype=np.float64), 360.0), np.asarray(elevation, dtype=np.float64), \
        wrap_degrees(-np.asarray(theta, dtype=np.float64))


def flip_rotvec(rotvec) -> np.ndarray:
    """Axis-angle of ``S R S``: ``(x, -y, -z)`` (S is a reflection, det S = -1).

    Convention: flip, axis-angle (posepipe.geometry).
    """
    r = np.array(rotvec, dtype=np.float64)
    r[..., 1:] *= -1.0
    return r


def flip_quat(quat) -> np.ndarray:
    """Quaternion of ``S R S``: ``(w, x, -y, -z)``.

    Convention: flip, quaternion order (posepipe.geometry).
    """
    q = np.array(quat, dtype=np.float64)
    q[..., 2:] *= -1.0
    return q


def rotmat_mean(rotmats, weights=None) -> np.ndarray:
    """Chordal L2 mean of rotations (..., N, 3, 3) -> (..., 3, 3): the weighted arithmetic mean
    projected back onto SO(3) by SVD (the rotation nearest in Frobenius norm)."""
    r = np.asarray(rotmats, dtype=np.float64)
    if weights is None:
        m = r.mean(axis=-3)
    else:
        w = np.asarray(weights, dtype=np.float64)
        m = np.einsum("...n,...nij->...ij", w, r) / w.sum(axis=-1)[..., None, None]
    return project_to_so3(m)


def project_to_so3(matrix) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to a 3 x 3 matrix, by SVD with det fixed to +1."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def rotations_in_both(rotation, convention: str) -> dict[str, np.ndarray]:
    """A predicted rotation in one convention to the angles and the rotation in both.

    Returns ``{"rotation": camera (N,3,3), "rotation_paper": (N,3,3), "azimuth", "elevation",
    "theta"}``. Convention: degrees; ``convention`` names the input's convention. From the
    paper's form the angles are those with elevation in [0, 180] (the paper's rotation does not
    tell the sign of the elevation: (az + 180, -el, theta + 180) is the same paper rotation),
    so a paper-convention model cannot express negative elevations in the camera convention.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    az, el, th = rotmat_to_viewpoint(rotation, convention)
    if convention == "camera":
        camera, paper = rotation, viewpoint_to_rotmat(az, el, th, "paper")
    else:
        camera, paper = viewpoint_to_rotmat(az, el, th, "camera"), rotation
    return {"rotation": camera, "rotation_paper": paper, "azimuth": az, "elevation": el, "theta": th}


def angles_to_both(azimuth, elevation, theta) -> dict[str, np.ndarray]:
    """Angles (degrees) to the rotations of both conventions, same keys as :func:`rotations_in_both`."""
    az, el, th = (np.asarray(v, dtype=np.float64) for v in (azimuth, elevation, theta))
    return {"rotation": viewpoint_to_rotmat(az, el, th, "camera"),
            "rotation_paper": viewpoint_to_rotmat(az, el, th, "paper"),
            "azimuth": np.mod(az, 360.0), "elevation": el, "theta": th}


def rotation_columns(camera, paper) -> dict[str, np.ndarray]:
    """The stored target columns of rotations (N, 3, 3) given in both conventions: ``rotation``,
    ``rotvec`` (axis-angle), ``quat`` (quaternion order) of the camera rotations, then the same
    names with the paper suffix (:func:`posepipe.names.convention_suffix`) of the paper ones."""
    out = {}
    for convention, rotation in zip(CONVENTIONS, (camera, paper)):
        suffix = convention_suffix(convention)
        out["rotation" + suffix] = rotation
        out["rotvec" + suffix] = rotmat_to_rotvec(rotation)
        out["quat" + suffix] = rotmat_to_quat(rotation)
    return out
