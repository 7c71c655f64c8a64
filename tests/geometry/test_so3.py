"""SO(3) geometry (posepipe.geometry.so3) against scipy's Rotation as the oracle."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from posepipe.geometry import so3 as g

N = 3000


def random_viewpoints(rng, n):
    return rng.uniform(0, 360, n), rng.uniform(-89, 89, n), rng.uniform(-179, 179, n)


def test_camera_convention_matches_scipy_euler():
    rng = np.random.default_rng(0)
    az, el, th = random_viewpoints(rng, N)
    ours = g.viewpoint_to_rotmat(az, el, th, "camera")
    # Rz(-theta) Rx(90 + el) Rz(-az) as intrinsic z-x-z Euler angles
    oracle = Rotation.from_euler("ZXZ", np.stack([-th, 90 + el, -az], 1), degrees=True).as_matrix()
    np.testing.assert_allclose(ours, oracle, atol=1e-12)


def test_paper_convention_matches_scipy_euler():
    rng = np.random.default_rng(1)
    az, el, th = random_viewpoints(rng, N)
    ours = g.viewpoint_to_rotmat(az, el, th, "paper")
    oracle = Rotation.from_euler("ZXZ", np.stack([th, el, az], 1), degrees=True).as_matrix()
    np.testing.assert_allclose(ours, oracle, atol=1e-12)


def test_elementary_rotations_are_the_readme_matrices():
    a = np.deg2rad(30.0)
    c, s = np.cos(a), np.sin(a)
    np.testing.assert_allclose(g.rot_z(30.0), [[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(g.rot_x(30.0), [[1, 0, 0], [0, c, -s], [0, s, c]])


def test_elementary_rotations_have_the_entries_of_their_stacked_definition_bit_for_bit():
    """rot_z and rot_x, written entry by entry, equal the matrices stacked from cos and sin (the
    jitter stage's stored bytes depend on it), for a scalar, a vector and a grid of angles; -0.0
    where sin is -0.0 included."""
    def stacked(deg, axis):
        a = np.deg2rad(np.asarray(deg, dtype=np.float64))
        c, s = np.cos(a), np.sin(a)
        z, o = np.zeros_like(a), np.ones_like(a)
        if axis == "z":
            rows = [[c, -s, z], [s, c, z], [z, z, o]]
        else:
            rows = [[o, z, z], [z, c, -s], [z, s, c]]
        return np.stack([np.stack(row, -1) for row in rows], -2)

    rng = np.random.default_rng(0)
    for deg in (37.5, 0.0, -0.0, 180.0, rng.uniform(-720, 720, 17), rng.uniform(-90, 90, (4, 5))):
        for axis, fn in (("z", g.rot_z), ("x", g.rot_x)):
            got, want = fn(deg), stacked(deg, axis)
            assert got.shape == want.shape and got.dtype == want.dtype
            assert got.tobytes() == want.tobytes()


@pytest.mark.parametrize("convention", ["camera", "paper"])
def test_viewpoint_round_trip(convention):
    rng = np.random.default_rng(2)
    az, el, th = random_viewpoints(rng, N)
    if convention == "paper":
        el = np.abs(el) + 0.5  # the paper's elevation sign is not recoverable (documented)
    r = g.viewpoint_to_rotmat(az, el, th, convention)
    az2, el2, th2 = g.rotmat_to_viewpoint(r, convention)
    np.testing.assert_allclose(az2, np.mod(az, 360), atol=1e-8)
    np.testing.assert_allclose(el2, el, atol=1e-8)
    np.testing.assert_allclose(th2, th, atol=1e-8)
    np.testing.assert_allclose(g.viewpoint_to_rotmat(az2, el2, th2, convention), r, atol=1e-10)


@pytest.mark.parametrize("convention", ["camera", "paper"])
def test_rotmat_to_viewpoint_any_rotation(rotations, convention):
    r = rotations.as_matrix()
    back = g.viewpoint_to_rotmat(*g.rotmat_to_viewpoint(r, convention), convention)
    np.testing.assert_allclose(back, r, atol=1e-9)


def test_gimbal_lock_is_handled():
    for el in (-90.0, 90.0):
        r = g.viewpoint_to_rotmat(40.0, el, 10.0)
        az2, el2, th2 = g.rotmat_to_viewpoint(r)
        assert th2 == 0.0
        np.testing.assert_allclose(g.viewpoint_to_rotmat(az2, el2, th2), r, atol=1e-9)


def test_paper_readme_example_distances():
    # ../shared/paper/README.md: (30,5,0) vs (0,5,30): 2.6 degrees in the paper's form, 44 in the camera's
    paper = np.rad2deg(g.rotmat_geodesic_distance(g.viewpoint_to_rotmat(30, 5, 0, "paper"),
                                           g.viewpoint_to_rotmat(0, 5, 30, "paper")))
    camera = np.rad2deg(g.rotmat_geodesic_distance(g.viewpoint_to_rotmat(30, 5, 0), g.viewpoint_to_rotmat(0, 5, 30)))
    assert paper == pytest.approx(2.6, abs=0.05)
    assert camera == pytest.approx(44, abs=0.5)


def test_rotvec_and_quat_against_scipy(rotations):
    r = rotations.as_matrix()
    np.testing.assert_allclose(g.rotvec_to_rotmat(rotations.as_rotvec()), r, atol=1e-12)
    np.testing.assert_allclose(g.rotvec_to_rotmat(g.rotmat_to_rotvec(r)), r, atol=1e-10)
    xyzw = rotations.as_quat()
    wxyz = xyzw[:, [3, 0, 1, 2]]
    q = g.rotmat_to_quat(r)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(q * wxyz, 1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rotmat(q), r, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rotmat(-q), r, atol=1e-12)
    np.testing.assert_allclose(g.rotvec_to_rotmat(g.quat_to_rotvec(q)), r, atol=1e-10)
    np.testing.assert_allclose(g.quat_to_rotmat(g.rotvec_to_quat(g.rotmat_to_rotvec(r))), r, atol=1e-10)


def test_log_at_pi_is_not_zero():
    for axis in np.eye(3):
        r = g.rotvec_to_rotmat(np.pi * axis)
        v = g.rotmat_to_rotvec(r)
        assert np.linalg.norm(v) == pytest.approx(np.pi)
        np.testing.assert_allclose(np.abs(v), np.pi * axis, atol=1e-9)


def test_geodesic_distance_against_scipy(rotations):
    a = rotations.as_matrix()
    b = Rotation.random(N, random_state=99).as_matrix()
    oracle = (Rotation.from_matrix(a).inv() * Rotation.from_matrix(b)).magnitude()
    np.testing.assert_allclose(g.rotmat_geodesic_distance(a, b), oracle, atol=1e-9)
    arccos = np.arccos(np.clip((np.trace(np.swapaxes(a, 1, 2) @ b, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(g.rotmat_geodesic_distance(a, b), arccos, atol=1e-6)
    np.testing.assert_allclose(g.quat_geodesic_distance(g.rotmat_to_quat(a), -g.rotmat_to_quat(b)), oracle,
                               atol=1e-6)
    np.testing.assert_allclose(g.rotvec_geodesic_distance(g.rotmat_to_rotvec(a), g.rotmat_to_rotvec(b)), oracle,
                               atol=1e-9)


def test_geodesic_distance_at_zero_and_pi():
    r = g.viewpoint_to_rotmat(10, 20, 30)
    assert g.rotmat_geodesic_distance(r, r) == pytest.approx(0.0, abs=1e-12)
    r_pi = r @ g.rotvec_to_rotmat([0, np.pi, 0])
    assert g.rotmat_geodesic_distance(r, r_pi) == pytest.approx(np.pi, abs=1e-12)


def test_flip_identities():
    rng = np.random.default_rng(3)
    az, el, th = random_viewpoints(rng, 500)
    for convention in ("camera", "paper"):
        r = g.viewpoint_to_rotmat(az, el, th, convention)
        flipped = g.viewpoint_to_rotmat(*g.flip_viewpoint(az, el, th), convention)
        np.testing.assert_allclose(g.flip_rotmat(r), flipped, atol=1e-12)
        np.testing.assert_allclose(g.flip_rotmat(g.flip_rotmat(r)), r, atol=1e-12)
        np.testing.assert_allclose(g.rotvec_to_rotmat(g.flip_rotvec(g.rotmat_to_rotvec(r))), flipped, atol=1e-9)
        np.testing.assert_allclose(g.quat_to_rotmat(g.flip_quat(g.rotmat_to_quat(r))), flipped, atol=1e-12)


def test_flip_matches_mirrored_projection():
    """Mirroring the image about the principal point equals rendering the mirrored pose of the mirrored object;
    for the x = 0 symmetric CAD frame, S R S is the rotation that projects X to the mirrored pixel of S X."""
    from posepipe.geometry.camera import Viewpoint, project_points

    rng = np.random.default_rng(4)
    pts = rng.uniform(-0.5, 0.5, (50, 3))
    vp = Viewpoint(40.0, 12.0, 7.0, 5.0, 1.0, 3000.0, 0.0, 0.0)
    uv = project_points(pts, vp)
    flipped_vp = vp.with_angles(*(float(x) for x in g.flip_viewpoint(40.0, 12.0, 7.0)))
    uv_flip = project_points(pts * np.array([-1, 1, 1]), flipped_vp)
    np.testing.assert_allclose(uv_flip, uv * np.array([-1, 1]), atol=1e-9)


def test_rotmat_mean_is_on_so3_and_exact_for_identical():
    r = Rotation.random(10, random_state=5).as_matrix()
    m = g.rotmat_mean(r)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m) == pytest.approx(1.0)
    np.testing.assert_allclose(g.rotmat_mean(np.repeat(r[:1], 4, 0)), r[0], atol=1e-12)


def test_shape_errors_are_typed():
    from posepipe.core.errors import ShapeError

    with pytest.raises(ShapeError):
        g.rotmat_to_rotvec(np.zeros((4, 3)))
    with pytest.raises(ShapeError):
        g.rotvec_to_rotmat(np.zeros((2, 4)))


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 360), st.floats(-89.9, 89.9), st.floats(-179.9, 179.9))
def test_property_camera_round_trip(az, el, th):
    r = g.viewpoint_to_rotmat(az, el, th)
    np.testing.assert_allclose(g.viewpoint_to_rotmat(*g.rotmat_to_viewpoint(r)), r, atol=1e-9)


# --------------------------------------------------------------------------- torch
