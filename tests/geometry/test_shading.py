"""Blender Internal's shading formulas (posepipe.geometry.shading) on simple geometry, and the
textured ray-cast render (render_view) against values computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from posepipe.geometry.blender_camera import BLENDER_FROM_OBJ, camera_pose
from posepipe.geometry.render import RayScene, render_view, sample_texture
from posepipe.geometry.shading import (
    LAMP_DISTANCE,
    Lighting,
    PointLight,
    cooktorr_specular,
    falloff,
    shade,
    srgb_decode,
    srgb_encode,
)
from posepipe.geometry.textured_mesh import Material, TexturedMesh

UP = np.array([[0.0, 0.0, 1.0]])


def plane_shade(light: PointLight | None, environment=0.0, kd=(0.5, 0.5, 0.5), ks=(0.0, 0.0, 0.0), viewer=UP,
                hardness=50.0, spec_intensity=0.5):
    """The colour of the point (0, 0, 0) of the plane z = 0 (normal +Z)."""
    lights = (light,) if light else ()
    return shade(np.zeros((1, 3)), UP, viewer, np.array([kd]), np.array([0.8]), np.array([ks]),
                 np.array([spec_intensity]), np.array([hardness]), np.array([1.0]), Lighting(environment, lights))[0]


def test_lambert_cosine_law_and_distance_falloff():
    d = 10.0
    straight = plane_shade(PointLight((0, 0, d), 1.0))
    assert straight == pytest.approx(0.8 * 0.5 * LAMP_DISTANCE / (LAMP_DISTANCE + d * d) * np.ones(3))
    for angle in (30.0, 60.0, 85.0):
        a = np.radians(angle)
        tilted = plane_shade(PointLight((d * np.sin(a), 0, d * np.cos(a)), 1.0))
        assert tilted == pytest.approx(straight * np.cos(a))
    behind = plane_shade(PointLight((0, 0, -d), 1.0))
    assert np.all(behind == 0)
    assert falloff(0.0) == 1.0 and falloff(5.0) == pytest.approx(25 / 50)


def test_energy_is_linear_and_lights_add():
    one = plane_shade(PointLight((1, 2, 8), 1.0))
    assert plane_shade(PointLight((1, 2, 8), 3.5)) == pytest.approx(3.5 * one)
    both = shade(np.zeros((1, 3)), UP, UP, np.array([[0.5] * 3]), np.array([0.8]), np.zeros((1, 3)), np.array([0.5]),
                 np.array([50.0]), np.array([1.0]),
                 Lighting(0.0, (PointLight((1, 2, 8), 1.0), PointLight((-3, 0, 4), 2.0))))[0]
    assert both == pytest.approx(one + plane_shade(PointLight((-3, 0, 4), 2.0)))


def test_negative_energy_takes_light_away_down_to_black():
    positive = plane_shade(PointLight((0, 0, 5), 1.0))
    lights = (PointLight((0, 0, 5), 1.0), PointLight((0, 0, 5), -0.4))
    got = shade(np.zeros((1, 3)), UP, UP, np.array([[0.5] * 3]), np.array([0.8]), np.zeros((1, 3)), np.array([0.5]),
                np.array([50.0]), np.array([1.0]), Lighting(0.0, lights))[0]
    assert got == pytest.approx(0.6 * positive)
    assert np.all(plane_shade(PointLight((0, 0, 5), -1.0)) == 0)


def test_environment_light_adds_energy_times_albedo():
    got = plane_shade(None, environment=0.7, kd=(0.2, 0.4, 1.0))
    assert got == pytest.approx(0.7 * 0.8 * np.array([0.2, 0.4, 1.0]))


def test_cooktorr_specular_peak_and_hardness():
    """Mirror direction: n.h = 1, so the term is 1 / (0.1 + n.v); off the mirror it falls as (n.h)^hard."""
    v = np.array([[np.sin(0.5), 0, np.cos(0.5)]])
    l_mirror = np.array([[-np.sin(0.5), 0, np.cos(0.5)]])
    assert cooktorr_specular(UP, l_mirror, v, 50)[0] == pytest.approx(1 / (0.1 + np.cos(0.5)))
    l_off = np.array([[-np.sin(0.7), 0, np.cos(0.7)]])
    nh = np.cos(0.1)  # the half vector is 0.1 rad off the normal
    assert cooktorr_specular(UP, l_off, v, 50)[0] == pytest.approx(nh ** 50 / (0.1 + np.cos(0.5)))
    # in the shading: k_s * E * F(d) * S * Ks
    d = 6.0
    got = plane_shade(PointLight(tuple(d * l_mirror[0]), 2.0), kd=(0, 0, 0), ks=(1.0, 0.5, 0.25), viewer=v)
    assert got == pytest.approx(0.5 * 2.0 * falloff(d) / (0.1 + np.cos(0.5)) * np.array([1.0, 0.5, 0.25]))


def test_srgb_round_trip_and_known_values():
    x = np.linspace(0, 1, 101)
    assert srgb_decode(srgb_encode(x)) == pytest.approx(x)
    assert srgb_encode(0.5) == pytest.approx(0.735356, abs=1e-6)
    assert srgb_encode(2.0) == pytest.approx(1.0) and srgb_encode(-1.0) == 0.0


def test_bilinear_texture_lookup_and_repeat():
    tex = np.array([[[0.0], [1.0]], [[2.0], [3.0]]])  # rows top to bottom
    centres = np.array([[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25]])
    assert sample_texture(tex, centres)[:, 0] == pytest.approx([0, 1, 2, 3])
    assert sample_texture(tex, np.array([[0.5, 0.75]]))[0, 0] == pytest.approx(0.5)
    assert sample_texture(tex, centres + [2.0, -3.0])[:, 0] == pytest.approx([0, 1, 2, 3])  # repeat
    assert sample_texture(tex, np.array([[0.0, 0.75]]))[0, 0] == pytest.approx(0.5)  # wraps to the other edge


def quad(size=1.0, uv_scale=1.0):
    """A unit square in the OBJ plane y = 0 (Blender's ground plane z = 0), wound toward OBJ +Y (up)."""
    s = size / 2
    v = np.array([[-s, 0, s], [s, 0, s], [s, 0, -s], [-s, 0, -s]])  # OBJ frame: x right, -z away
    f = np.array([[0, 1, 2], [0, 2, 3]])
    corner_uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) * uv_scale
    return v, f, corner_uv[f].astype(np.float64)


