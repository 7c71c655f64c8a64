"""A CPU renderer of triangle meshes: ray casting with Embree (through trimesh and embreex).

One ray per pixel (or ``supersample**2`` per pixel) from the camera centre; the first hit
gives depth-correct visibility, the object id, the face and a Lambert-shaded colour.

Convention: camera frame x right, y down, z forward (the Pascal3D+ camera of
    :mod:`posepipe.geometry.camera`); meshes are placed by ``X_cam = R X + t``.
Convention: pixel arrays are 0-based: the centre of pixel (row i, column j) is at
    ``(u, v) = (j, i)``; pass ``principal = (px - 1, py - 1)`` for a Pascal3D+ viewpoint
    (see :func:`posepipe.geometry.camera.intrinsics` with ``zero_based=True``).
Convention: depth is the camera-frame z of the hit point (not the ray length); background
    pixels have depth ``inf`` and object id -1.
Convention: lengths (vertices, translations, depth) are in the meshes' units (Pascal3D+ CAD
    units for posepipe's scenes); ``focal_pixels`` and ``principal`` are in pixels; rotations:
    column vectors (posepipe.geometry).

:func:`render_view` renders a :class:`~posepipe.geometry.textured_mesh.TexturedMesh` the way
Render-for-CNN's Blender scene shows it (its camera: :mod:`posepipe.geometry.blender_camera`;
its shading: :mod:`posepipe.geometry.shading`), with textures looked up at each ray's hit.

Speed: rays are cast only inside ``region`` (default: the box of the projected vertices,
clipped to the image, which holds every pixel an object can cover), so a small object in
a large image costs only its own pixels; see ``bench/render.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from posepipe.core.errors import InputError, check_shape
from posepipe.geometry.blender_camera import BLENDER_FROM_OBJ, RENDERFORCNN_CAMERA, BlenderCamera, CameraPose
from posepipe.geometry.shading import Lighting, shade, srgb_decode, srgb_encode
from posepipe.geometry.textured_mesh import TexturedMesh


@dataclass
class SceneObject:
    """A mesh placed in the camera frame. ``color`` is RGB in [0, 1]; ``face_colors``
    (F, 3), when given, colours each face instead."""

    vertices: np.ndarray
    faces: np.ndarray
    rotmat: np.ndarray
    translation: np.ndarray
    color: tuple[float, float, float] = (0.7, 0.7, 0.7)
    object_id: int = 0
    face_colors: np.ndarray | None = None

    def camera_vertices(self) -> np.ndarray:
        v = np.asarray(self.vertices, dtype=np.float64)
        return v @ np.asarray(self.rotmat, dtype=np.float64).T + np.asarray(self.translation, dtype=np.float64)


@dataclass
class RenderResult:
    """Per-pixel outputs, each (H, W[, 3])."""

    color: np.ndarray  # float32 RGB in [0, 1], 0 where background
    depth: np.ndarray  # float64 camera z, inf where background
    object_id: np.ndarray  # int32, -1 where background
    face: np.ndarray  # int64 face index within its object, -1 where background
    coverage: np.ndarray  # float32 fraction of sub-samples that hit (anti-aliased mask)

    @property
    def mask(self) -> np.ndarray:
        return self.object_id >= 0


def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    check_shape("vertices", vertices, (3,))
    check_shape("faces", faces, (3,))
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InputError(f"mesh faces index vertices 0..{faces.max()} but the mesh has {len(vertices)} vertices "
                         "(faces must be 0-based)")
    return vertices, faces


def _intersector(vertices: np.ndarray, faces: np.ndarray):
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector
        return mesh, RayMeshIntersector(mesh)
    except Exception:  # pragma: no cover - embreex missing: slower pure-python ray tests
        return mesh, mesh.ray


def _first_hits(vertices: np.ndarray, faces: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Index of the first triangle hit by each ray from the origin (-1: none).

    Embree directly (float32, no unit-length directions needed), not trimesh's wrapper, which
    copies, rescales and re-normalises every ray in float64.
    """
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError:  # pragma: no cover - embreex missing: trimesh's slower ray tests
        _, caster = _intersector(vertices, faces)
        unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        return caster.intersects_first(np.zeros_like(unit), unit)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene=scene, vertices=vertices.astype(np.float32), indices=faces.astype(np.int32))
    dirs = np.ascontiguousarray(directions, dtype=np.float32)
    return np.asarray(scene.run(np.zeros_like(dirs), dirs), dtype=np.int64)


