"""SO(3) geometry for posepipe, in NumPy and in PyTorch.

Conventions used everywhere in posepipe (each function repeats the ones it needs):

Convention: rotation matrices act on column vectors, ``x_cam = R @ x_obj``.
Convention: angles of Pascal3D+ viewpoints (azimuth, elevation, theta) are in degrees;
    axis-angle vectors, geodesic distances and everything in torch are in radians.
Convention: ``camera`` (the default): the object-to-camera rotation of the official
    Pascal3D+ camera model (toolkit ``project_3d.m``),
    ``R = Rz(-theta) Rx(90 + elevation) Rz(-azimuth)``; camera x right, y down, z forward.
Convention: ``paper``: the target of the reference paper's code,
    ``R = Rz(theta) Rx(elevation) Rz(azimuth)``; it is not the camera rotation, kept to
    reproduce the paper's numbers.
Convention: ``Rz(a) = [[c,-s,0],[s,c,0],[0,0,1]]``, ``Rx(a) = [[1,0,0],[0,c,-s],[0,s,c]]``.
Convention: quaternions are scalar first, ``(w, x, y, z)``; ``q`` and ``-q`` are the same
    rotation; canonical quaternions have ``w >= 0``. (scipy's order is ``(x, y, z, w)``.)
Convention: axis-angle ``r = angle * axis`` with angle in [0, pi].
Convention: a horizontal image flip maps R to ``S R S`` with ``S = diag(-1, 1, 1)``, i.e.
    (azimuth, elevation, theta) to (-azimuth, elevation, -theta) in both conventions.

NumPy functions use scipy's :class:`~scipy.spatial.transform.Rotation` where it is correct;
the torch functions are written for finite gradients everywhere (angle 0, angle pi,
identical inputs) and are tested with ``torch.autograd.gradcheck``.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError, check_shape

CONVENTIONS = ("camera", "paper")
FLIP = np.diag([-1.0, 1.0, 1.0])


# --------------------------------------------------------------------------- numpy

def _check_convention(convention: str) -> None:
    if convention not in CONVENTIONS:
        raise InputError(f"unknown rotation convention {convention!r}; expected one of {CONVENTIONS}")


def rot_z(deg) -> np.ndarray:
    """Rotation about z by ``deg`` degrees, shape (..., 3, 3).

    Convention: ``Rz(a) = [[c,-s,0],[s,c,0],[0,0,1]]``, degrees.
    """
    a = np.deg2rad(np.asarray(deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_x(deg) -> np.ndarray:
    """Rotation about x by ``deg`` degrees, shape (..., 3, 3).

    Convention: ``Rx(a) = [[1,0,0],[0,c,-s],[0,s,c]]``, degrees.
    """
    a = np.deg2rad(np.asarray(deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def viewpoint_to_rotmat(azimuth, elevation, theta, convention: str = "camera") -> np.ndarray:
    """Pascal3D+ viewpoint angles to a rotation matrix, shape (..., 3, 3).

    Convention: degrees in; ``camera``: ``Rz(-theta) Rx(90 + elevation) Rz(-azimuth)``
        (object-to-camera, official camera model); ``paper``: ``Rz(theta) Rx(elevation) Rz(azimuth)``.
    """
    _check_convention(convention)
    az, el, th = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (azimuth, elevation, theta)))
    if convention == "camera":
        return rot_z(-th) @ rot_x(90.0 + el) @ rot_z(-az)
    return rot_z(th) @ rot_x(el) @ rot_z(az)


def rotmat_to_viewpoint(rotmat, convention: str = "camera") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`viewpoint_to_rotmat`: (azimuth, elevation, theta) in degrees.

    Convention: azimuth in [0, 360), theta in (-180, 180]; ``camera``: elevation in
        [-90, 90]; ``paper``: elevation in [0, 180] (the triple (az + 180, -el, theta + 180)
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
    """Wrap angles to (-180, 180] degrees."""
    d = np.mod(np.asarray(deg, dtype=np.float64) + 180.0, 360.0) - 180.0
    return np.where(d == -180.0, 180.0, d)


def rotvec_to_rotmat(rotvec) -> np.ndarray:
    """Exponential map, axis-angle (..., 3) to rotation matrix (..., 3, 3).

    Convention: radians; ``r = angle * axis``.
    """
    rotvec = np.asarray(rotvec, dtype=np.float64)
    check_shape("rotvec", rotvec, (3,))
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(rotvec.shape[:-1] + (3, 3))


def rotmat_to_rotvec(rotmat) -> np.ndarray:
    """Logarithm map, rotation matrix (..., 3, 3) to axis-angle (..., 3), angle in [0, pi].

    Convention: radians. At angle pi both ``r`` and ``-r`` are valid; the result is one of them
    (never the zero vector).
    """
    rotmat = np.asarray(rotmat, dtype=np.float64)
    check_shape("rotmat", rotmat, (3, 3))
    return Rotation.from_matrix(rotmat.reshape(-1, 3, 3)).as_rotvec().reshape(rotmat.shape[:-2] + (3,))


def rotmat_to_quat(rotmat) -> np.ndarray:
    """Rotation matrix (..., 3, 3) to canonical unit quaternion (..., 4).

    Convention: scalar first ``(w, x, y, z)``, ``w >= 0``.
    """
    rotmat = np.asarray(rotmat, dtype=np.float64)
    check_shape("rotmat", rotmat, (3, 3))
    xyzw = Rotation.from_matrix(rotmat.reshape(-1, 3, 3)).as_quat()
    return canonical_quat(xyzw[:, [3, 0, 1, 2]]).reshape(rotmat.shape[:-2] + (4,))


def quat_to_rotmat(quat) -> np.ndarray:
    """Quaternion (..., 4), not necessarily unit, to rotation matrix (..., 3, 3).

    Convention: scalar first ``(w, x, y, z)``; q and -q give the same matrix.
    """
    quat = np.asarray(quat, dtype=np.float64)
    check_shape("quat", quat, (4,))
    xyzw = quat.reshape(-1, 4)[:, [1, 2, 3, 0]]
    return Rotation.from_quat(xyzw).as_matrix().reshape(quat.shape[:-1] + (3, 3))


def canonical_quat(quat) -> np.ndarray:
    """Unit quaternion on the hemisphere ``w >= 0`` (ties at w = 0 broken by the first
    nonzero of x, y, z being positive).

    Convention: scalar first ``(w, x, y, z)``.
    """
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    lead = np.where(np.abs(q[..., 0]) > 1e-12, q[..., 0],
                    np.where(np.abs(q[..., 1]) > 1e-12, q[..., 1],
                             np.where(np.abs(q[..., 2]) > 1e-12, q[..., 2], q[..., 3])))
    return np.where((lead < 0)[..., None], -q, q)


def quat_to_rotvec(quat) -> np.ndarray:
    """Quaternion (..., 4) to axis-angle (..., 3). Convention: ``(w, x, y, z)``, radians."""
    return rotmat_to_rotvec(quat_to_rotmat(quat))


def rotvec_to_quat(rotvec) -> np.ndarray:
    """Axis-angle (..., 3) to canonical quaternion (..., 4). Convention: radians, ``(w, x, y, z)``."""
    return rotmat_to_quat(rotvec_to_rotmat(rotvec))


def geodesic_distance(rotmat_a, rotmat_b) -> np.ndarray:
    """Geodesic angle ``arccos((tr(A^T B) - 1) / 2)`` in radians, in [0, pi], shape (...).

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

    Convention: ``(w, x, y, z)``; q and -q are the same rotation.
    """
    qa = np.asarray(quat_a, dtype=np.float64)
    qb = np.asarray(quat_b, dtype=np.float64)
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    qb = qb / np.linalg.norm(qb, axis=-1, keepdims=True)
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(qa * qb, axis=-1)), 0.0, 1.0))


def flip_rotmat(rotmat) -> np.ndarray:
    """Rotation of the horizontally flipped image: ``S R S`` with ``S = diag(-1, 1, 1)``."""
    rotmat = np.asarray(rotmat, dtype=np.float64)
    return FLIP @ rotmat @ FLIP


def flip_viewpoint(azimuth, elevation, theta):
    """Viewpoint of the horizontally flipped image: (-azimuth mod 360, elevation, -theta), degrees."""
    return np.mod(-np.asarray(azimuth, dtype=np.float64), 360.0), np.asarray(elevation, dtype=np.float64), \
        wrap_degrees(-np.asarray(theta, dtype=np.float64))


def flip_rotvec(rotvec) -> np.ndarray:
    """Axis-angle of ``S R S``: ``(x, -y, -z)`` (S is a reflection, det S = -1)."""
    r = np.array(rotvec, dtype=np.float64)
    r[..., 1:] *= -1.0
    return r


def flip_quat(quat) -> np.ndarray:
    """Quaternion of ``S R S``: ``(w, x, -y, -z)``. Convention: ``(w, x, y, z)``."""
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


# --------------------------------------------------------------------------- torch
# Imported lazily so that data stages do not pay for importing torch.

def _torch():
    import torch
    return torch


_SMALL = 1e-4  # below this angle (radians) the series expansions are used


def _safe_norm(x, dim=-1, eps=1e-12):
    """Euclidean norm whose gradient is 0 (not NaN) at x = 0."""
    torch = _torch()
    sq = (x * x).sum(dim)
    nonzero = sq > eps * eps
    safe_sq = torch.where(nonzero, sq, torch.ones_like(sq))
    return torch.where(nonzero, torch.sqrt(safe_sq), torch.zeros_like(sq))


def _skew(v):
    torch = _torch()
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2)


def torch_rotvec_to_rotmat(rotvec):
    """Exponential map in torch, (..., 3) -> (..., 3, 3), finite gradients at angle 0.

    Convention: radians, ``r = angle * axis``; Rodrigues' formula with Taylor series
    for angles under 1e-4.
    """
    torch = _torch()
    check_shape("rotvec", rotvec, (3,))
    sq = (rotvec * rotvec).sum(-1)
    small = sq < _SMALL * _SMALL
    safe_sq = torch.where(small, torch.ones_like(sq), sq)
    angle = torch.sqrt(safe_sq)
    a = torch.where(small, 1.0 - sq / 6.0 + sq * sq / 120.0, torch.sin(angle) / angle)
    b = torch.where(small, 0.5 - sq / 24.0 + sq * sq / 720.0, (1.0 - torch.cos(angle)) / safe_sq)
    k = _skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def torch_rotvec_to_quat(rotvec):
    """Axis-angle (..., 3) to unit quaternion (..., 4), finite gradients at angle 0.

    Convention: radians; quaternion ``(w, x, y, z)`` with ``w = cos(angle / 2) >= 0`` for
    angles in [0, pi].
    """
    torch = _torch()
    check_shape("rotvec", rotvec, (3,))
    sq = (rotvec * rotvec).sum(-1)
    small = sq < _SMALL * _SMALL
    safe_sq = torch.where(small, torch.ones_like(sq), sq)
    angle = torch.sqrt(safe_sq)
    half_sinc = torch.where(small, 0.5 - sq / 48.0, torch.sin(angle / 2.0) / angle)
    w = torch.where(small, 1.0 - sq / 8.0, torch.cos(angle / 2.0))
    return torch.cat([w[..., None], half_sinc[..., None] * rotvec], -1)


def torch_quat_to_rotvec(quat):
    """Unit quaternion (..., 4) to axis-angle (..., 3) with angle in [0, pi].

    Convention: ``(w, x, y, z)``; q and -q give the same result. Finite gradients at angle 0
    (series) and at angle pi.
    """
    torch = _torch()
    check_shape("quat", quat, (4,))
    quat = quat / _safe_norm(quat)[..., None]
    sign = torch.where(quat[..., :1] < 0, -torch.ones_like(quat[..., :1]), torch.ones_like(quat[..., :1]))
    q = quat * sign
    w, v = q[..., 0], q[..., 1:]
    vn = _safe_norm(v)
    small = vn < _SMALL
    safe_vn = torch.where(small, torch.ones_like(vn), vn)
    angle = 2.0 * torch.atan2(vn, w)
    # angle / |v| = 2 atan(|v| / w) / |v| -> 2 / w (1 - |v|^2 / (3 w^2)) as |v| -> 0 (w ~ 1 there)
    ratio = torch.where(small, 2.0 / w * (1.0 - vn * vn / (3.0 * w * w)), angle / safe_vn)
    return ratio[..., None] * v


def torch_quat_to_rotmat(quat):
    """Quaternion (..., 4), normalised here, to rotation matrix (..., 3, 3).

    Convention: ``(w, x, y, z)``.
    """
    torch = _torch()
    check_shape("quat", quat, (4,))
    q = quat / _safe_norm(quat)[..., None]
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def torch_rotmat_to_quat(rotmat):
    """Rotation matrix (..., 3, 3) to canonical unit quaternion (..., 4), w >= 0.

    Convention: ``(w, x, y, z)``. Uses the numerically best of the four Shepperd branches
    per element, so it is accurate (and has finite gradients) at angle 0 and pi.
    """
    torch = _torch()
    check_shape("rotmat", rotmat, (3, 3))
    m = rotmat
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cands = torch.stack([tr, m00, m11, m22], -1)
    best = cands.argmax(-1)

    def root(x):
        return torch.sqrt(torch.clamp(x, min=1e-12))

    s0 = 2.0 * root(1.0 + tr)
    q0 = torch.stack([s0 / 4, (m[..., 2, 1] - m[..., 1, 2]) / s0, (m[..., 0, 2] - m[..., 2, 0]) / s0,
                      (m[..., 1, 0] - m[..., 0, 1]) / s0], -1)
    s1 = 2.0 * root(1.0 + m00 - m11 - m22)
    q1 = torch.stack([(m[..., 2, 1] - m[..., 1, 2]) / s1, s1 / 4, (m[..., 0, 1] + m[..., 1, 0]) / s1,
                      (m[..., 0, 2] + m[..., 2, 0]) / s1], -1)
    s2 = 2.0 * root(1.0 - m00 + m11 - m22)
    q2 = torch.stack([(m[..., 0, 2] - m[..., 2, 0]) / s2, (m[..., 0, 1] + m[..., 1, 0]) / s2, s2 / 4,
                      (m[..., 1, 2] + m[..., 2, 1]) / s2], -1)
    s3 = 2.0 * root(1.0 - m00 - m11 + m22)
    q3 = torch.stack([(m[..., 1, 0] - m[..., 0, 1]) / s3, (m[..., 0, 2] + m[..., 2, 0]) / s3,
                      (m[..., 1, 2] + m[..., 2, 1]) / s3, s3 / 4], -1)
    q = torch.stack([q0, q1, q2, q3], -2)
    q = torch.gather(q, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / _safe_norm(q)[..., None]
    return torch.where(q[..., :1] < 0, -q, q)


def torch_rotmat_to_rotvec(rotmat):
    """Logarithm map in torch, (..., 3, 3) -> (..., 3), angle in [0, pi].

    Convention: radians. Through the quaternion, so finite gradients at 0 and pi.
    """
    return torch_quat_to_rotvec(torch_rotmat_to_quat(rotmat))


def torch_quat_geodesic(quat_a, quat_b):
    """Geodesic angle in radians between quaternions (not necessarily unit), shape (...).

    Convention: ``(w, x, y, z)``; q and -q are the same rotation. Equal to
    ``2 arccos(|<qa, qb>|)``, computed as ``4 atan2(min(|qa-qb|, |qa+qb|), max(...))`` on
    the normalised quaternions: finite gradients at angle 0 (identical inputs) and pi.
    """
    torch = _torch()
    qa = quat_a / _safe_norm(quat_a)[..., None]
    qb = quat_b / _safe_norm(quat_b)[..., None]
    minus = _safe_norm(qa - qb)
    plus = _safe_norm(qa + qb)
    return 4.0 * torch.atan2(torch.minimum(minus, plus), torch.maximum(minus, plus))


def torch_rotvec_geodesic(rotvec_a, rotvec_b):
    """Geodesic angle in radians between the rotations of two axis-angle vectors, shape (...).

    Convention: radians. The geodesic loss ``L_R`` of the paper for axis-angle outputs.
    """
    return torch_quat_geodesic(torch_rotvec_to_quat(rotvec_a), torch_rotvec_to_quat(rotvec_b))


def torch_rotmat_geodesic(rotmat_a, rotmat_b):
    """Geodesic angle ``arccos((tr(A^T B) - 1) / 2)`` in radians, via atan2 (finite gradients)."""
    torch = _torch()
    m = rotmat_a.transpose(-1, -2) @ rotmat_b
    cos = (m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2] - 1.0) / 2.0
    vee = torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    return torch.atan2(_safe_norm(vee) / 2.0, cos)