def top_view(distance=3.0):
    """Looking straight down would be the vertical axis; 89 degrees of elevation is close enough."""
    return camera_pose(0.0, 89.0, 0.0, distance)


def test_textured_quad_shows_its_texels_under_environment_light():
    v, f, uv = quad()
    tex = np.zeros((2, 2, 3), np.uint8)
    tex[0, 0], tex[0, 1], tex[1, 0], tex[1, 1] = (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255)
    tex = tex.repeat(2, axis=0).repeat(2, axis=1)  # 2 x 2 texels a colour: bilinear is exact at block centres
    mesh = TexturedMesh(v, f, [0, 0], uv, (Material("checker", texture=tex),))
    img = render_view(mesh, top_view(), Lighting(1.0), width=200, height=200)
    # each texel's linear colour times k_d = 0.8 under environment energy 1, then sRGB
    expect = {k: np.round(srgb_encode(0.8 * srgb_decode(np.array(c) / 255)) * 255) for k, c in
              {"tl": (255, 0, 0), "tr": (0, 255, 0), "bl": (0, 0, 255), "br": (255, 255, 255)}.items()}
    # find where the quad's texel centres land: project OBJ points of the texel centres
    from posepipe.geometry.blender_camera import RENDERFORCNN_CAMERA
    cam = RENDERFORCNN_CAMERA.at_size(200, 200)
    # texel (row 0, col 0) is at uv (0.25, 0.75): corners 0..3 have uv (0,0),(1,0),(1,1),(0,1)
    centres = {"tl": (0.25, 0.75), "tr": (0.75, 0.75), "bl": (0.25, 0.25), "br": (0.75, 0.25)}
    for key, (u, w) in centres.items():
        p = np.array([-0.5 + u, 0.0, 0.5 - w])  # bilinear in the quad: x = -0.5 + u, z = 0.5 - v
        col, row = np.round(cam.project([p], top_view())[0]).astype(int)
        assert tuple(img[row, col, :3]) == tuple(expect[key].astype(np.uint8)), key
        assert img[row, col, 3] == 255
    assert img[0, 0, 3] == 0 and tuple(img[0, 0, :3]) == (0, 0, 0)