def _pixel_directions(width: int, height: int, focal_pixels: float, principal, supersample: int) -> np.ndarray:
    """Ray directions ``((u - cx) / f, (v - cy) / f, 1)`` (z = 1, so a hit at ray parameter t
    has depth t) through the sub-pixel centres, shape (H*s*W*s, 3)."""
    s = int(supersample)
    offs = (np.arange(s) + 0.5) / s - 0.5
    us = ((np.arange(width)[:, None] + offs[None, :]).reshape(-1) - principal[0]) / focal_pixels
    vs = ((np.arange(height)[:, None] + offs[None, :]).reshape(-1) - principal[1]) / focal_pixels
    out = np.empty((len(vs), len(us), 3))
    out[:, :, 0] = us[None, :]
    out[:, :, 1] = vs[:, None]
    out[:, :, 2] = 1.0
    return out.reshape(-1, 3)


def projected_region(camera_vertices: np.ndarray, width: int, height: int, focal_pixels: float, principal,
                     margin: int = 1) -> tuple[int, int, int, int]:
    """The 0-based half-open pixel box ``(x0, y0, x1, y1)`` that holds every pixel whose centre
    a mesh with these camera-frame vertices (z > 0) can cover, grown by ``margin`` and clipped to
    the image; empty (x0 >= x1 or y0 >= y1) when the mesh is outside the image.

    The projection of a triangle lies inside the box of its projected vertices, so nothing
    outside this box can be hit.
    """
    z = camera_vertices[:, 2]
    u = focal_pixels * camera_vertices[:, 0] / z + principal[0]
    v = focal_pixels * camera_vertices[:, 1] / z + principal[1]
    x0 = int(np.clip(np.floor(u.min()) - margin, 0, width))
    x1 = int(np.clip(np.ceil(u.max()) + 1 + margin, 0, width))
    y0 = int(np.clip(np.floor(v.min()) - margin, 0, height))
    y1 = int(np.clip(np.ceil(v.max()) + 1 + margin, 0, height))
    return x0, y0, x1, y1


def _empty_result(width: int, height: int) -> RenderResult:
    return RenderResult(color=np.zeros((height, width, 3), np.float32), depth=np.full((height, width), np.inf),
                        object_id=np.full((height, width), -1, np.int32), face=np.full((height, width), -1, np.int64),
                        coverage=np.zeros((height, width), np.float32))


@dataclass
class _Scene:
    """Every object's mesh in one camera-frame mesh: vertices, faces (indices into ``vertices``),
    the object (position in the list) and first face of each, and each face's colour."""

    vertices: np.ndarray
    faces: np.ndarray
    owner: np.ndarray
    face_start: np.ndarray
    colors: np.ndarray
    ids: np.ndarray


