"""Blender Internal's default shading, as Render-for-CNN's renders use it (Blender 2.7x).

For a surface point P with unit shading normal n (turned toward the viewer), unit vector v
toward the viewer, material diffuse colour c (a texel or ``Kd``), diffuse intensity ``k_d``
(0.8), specular colour ``s`` (``Ks``), specular intensity ``k_s`` and hardness ``h``, the linear
colour is

    C = sum over point lights i of  E_i * F(d_i) * (k_d * max(n.l_i, 0) * c + k_s * S_i * s)
        + E_env * a * k_d * c

with l_i the unit vector from P to light i, d_i its distance, E_i its energy,
``F(d) = D / (D + d^2)`` Blender Internal's "inverse square" falloff with its default lamp
distance D = 25 (``lamp_get_visibility``, ``LA_FALLOFF_INVSQUARE``; a new lamp's default
falloff type and distance in 2.7x), ``S_i = (n.h)^hardness / (0.1 + max(n.v, 0))`` the
CookTorr specular term with h the unit half vector of l_i and v (0 where ``n.h < 0``; not gated
by ``n.l``, as in ``shade_one_light`` without shadows), ``E_env`` the environment light's energy
and ``a`` the material's ambient factor (1.0). As in Blender, the diffuse and the specular sums
over the lamps are each clipped at 0 (a lamp of negative energy takes light away, down to
black). The environment term is Blender's ``environment_lighting_apply`` with
the plain white environment unoccluded (Blender gathers it with ray-traced occlusion; posepipe
does not). Point lamps cast no shadows (a new point lamp's shadow mode in 2.7x is buffer
shadows, which point lamps do not have). Lamps are white.

Convention: light positions are in Blender's world frame (+Z up,
    :mod:`posepipe.geometry.blender_camera`), energies unitless as in Blender.
Convention: colour management: the sum is clipped to [0, 1] and encoded with the sRGB transfer
    function (``blank.blend``'s view transform Default on an sRGB display); textures are
    decoded from sRGB to linear before shading (Blender's default colour space of images).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posepipe.core.errors import InputError

LAMP_DISTANCE = 25.0  # Blender 2.7x's default lamp distance (BKE_lamp_add)
SPECULAR_NV_OFFSET = 0.1  # CookTorr_Spec: i / (0.1 + n.v)


@dataclass(frozen=True)
class PointLight:
    """A white point lamp at ``position`` (Blender world frame) with ``energy``."""

    position: tuple[float, float, float]
    energy: float = 1.0


@dataclass(frozen=True)
class Lighting:
    """The environment light's energy and the point lamps of one render."""

    environment: float = 0.0
    points: tuple[PointLight, ...] = ()

    def __post_init__(self) -> None:
        if not np.isfinite(self.environment):
            raise InputError(f"environment light energy must be finite, got {self.environment}")
        for light in self.points:
            if len(light.position) != 3 or not np.all(np.isfinite(light.position)) or not np.isfinite(light.energy):
                raise InputError(f"a point light needs a finite 3-d position and energy, got {light}")


def falloff(distance, lamp_distance: float = LAMP_DISTANCE) -> np.ndarray:
    """Blender Internal's inverse-square falloff ``D / (D + d^2)``."""
    d = np.asarray(distance, dtype=np.float64)
    return lamp_distance / (lamp_distance + d * d)


def cooktorr_specular(normal, to_light, to_viewer, hardness) -> np.ndarray:
    """Blender Internal's reduced Cook-Torrance term ``(n.h)^hard / (0.1 + max(n.v, 0))``,
    0 where ``n.h < 0``; unit vectors (..., 3), hardness (...) or scalar."""
    half = to_light + to_viewer
    half = half / np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-300)
    nh = np.einsum("...k,...k->...", normal, half)
    nv = np.maximum(np.einsum("...k,...k->...", normal, to_viewer), 0.0)
    return np.where(nh > 0.0, np.maximum(nh, 0.0) ** np.asarray(hardness, dtype=np.float64), 0.0) / (
        SPECULAR_NV_OFFSET + nv)


def shade(points, normals, to_viewer, diffuse, diffuse_intensity, specular, specular_intensity, hardness,
          ambient, lighting: Lighting) -> np.ndarray:
    """Linear RGB (N, 3) of N surface samples (the formula of this module's docstring).

    ``points``, ``normals`` (unit, toward the viewer), ``to_viewer`` (unit): (N, 3) in the frame
    of the light positions; ``diffuse``, ``specular``: (N, 3); the intensities, ``hardness`` and
    ``ambient``: (N,).
    """
    points = np.asarray(points, dtype=np.float64)
    diffuse = np.asarray(diffuse, dtype=np.float64)
    kd = np.asarray(diffuse_intensity, dtype=np.float64)[:, None]
    diff = np.zeros(len(points))
    spec = np.zeros(len(points))
    for light in lighting.points:
        to_light = np.asarray(light.position, dtype=np.float64) - points
        dist = np.linalg.norm(to_light, axis=1)
        to_light = to_light / np.maximum(dist, 1e-300)[:, None]
        energy = light.energy * falloff(dist)
        diff += energy * np.maximum(np.einsum("ij,ij->i", normals, to_light), 0.0)
        spec += energy * cooktorr_specular(normals, to_light, to_viewer, hardness)
    env = lighting.environment * np.asarray(ambient, dtype=np.float64)
    out = (np.maximum(diff, 0.0) + env)[:, None] * kd * diffuse
    return out + (np.maximum(spec, 0.0) * np.asarray(specular_intensity, dtype=np.float64))[:, None] * np.asarray(
        specular, dtype=np.float64)


def srgb_encode(linear) -> np.ndarray:
    """The sRGB transfer function of values clipped to [0, 1] (linear -> display)."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.clip(np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055), 0.0, 1.0)


def srgb_decode(encoded) -> np.ndarray:
    """The inverse of :func:`srgb_encode` on [0, 1] (display -> linear)."""
    x = np.asarray(encoded, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))