def test_untextured_material_is_its_kd_colour_and_renders_are_deterministic():
    v, f, uv = quad()
    mesh = TexturedMesh(v, f, [0, 0], np.full_like(uv, np.nan), (Material("kd", kd=(0.2, 0.5, 0.9)),))
    lighting = Lighting(0.5, (PointLight((2.0, -1.0, 6.0), 3.0), PointLight((-4.0, 2.0, 3.0), 1.5)))
    a = render_view(mesh, top_view(), lighting, width=120, height=90)
    b = render_view(RayScene(mesh), top_view(), lighting, width=120, height=90)
    assert a.tobytes() == b.tobytes()
    env_only = render_view(mesh, top_view(), Lighting(1.0), width=120, height=90)
    centre = env_only[45, 60]
    assert tuple(centre[:3]) == tuple(np.round(srgb_encode(0.8 * np.array([0.2, 0.5, 0.9])) * 255).astype(np.uint8))


def test_the_face_toward_the_camera_of_a_reversed_twin_pair_is_seen():
    """ShapeNet's two-sided surfaces: the same triangle twice, wound both ways, in two materials."""
    v, f, uv = quad()
    nan = np.full((4, 3, 2), np.nan)
    mats = (Material("up", kd=(1.0, 0.0, 0.0)), Material("down", kd=(0.0, 0.0, 1.0)))
    # quad()'s faces are wound counterclockwise seen from OBJ +Y (Blender +Z, above)
    normal = np.cross(*(BLENDER_FROM_OBJ @ (v[f[0, 1]] - v[f[0, 0]]), BLENDER_FROM_OBJ @ (v[f[0, 2]] - v[f[0, 0]])))
    assert normal[2] > 0
    up, down = f, f[:, ::-1]
    # (faces in file order, the colour seen from above, from below): whichever comes first
    for faces, above_colour, below_colour in ((np.concatenate([up, down]), 0, 2), (np.concatenate([down, up]), 2, 0)):
        mesh = TexturedMesh(v, faces, [0, 0, 1, 1], nan, mats)  # the first two faces red, the others blue
        above = render_view(mesh, top_view(), Lighting(1.0), width=60, height=60)[30, 30]
        below = render_view(mesh, camera_pose(0.0, -89.0, 0.0, 3.0), Lighting(1.0), width=60, height=60)[30, 30]
        assert above[above_colour] > 0 and above[2 - above_colour] == 0
        assert below[below_colour] > 0 and below[2 - below_colour] == 0


def test_supersampling_gives_partial_alpha_on_edges_only():
    v, f, uv = quad()
    mesh = TexturedMesh.plain(v, f)
    img = render_view(mesh, top_view(), Lighting(1.0), width=100, height=100, supersample=3)
    alpha = img[..., 3]
    assert alpha[50, 50] == 255 and alpha[0, 0] == 0
    partial = (alpha > 0) & (alpha < 255)
    assert 0 < partial.sum() < 4 * 60