def _stack_scene(objects: list[SceneObject]) -> _Scene:
    verts, faces, owner, offsets = [], [], [], []
    base = 0
    for k, obj in enumerate(objects):
        v, f = _check_mesh(obj.vertices, obj.faces)
        verts.append(SceneObject(v, f, obj.rotmat, obj.translation).camera_vertices())
        faces.append(f + base)
        owner.append(np.full(len(f), k, dtype=np.int64))
        offsets.append(sum(len(x) for x in faces[:-1]))
        base += len(v)
    colors = np.concatenate([
        np.asarray(o.face_colors, dtype=np.float64).reshape(len(f), 3) if o.face_colors is not None
        else np.tile(np.asarray(o.color, dtype=np.float64), (len(f), 1))
        for o, f in zip(objects, faces)])
    return _Scene(vertices=np.concatenate(verts), faces=np.concatenate(faces), owner=np.concatenate(owner),
                  face_start=np.array(offsets, dtype=np.int64), colors=colors,
                  ids=np.array([o.object_id for o in objects], dtype=np.int32))


def _clip_region(region, width: int, height: int) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = (int(r) for r in region)
    return max(0, x0), max(0, y0), min(width, x1), min(height, y1)


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals (F, 3) of the triangles (zero for degenerate ones)."""
    edges_a = vertices[faces[:, 1]] - vertices[faces[:, 0]]
    edges_b = vertices[faces[:, 2]] - vertices[faces[:, 0]]
    normals = np.cross(edges_a, edges_b)
    lengths = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(lengths > 0, lengths, 1.0)


def _hit_depth(scene: _Scene, normals: np.ndarray, rays: np.ndarray, tri: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """Depth of each ray's hit (inf for a miss), by intersecting the ray with its triangle's plane
    (ray origin 0, direction z = 1, so the ray parameter is the depth), in float64."""
    t_hit = np.full(len(rays), np.inf)
    n_hit = normals[tri[hit]]
    p0 = scene.vertices[scene.faces[tri[hit], 0]]
    denom = np.einsum("ij,ij->i", n_hit, rays[hit])
    safe = np.where(np.abs(denom) < 1e-12, 1e-12, denom)
    t_hit[hit] = np.einsum("ij,ij->i", n_hit, p0) / safe
    return t_hit


def _shade(scene: _Scene, normals: np.ndarray, tri: np.ndarray, hit: np.ndarray, light, ambient: float) -> np.ndarray:
    """Lambert colour (two-sided) of each ray's hit, (rays, 3), black for a miss."""
    light = np.asarray(light, dtype=np.float64)
    light = light / np.linalg.norm(light)
    shade = np.zeros(len(tri))
    shade[hit] = ambient + (1.0 - ambient) * np.abs(normals[tri[hit]] @ light)
    color = np.zeros((len(tri), 3))
    color[hit] = scene.colors[tri[hit]] * shade[hit, None]
    return color


def _pixels(scene: _Scene, tri: np.ndarray, hit: np.ndarray, depth_sub: np.ndarray, color_sub: np.ndarray,
            width: int, height: int, s: int) -> RenderResult:
    """Sub-samples to pixels: colour and coverage averaged over each pixel's s*s rays; depth,
    object id and face from its central sub-sample."""
    color = color_sub.reshape(height, s, width, s, 3).mean(axis=(1, 3)).astype(np.float32)
    coverage = hit.reshape(height, s, width, s).mean(axis=(1, 3)).astype(np.float32)
    c = s // 2
    tri_img = tri.reshape(height, s, width, s)[:, c, :, c]
    depth = depth_sub.reshape(height, s, width, s)[:, c, :, c]
    obj_img = np.where(tri_img >= 0, scene.owner[np.maximum(tri_img, 0)], -1).astype(np.int32)
    face_img = np.where(tri_img >= 0, tri_img - scene.face_start[np.maximum(obj_img, 0)], -1)
    depth = np.where(tri_img >= 0, depth, np.inf)
    obj_img = np.where(obj_img >= 0, scene.ids[np.maximum(obj_img, 0)], -1).astype(np.int32)
    return RenderResult(color=color, depth=depth, object_id=obj_img, face=face_img, coverage=coverage)


