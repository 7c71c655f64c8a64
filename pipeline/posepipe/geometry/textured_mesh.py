"""A triangle mesh with materials and per-corner texture coordinates (what an OBJ + MTL holds).

Convention: vertices in the mesh file's own frame and units (an OBJ's: +Y up for ShapeNet);
    faces are 0-based vertex indices, three per triangle; ``uvs[f, k]`` is the texture
    coordinate of corner k of face f, ``(u, v)`` with v upward from the bottom row of the
    image (the OBJ ``vt`` convention), NaN where the file gives none.
Convention: colours are RGB in [0, 1]; ``Material.diffuse`` / ``specular`` are the MTL's
    ``Kd`` / ``Ks`` as Blender takes them (scene-linear); a texture is the image file's
    8-bit RGB (sRGB-encoded), rows top to bottom.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from posepipe.core.errors import InputError

# Blender 2.7x's material defaults (``bpy.data.materials.new``): what the OBJ importer starts from
DEFAULT_DIFFUSE = (0.8, 0.8, 0.8)
DEFAULT_SPECULAR = (1.0, 1.0, 1.0)
DEFAULT_DIFFUSE_INTENSITY = 0.8
DEFAULT_SPECULAR_INTENSITY = 0.5
DEFAULT_HARDNESS = 50


@dataclass(eq=False)
class Material:
    """One MTL material: ``Kd``, ``Ks``, ``Ns``, ``illum``, ``d`` as written (None where absent)
    and the ``map_Kd`` image.

    The derived properties are the Blender Internal material that Blender 2.7x's OBJ importer
    makes of it (see docs/synth.md, "Materials"): diffuse intensity 0.8, hardness ``int(0.51 Ns)``,
    specular intensity 1.0 under ``illum 2`` (highlight on) and 0.5 otherwise, ambient 0 under
    ``illum 0`` and 1 otherwise; a ``map_Kd`` texture replaces the diffuse colour.
    """

    name: str
    kd: tuple[float, float, float] | None = None
    ks: tuple[float, float, float] | None = None
    ns: float | None = None
    illum: int | None = None
    dissolve: float | None = None
    texture: np.ndarray | None = None  # uint8 (H, W, 3) RGB
    texture_path: str | None = None

    @property
    def diffuse(self) -> np.ndarray:
        return np.asarray(self.kd if self.kd is not None else DEFAULT_DIFFUSE, dtype=np.float64)

    @property
    def specular(self) -> np.ndarray:
        return np.asarray(self.ks if self.ks is not None else DEFAULT_SPECULAR, dtype=np.float64)

    @property
    def diffuse_intensity(self) -> float:
        return DEFAULT_DIFFUSE_INTENSITY

    @property
    def specular_intensity(self) -> float:
        return 1.0 if self.illum == 2 else DEFAULT_SPECULAR_INTENSITY

    @property
    def hardness(self) -> int:
        return DEFAULT_HARDNESS if self.ns is None else max(1, min(511, int(self.ns * 0.51)))

    @property
    def ambient(self) -> float:
        return 0.0 if self.illum == 0 else 1.0


DEFAULT_MATERIAL = Material("(no material)")


@dataclass(eq=False)
class TexturedMesh:
    """Vertices (V, 3) float64, faces (F, 3) int64, ``face_material`` (F,) int64 into
    ``materials``, ``uvs`` (F, 3, 2) float64 (NaN where absent), ``face_smooth`` (F,) bool
    (the OBJ's smoothing groups: ``s`` other than ``off``/``0``), ``source``: the file."""

    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    uvs: np.ndarray
    materials: tuple[Material, ...]
    face_smooth: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    source: str = ""

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        n = len(self.faces)
        self.face_material = np.asarray(self.face_material, dtype=np.int64).reshape(n)
        self.uvs = np.asarray(self.uvs, dtype=np.float64).reshape(n, 3, 2)
        smooth = np.asarray(self.face_smooth, dtype=bool)
        self.face_smooth = smooth.reshape(n) if smooth.size else np.zeros(n, dtype=bool)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise InputError(f"mesh vertices must be (V, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise InputError(f"mesh faces must be (F, 3), got {self.faces.shape}")
        if n and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise InputError(f"mesh faces index vertices outside 0..{len(self.vertices) - 1}")
        if not self.materials:
            self.materials = (DEFAULT_MATERIAL,)
        if n and (self.face_material.min() < 0 or self.face_material.max() >= len(self.materials)):
            raise InputError(f"mesh face materials outside 0..{len(self.materials) - 1}")

    @classmethod
    def plain(cls, vertices, faces, color=DEFAULT_DIFFUSE) -> TexturedMesh:
        """An untextured mesh of one material of diffuse colour ``color``."""
        faces = np.asarray(faces, dtype=np.int64)
        return cls(vertices, faces, np.zeros(len(faces), np.int64), np.full((len(faces), 3, 2), np.nan),
                   (Material("plain", kd=tuple(float(c) for c in color)),))  # type: ignore[arg-type]