def _paste(window: RenderResult, box: tuple[int, int, int, int], width: int, height: int) -> RenderResult:
    """The full ``height x width`` image: ``window`` at ``box`` (x0, y0, x1, y1), background elsewhere."""
    x0, y0, x1, y1 = box
    out = _empty_result(width, height)
    where = (slice(y0, y1), slice(x0, x1))
    out.color[where] = window.color
    out.depth[where] = window.depth
    out.object_id[where] = window.object_id
    out.face[where] = window.face
    out.coverage[where] = window.coverage
    return out


def render(objects: list[SceneObject], width: int, height: int, focal_pixels: float, principal,
           light=(0.3, -0.5, -1.0), ambient: float = 0.35, supersample: int = 1,
           region: tuple[int, int, int, int] | None = None) -> RenderResult:
    """Render meshes with the pinhole camera ``u = f x / z + cx``, ``v = f y / z + cy``.

    ``principal`` is ``(cx, cy)`` in 0-based pixels. ``light`` is a direction in the camera
    frame pointing from the light toward the scene. Faces are two-sided (CAD models have
    mixed winding). With ``supersample = s`` each pixel averages s*s rays for colour and
    coverage; depth, object id and face come from the sub-sample nearest the pixel centre
    (the centre ray for odd s). ``region`` ``(x0, y0, x1, y1)`` (0-based, half-open) limits
    ray casting to that box (default: :func:`projected_region` of all meshes); the result is
    always the full ``height x width`` image, background outside the region.
    """
    if width <= 0 or height <= 0:
        raise InputError(f"render size must be positive, got {width} x {height}")
    if not objects:
        raise InputError("nothing to render")
    full_width, full_height = int(width), int(height)
    scene = _stack_scene(objects)
    if np.any(scene.vertices[:, 2] <= 1e-9):
        raise InputError("a mesh reaches behind the camera (z <= 0); increase the distance")
    if region is None:
        region = projected_region(scene.vertices, full_width, full_height, focal_pixels, principal)
    x0, y0, x1, y1 = _clip_region(region, full_width, full_height)
    if x0 >= x1 or y0 >= y1:
        return _empty_result(full_width, full_height)
    # the window is an image of its own whose principal point is shifted by its corner
    width, height = x1 - x0, y1 - y0
    principal = (float(principal[0]) - x0, float(principal[1]) - y0)

    s = max(1, int(supersample))
    rays = _pixel_directions(width, height, focal_pixels, principal, s)
    tri = _first_hits(scene.vertices, scene.faces, rays)
    hit = tri >= 0
    normals = _face_normals(scene.vertices, scene.faces)
    depth_sub = _hit_depth(scene, normals, rays, tri, hit)
    color_sub = _shade(scene, normals, tri, hit, light, ambient)
    window = _pixels(scene, tri, hit, depth_sub, color_sub, width, height, s)
    if (width, height) == (full_width, full_height):
        return window
    return _paste(window, (x0, y0, x1, y1), full_width, full_height)


def visible_points(points, vertices, faces, rotmat, translation, tolerance: float = 1e-3) -> np.ndarray:
    """Boolean (N,) mask of the points (object frame) that pass a depth test against the mesh.

    A ray is cast from the camera centre toward each point; the point is visible when the
    first surface hit is not nearer than the point by more than ``tolerance`` times its
    distance (points on the surface are visible, points inside or behind it are not).
    Convention: ``X_cam = R X + t``.
    """
    v, f = _check_mesh(vertices, faces)
    r = np.asarray(rotmat, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    cam_mesh = v @ r.T + t
    cam = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ r.T + t
    if np.any(cam_mesh[:, 2] <= 1e-9) or np.any(cam[:, 2] <= 1e-9):
        raise InputError("a mesh reaches behind the camera (z <= 0); increase the distance")
    if len(cam) == 0:
        return np.zeros(0, dtype=bool)
    dist = np.linalg.norm(cam, axis=1)
    dirs = cam / dist[:, None]
    _, caster = _intersector(cam_mesh, f)
    locations, ray_index, _ = caster.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=False)
    first = np.full(len(cam), np.inf)
    if len(ray_index):
        first[ray_index] = np.linalg.norm(locations, axis=1)
    return first >= dist * (1.0 - tolerance)


def visible_vertices(vertices, faces, rotmat, translation, tolerance: float = 1e-3) -> np.ndarray:
    """Boolean (N,) mask of the vertices that pass a depth test from the camera centre.

    A ray is cast from the camera centre toward each vertex; the vertex is visible when the
    first surface hit is not nearer than the vertex by more than ``tolerance`` times its
    distance. Convention: ``X_cam = R X + t``.
    """
    return visible_points(vertices, vertices, faces, rotmat, translation, tolerance)


# --- Render-for-CNN's view of a textured mesh (posepipe.geometry.blender_camera, .shading) ---

_SRGB_TO_LINEAR = srgb_decode(np.arange(256) / 255.0).astype(np.float32)


class RayScene:
    """A textured mesh made ready for many renders: its Embree scene in Blender's world frame
    (built once), face and vertex normals, and its textures decoded to linear RGB.

    Convention: world = :data:`posepipe.geometry.blender_camera.BLENDER_FROM_OBJ` applied to
    the mesh's OBJ-frame vertices. Vertex normals (for faces in a smoothing group) are the
    angle-weighted mean of the normals of the faces around each vertex, as Blender computes
    them.
    """

    def __init__(self, mesh: TexturedMesh):
        self.mesh = mesh
        self.world = mesh.vertices @ BLENDER_FROM_OBJ.T
        if not len(mesh.faces):
            raise InputError(f"{mesh.source or 'mesh'}: no faces to render")
        self.face_normals = _face_normals(self.world, mesh.faces)
        self.twin = _reversed_twins(mesh.faces)
        single = (self.twin < 0) | (self.twin > np.arange(len(self.twin)))  # one face of each pair
        self.vertex_normals = _vertex_normals(self.world, mesh.faces[single], self.face_normals[single])
        # linear RGB of each texel (decoded once, through a table of the 256 byte values)
        self.textures = [None if m.texture is None else _SRGB_TO_LINEAR[m.texture] for m in mesh.materials]
        mats = mesh.materials
        self.diffuse = np.array([m.diffuse for m in mats])
        self.specular = np.array([m.specular for m in mats])
        self.diffuse_intensity = np.array([m.diffuse_intensity for m in mats])
        self.specular_intensity = np.array([m.specular_intensity for m in mats])
        self.hardness = np.array([m.hardness for m in mats], dtype=np.float64)
        self.ambient = np.array([m.ambient for m in mats])
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=self.world.astype(np.float32), indices=mesh.faces.astype(np.int32))

    def first_hits(self, origin, directions: np.ndarray) -> np.ndarray:
        """The face first hit by each ray from ``origin`` (world frame), -1 for none."""
        dirs = np.ascontiguousarray(directions, dtype=np.float32)
        origins = np.ascontiguousarray(np.broadcast_to(np.asarray(origin, np.float32), dirs.shape))
        return np.asarray(self._scene.run(origins, dirs), dtype=np.int64)


def _reversed_twins(faces: np.ndarray) -> np.ndarray:
    """For each face, the other face on the same three vertices (ShapeNet's two-sided surfaces:
    one face each way, often of different materials), -1 where there is none (or more than one)."""
    key = np.sort(faces, axis=1)
    order = np.lexsort(key.T[::-1])
    sk = key[order]
    same_next = np.all(sk[1:] == sk[:-1], axis=1)
    twin = np.full(len(faces), -1, dtype=np.int64)
    # a pair: equal to the next, and neither the one before nor the one after the pair is equal too
    pair = same_next.copy()
    pair[1:] &= ~same_next[:-1]
    pair[:-1] &= ~same_next[1:]
    first = np.flatnonzero(pair)
    twin[order[first]] = order[first + 1]
    twin[order[first + 1]] = order[first]
    return twin


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray, face_normals: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals (V, 3), unit (zero where no face has area)."""
    corners = vertices[faces]  # (F, 3, 3)
    angles = np.empty(faces.shape)
    for k in range(3):
        a = corners[:, (k + 1) % 3] - corners[:, k]
        b = corners[:, (k + 2) % 3] - corners[:, k]
        na = np.linalg.norm(a, axis=1)
        nb = np.linalg.norm(b, axis=1)
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(na * nb, 1e-300)
        angles[:, k] = np.arccos(np.clip(cos, -1.0, 1.0))
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], face_normals * angles[:, k, None])
    lengths = np.linalg.norm(acc, axis=1, keepdims=True)
    return acc / np.where(lengths > 0, lengths, 1.0)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``texture`` (H, W, C) at ``uv`` (N, 2), wrap mode repeat.

    Convention: ``u`` runs left to right, ``v`` bottom to top (OBJ ``vt``); texel (row r,
    column c) has its centre at ``((c + 0.5) / W, 1 - (r + 0.5) / H)``.
    """
    h, w = texture.shape[:2]
    x = np.asarray(uv[:, 0], dtype=np.float64) * w - 0.5
    y = (1.0 - np.asarray(uv[:, 1], dtype=np.float64)) * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    c0 = np.mod(x0, w).astype(np.int64)
    c1 = np.mod(x0 + 1, w).astype(np.int64)
    r0 = np.mod(y0, h).astype(np.int64)
    r1 = np.mod(y0 + 1, h).astype(np.int64)
    top = texture[r0, c0] * (1 - fx) + texture[r0, c1] * fx
    bottom = texture[r1, c0] * (1 - fx) + texture[r1, c1] * fx
    return top * (1 - fy) + bottom * fy


def _barycentrics(origin: np.ndarray, dirs: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ray parameter t and barycentric coordinates (N, 3) of each ray's hit with its
    triangle ``tri`` (N, 3, 3), in float64 (Moller-Trumbore, without the inside test)."""
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(dirs, e2)
    det = np.einsum("ij,ij->i", e1, p)
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    s = origin - tri[:, 0]
    b1 = np.einsum("ij,ij->i", s, p) / det
    q = np.cross(s, e1)
    b2 = np.einsum("ij,ij->i", dirs, q) / det
    t = np.einsum("ij,ij->i", e2, q) / det
    return t, np.stack([1.0 - b1 - b2, b1, b2], 1)


def _shade_hits(scene: RayScene, origin: np.ndarray, dirs: np.ndarray, faces: np.ndarray,
                lighting: Lighting) -> np.ndarray:
    """Linear RGB (N, 3) of the hits of rays ``dirs`` (world frame) on ``faces`` (N,)."""
    mesh = scene.mesh
    # of a face and its reversed twin, the one facing the camera is seen
    twin = scene.twin[faces]
    back = np.einsum("ij,ij->i", scene.face_normals[faces], dirs) > 0.0
    faces = np.where(back & (twin >= 0), twin, faces)
    corners = mesh.faces[faces]
    t, bary = _barycentrics(origin, dirs, scene.world[corners])
    points = origin + t[:, None] * dirs
    to_viewer = -dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    face_n = scene.face_normals[faces]
    normals = face_n.copy()
    smooth = mesh.face_smooth[faces]
    if smooth.any():
        vn = np.einsum("ij,ijk->ik", bary[smooth], scene.vertex_normals[corners[smooth]])
        length = np.linalg.norm(vn, axis=1, keepdims=True)
        normals[smooth] = np.where(length > 1e-12, vn / np.maximum(length, 1e-300), face_n[smooth])
    # two-sided: the normal is turned toward the viewer (Blender Internal)
    side = np.where(np.einsum("ij,ij->i", normals, to_viewer) < 0.0, -1.0, 1.0)
    normals *= side[:, None]
    mat = mesh.face_material[faces]
    diffuse = scene.diffuse[mat]
    for k, texture in enumerate(scene.textures):
        use = mat == k
        if texture is None or not use.any():
            continue
        uv = np.einsum("ij,ijk->ik", bary[use], np.nan_to_num(mesh.uvs[faces[use]], nan=0.0))
        diffuse[use] = sample_texture(texture, uv)
    return shade(points, normals, to_viewer, diffuse, scene.diffuse_intensity[mat], scene.specular[mat],
                 scene.specular_intensity[mat], scene.hardness[mat], scene.ambient[mat], lighting)


def render_view(mesh: TexturedMesh | RayScene, pose: CameraPose, lighting: Lighting | None = None,
                width: int | None = None, height: int | None = None, camera: BlenderCamera = RENDERFORCNN_CAMERA,
                supersample: int = 1) -> np.ndarray:
    """Render-for-CNN's image of ``mesh`` seen from ``pose``: RGBA uint8 (H, W, 4).

    ``camera``: the lens, sensor and size (default ``blank.blend``'s, 960 x 540);
    ``width`` / ``height`` render the same lens at another size (:meth:`BlenderCamera.at_size`).
    Alpha is the fraction of a pixel's ``supersample**2`` rays that hit the mesh (255 on the
    silhouette, 0 elsewhere for ``supersample=1``); RGB is the sRGB-encoded mean linear colour of
    the rays that hit (not premultiplied), 0 where no ray hits. Shading: :mod:`posepipe.geometry.shading`
    (``lighting`` None: no light, a black silhouette). Rays are cast only inside the box of the
    projected vertices when the whole mesh is in front of the camera. Pass a :class:`RayScene`
    to render many views of one mesh without rebuilding it. Same inputs, same bytes.
    """
    scene = mesh if isinstance(mesh, RayScene) else RayScene(mesh)
    lighting = Lighting() if lighting is None else lighting
    if width is not None or height is not None:
        camera = camera.at_size(int(width if width is not None else camera.width),
                                int(height if height is not None else camera.height))
    w, h = camera.width, camera.height
    rot, t = pose.world_to_camera()
    cam_vertices = scene.world @ rot.T + t
    f = camera.focal_pixels
    cx, cy = camera.principal
    if np.all(cam_vertices[:, 2] > 1e-9):
        x0, y0, x1, y1 = projected_region(cam_vertices, w, h, f, (cx, cy))
    else:
        x0, y0, x1, y1 = 0, 0, w, h
    out = np.zeros((h, w, 4), dtype=np.uint8)
    if x0 >= x1 or y0 >= y1:
        return out
    s = max(1, int(supersample))
    ww, hh = x1 - x0, y1 - y0
    dirs_cam = _pixel_directions(ww, hh, f, (cx - x0, cy - y0), s)
    dirs = dirs_cam @ rot  # camera frame -> world frame (rot is orthonormal)
    origin = np.asarray(pose.location, dtype=np.float64)
    tri = scene.first_hits(origin, dirs)
    hit = tri >= 0
    color = np.zeros((len(tri), 3))
    if hit.any():
        color[hit] = _shade_hits(scene, origin, dirs[hit], tri[hit], lighting)
    n_hit = hit.reshape(hh, s, ww, s).sum(axis=(1, 3))
    covered = n_hit > 0
    if s == 1:
        mean = color.reshape(hh, ww, 3)[covered]
    else:
        mean = color.reshape(hh, s, ww, s, 3).sum(axis=(1, 3))[covered] / n_hit[covered][:, None]
    window = out[y0:y1, x0:x1]
    window[covered, :3] = np.round(srgb_encode(mean) * 255.0).astype(np.uint8)
    window[..., 3] = np.round(n_hit * (255.0 / (s * s))).astype(np.uint8)
    return out
