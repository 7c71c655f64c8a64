"""A synthetic data set in the exact ObjectNet3D layout, with the release's quirks.

:func:`make_image` (worker processes) renders one image of one to ``max_objects`` objects of
several classes over clutter and writes its record; :func:`write_cad` and :func:`write_lists`
write the CAD folders and ``Image_sets``. The layout is :mod:`posepipe.objectnet3d.layout`'s.

The quirks of the real release, each drawn per object (or per file) with its own share
(:class:`Objectnet3dSettings`): records saved as MAT v7.3 (HDF5, MATLAB's layout,
:mod:`posepipe.synth.mat73`) beside v5 ones; the annotation tool's viewpoints, with the angles
only in ``azimuth_coarse`` / ``elevation_coarse`` (``azimuth`` / ``elevation`` absent) and the
azimuth in (-180, 180] as MATLAB's ``view`` gives it; no viewpoint (``viewpoint = []``); a
distance of 0 (angles without a 3D annotation); an empty ``viewport`` (the tool's 2000 is what
the image was rendered with); a ``shapenet`` field. CAD models: ``CAD/mat/<cls>.mat`` (v5, or
v7.3 for a share of the classes) and ``CAD/off/<cls>/NN.off`` with ``NN_<keypoint>.off``.

Classes: any ObjectNet3D class name; a class without a procedural model of its own is drawn
with the one of :data:`STAND_INS` (a cup with the bottle's shapes), named after itself.

Convention: angles in degrees; Pascal3D+'s camera (posepipe.geometry.camera) with viewport 2000;
    pixels 1-based in records. Deterministic: every draw comes from a generator seeded by
    (seed, image index), so the same settings write the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from posepipe.geometry.camera import Viewpoint, project_points
from posepipe.objectnet3d.layout import CLASSES_FILE, DEFAULT_VIEWPORT, annotation_path, image_path
from posepipe.pascal3d.cad import CadModel, cad_class_struct
from posepipe.pascal3d.layout import CLASSES as PROCEDURAL_CLASSES
from posepipe.pascal3d.matio import mat_bytes
from posepipe.synth.mat73 import mat73_bytes
from posepipe.synth.procedural_cad import procedural_model
from posepipe.synth.records import EMPTY, struct, struct_array
from posepipe.synth.scene import (
    background,
    encode_jpeg,
    face_colors,
    finish_image,
    model_radius,
    part_palette,
    random_light,
    render_object,
    sample_pose,
)

# ObjectNet3D classes drawn with another class's procedural models (and pose prior).
STAND_INS: dict[str, str] = {"can": "bottle", "cup": "bottle", "jar": "bottle", "trash_bin": "bottle",
                             "bench": "sofa", "bed": "sofa", "laptop": "tvmonitor", "computer": "tvmonitor",
                             "wheelchair": "chair", "desk_lamp": "bottle"}
SYNSET_OF = {"bottle": "02876657", "can": "02946921", "car": "02958343", "chair": "03001627", "cup": "03797390"}


def drawn_as(cls: str) -> str:
    """The procedural class whose models and pose prior draw ``cls``."""
    return cls if cls in PROCEDURAL_CLASSES else STAND_INS[cls]


def drawable(cls: str) -> bool:
    return cls in PROCEDURAL_CLASSES or cls in STAND_INS


@dataclass(frozen=True)
class Objectnet3dSettings:
    """How every image of a run is drawn (the manifest's keys; manifests/synth_objectnet3d.toml)."""

    seed: int
    classes: tuple[str, ...]
    models_per_class: int
    image_min: int
    image_max: int
    max_objects: int
    val_fraction: float
    test_fraction: float
    v73_fraction: float
    tool_fraction: float
    signed_azimuth_fraction: float
    no_viewpoint_fraction: float
    zero_distance_fraction: float
    empty_viewport_fraction: float
    shapenet_fraction: float
    jpeg_quality: int


@dataclass(frozen=True)
class ImageItem:
    index: int
    name: str
    settings: Objectnet3dSettings


@dataclass(frozen=True)
class MadeImage:
    """The files of one image (relative path -> bytes) and what the lists and the summary need."""

    files: dict[str, bytes]
    name: str
    split: str
    classes: tuple[str, ...]
    kinds: tuple[str, ...]  # per object: fine, tool, none, zero-distance
    v73: bool
    # per object: its box (x1 y1 x2 y2, 1-based) and the pose it was rendered with (azimuth,
    # elevation, theta in degrees): what the synthetic detector of detection_rows starts from
    boxes: tuple[tuple[float, ...], ...] = ()
    poses: tuple[tuple[float, float, float], ...] = ()


@lru_cache(maxsize=64)
def class_models(cls: str, count: int) -> tuple[CadModel, ...]:
    """The ``count`` procedural models of ``cls`` (its stand-in's shapes, named after it);
    cached per process."""
    models = []
    for i in range(count):
        m = procedural_model(drawn_as(cls), i)
        models.append(CadModel(m.vertices, m.faces, m.keypoints, name=f"{cls}{i + 1:02d}", face_part=m.face_part))
    return tuple(models)


def image_name(index: int) -> str:
    """An ImageNet-like id (``n0xxxxxxx_N``), unique per index."""
    return f"n{4000000 + index // 50:08d}_{index % 50 + 1}"


def _split(rng: np.random.Generator, settings: Objectnet3dSettings) -> str:
    u = rng.uniform()
    return "test" if u < settings.test_fraction else "val" if u < settings.test_fraction + settings.val_fraction \
        else "train"


def _place(rng, cls: str, model: CadModel, width: int, height: int) -> Viewpoint:
    azimuth, elevation, theta = sample_pose(rng, drawn_as(cls))
    size = rng.uniform(0.3, 0.7) * min(width, height)
    distance = DEFAULT_VIEWPORT * 2.0 * model_radius(model) / max(size, 8.0)
    u, v = rng.uniform(0.2, 0.8) * width, rng.uniform(0.2, 0.8) * height
    return Viewpoint(azimuth, elevation, theta, distance, 1.0, DEFAULT_VIEWPORT, float(u) + 0.5, float(v) + 0.5)


def _viewpoint(rng, vp: Viewpoint, settings: Objectnet3dSettings) -> tuple[dict | None, str]:
    """The record's viewpoint struct (a plain dict, None for ``[]``) and its kind."""
    if rng.uniform() < settings.no_viewpoint_fraction:
        return None, "none"
    azimuth = vp.azimuth
    if rng.uniform() < settings.signed_azimuth_fraction and azimuth > 180.0:
        azimuth -= 360.0  # MATLAB's view: (-180, 180]
    viewport: float | None = vp.viewport
    if rng.uniform() < settings.empty_viewport_fraction:
        viewport = None  # the tool's default, 2000, is what the image was rendered with
    distance = vp.distance
    kind = "fine"
    if rng.uniform() < settings.zero_distance_fraction:
        distance, kind = 0.0, "zero-distance"
    if rng.uniform() < settings.tool_fraction:
        kind = "tool" if kind == "fine" else kind
        return {"azimuth_coarse": azimuth, "elevation_coarse": vp.elevation, "theta": vp.theta, "distance": distance,
                "px": vp.px, "py": vp.py, "focal": vp.focal, "viewport": viewport}, kind
    coarse = float(np.round(azimuth / 15.0) * 15.0), float(np.round(vp.elevation / 5.0) * 5.0)
    return {"azimuth_coarse": coarse[0], "elevation_coarse": coarse[1], "azimuth": azimuth, "elevation": vp.elevation,
            "distance": distance, "focal": vp.focal, "px": vp.px, "py": vp.py, "theta": vp.theta,
            "error": 0.0, "interval_azimuth": 0.0, "interval_elevation": 0.0, "num_anchor": 0.0,
            "viewport": viewport}, kind


def _shapenet(rng, cls: str, settings: Objectnet3dSettings) -> list[dict] | None:
    if rng.uniform() >= settings.shapenet_fraction:
        return None
    synset = SYNSET_OF.get(cls, "00000000")
    return [{"synset": synset, "selected": (f"{rng.integers(1 << 60):016x}",)}]


def make_image(item: ImageItem) -> MadeImage:
    """Render one image and its record (v5 or v7.3). Module-level for the process pool."""
    s = item.settings
    rng = np.random.default_rng([s.seed, item.index])
    long_side = int(rng.integers(s.image_min, s.image_max + 1))
    width, height = long_side, max(64, int(round(long_side * rng.choice([0.75, 1.0, 0.8]))))
    light, ambient = random_light(rng)
    count = int(rng.integers(1, s.max_objects + 1))
    classes = [str(rng.choice(s.classes)) for _ in range(count)]
    placed = []
    for cls in classes:
        mi = int(rng.integers(s.models_per_class))
        model = class_models(cls, s.models_per_class)[mi]
        vp = _place(rng, cls, model, width, height)
        assert model.face_part is not None
        colors = face_colors(model.face_part, part_palette(rng), rng)
        rendered = render_object(model, colors, vp, width, height, light, ambient, object_id=len(placed))
        placed.append((cls, mi, model, vp, rendered))
    depth = np.stack([p[4].depth for p in placed])
    owner = np.where(np.isfinite(depth.min(axis=0)), np.argmin(depth, axis=0), -1)
    image = background(rng, width, height)
    for k, p in enumerate(placed):
        image[owner == k] = p[4].color[owner == k]
    pixels = finish_image(image, rng)
    objects, kinds, poses = [], [], []
    for k, (cls, mi, model, vp, rendered) in enumerate(placed):
        rows, cols = np.nonzero(owner == k)
        if len(rows) == 0:
            continue  # wholly hidden behind the others: not annotated
        own, visible = int(rendered.mask.sum()), len(rows)
        uv = project_points(model.vertices, vp)
        truncated = bool(uv[:, 0].min() < 0.5 or uv[:, 1].min() < 0.5 or uv[:, 0].max() > width + 0.5
                         or uv[:, 1].max() > height + 0.5)
        viewpoint, kind = _viewpoint(rng, vp, s)
        obj = {"class": cls,
               "bbox": np.array([cols.min() + 1, rows.min() + 1, cols.max() + 1, rows.max() + 1], dtype=np.float64),
               "truncated": float(truncated), "occluded": float(visible < 0.8 * own), "difficult": visible < 100,
               "viewpoint": viewpoint, "cad_index": float(mi + 1)}
        shapenet = _shapenet(rng, cls, s)
        obj["shapenet"] = shapenet
        objects.append(obj)
        kinds.append(kind)
        poses.append((float(vp.azimuth), float(vp.elevation), float(vp.theta)))
    v73 = bool(rng.uniform() < s.v73_fraction)
    record = record_value(item.name + ".JPEG", width, height, objects)
    files = {image_path(item.name): encode_jpeg(pixels, s.jpeg_quality),
             annotation_path(item.name): record_bytes(record, v73)}
    return MadeImage(files=files, name=item.name, split=_split(rng, s), classes=tuple(o["class"] for o in objects),
                     kinds=tuple(kinds), v73=v73, boxes=tuple(tuple(float(v) for v in o["bbox"]) for o in objects),
                     poses=tuple(poses))


DETECTIONS = "detections"  # the synthetic detector's results in the release folder (not a folder of the real one)
DETECTED_SPLIT = "val"  # the toolbox evaluates Image_sets/val.txt


def detection_rows(classes: tuple[str, ...], made: list[MadeImage], seed: int) -> dict[str, list[tuple]]:
    """A synthetic detector's results on the ``val`` images, per class: ``(image id, x1, y1, x2,
    y2, score, azimuth, elevation, theta)`` with angles in degrees. Most objects are found once
    (box jittered by a few percent of its size, the rendered pose with a small or a large error),
    some twice (a duplicate), some not at all; each image gets a few false positives of random
    classes. Seeded by (seed, image index): the same images give the same rows."""
    rows: dict[str, list[tuple]] = {c: [] for c in classes}
    for index, m in enumerate(made):
        if m.split != DETECTED_SPLIT:
            continue
        rng = np.random.default_rng([seed, index, 7])
        for cls, box, pose in zip(m.classes, m.boxes, m.poses):
            if rng.uniform() < 0.1:
                continue  # missed
            for copy in range(1 + int(rng.uniform() < 0.15)):
                x1, y1, x2, y2 = box
                w, h = x2 - x1 + 1, y2 - y1 + 1
                j = rng.normal(0, 0.04, size=4) * np.array([w, h, w, h])
                jittered = (x1 + j[0], y1 + j[1], max(x1 + j[0], x2 + j[2]), max(y1 + j[1], y2 + j[3]))
                spread = 6.0 if rng.uniform() < 0.7 else 60.0
                angles = (pose[0] + rng.normal(0, spread), pose[1] + rng.normal(0, spread / 3),
                          pose[2] + rng.normal(0, spread / 4))
                score = float(rng.uniform(0.4, 1.0)) * (0.5 if copy else 1.0)
                rows[cls].append((m.name, *jittered, score, *angles))
        width = max(b[2] for b in m.boxes) if m.boxes else 200.0
        height = max(b[3] for b in m.boxes) if m.boxes else 200.0
        for _ in range(int(rng.integers(0, 3))):
            x1, y1 = float(rng.uniform(1, width * 0.7)), float(rng.uniform(1, height * 0.7))
            side = float(rng.uniform(10, max(11.0, 0.3 * min(width, height))))
            cls = str(rng.choice(classes))
            rows[cls].append((m.name, x1, y1, x1 + side, y1 + side, float(rng.uniform(0.0, 0.7)),
                              float(rng.uniform(0, 360)), float(rng.uniform(-10, 40)), 0.0))
    return rows


def record_value(filename: str, width: int, height: int, objects: list[dict]) -> dict:
    """The ``record`` of one image as plain values (dicts, lists, str, numbers, None for [])."""
    rows = []
    for o in objects:
        row = {k: v for k, v in o.items() if k != "shapenet"}
        row["shapenet"] = o.get("shapenet")
        rows.append(row)
    return {"folder": "Images", "filename": filename, "database": "ObjectNet3D",
            "imgsize": np.array([width, height, 3], dtype=np.float64), "objects": rows}


def _v5(value):
    """Plain values to what :func:`scipy.io.savemat` writes as MATLAB's types."""
    if value is None:
        return EMPTY
    if isinstance(value, dict):
        return struct({k: _v5(v) for k, v in value.items()})
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        return struct_array([{k: _v5(v) for k, v in item.items()} for item in value])
    if isinstance(value, tuple):  # a cell row
        cell = np.empty((1, len(value)), dtype=object)
        for i, item in enumerate(value):
            cell[0, i] = _v5(item)
        return cell
    if isinstance(value, np.ndarray):
        return value.reshape(1, -1) if value.ndim == 1 else value
    return value


def record_bytes(record: dict, v73: bool) -> bytes:
    """The annotation file of ``record``: MAT v7.3 or v5 (both deterministic bytes)."""
    return mat73_bytes({"record": record}) if v73 else mat_bytes({"record": _v5(record)})


def cad_plain(models: list[CadModel]) -> list[dict]:
    """The CAD struct array as plain values (for :func:`~posepipe.synth.mat73.mat73_bytes`)."""
    names: list[str] = []
    for m in models:
        names.extend(k for k in m.keypoints if k not in names)
    out = []
    for m in models:
        item: dict = {"vertices": np.asarray(m.vertices), "faces": np.asarray(m.faces, dtype=np.float64) + 1.0,
                      "pnames": tuple(names)}
        for name in names:
            item[name] = np.asarray(m.keypoints[name]).reshape(1, 3) if name in m.keypoints else None
        out.append(item)
    return out


def off_text(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    lines = ["OFF", f"{len(vertices)} {len(faces)} 0"]
    lines += [" ".join(f"{x:.6f}" for x in v) for v in vertices]
    lines += ["3 " + " ".join(str(int(i)) for i in f) for f in faces]
    return ("\n".join(lines) + "\n").encode()


def cad_files(cls: str, models: list[CadModel], v73: bool) -> dict[str, bytes]:
    """``CAD/mat/<cls>.mat`` (v5 or v7.3) and ``CAD/off/<cls>/NN.off`` / ``NN_<keypoint>.off``."""
    if v73:
        mat = mat73_bytes({cls: cad_plain(models)})
    else:
        mat = mat_bytes({cls: cad_class_struct(cls, models)})
    files = {f"CAD/mat/{cls}.mat": mat}
    for i, m in enumerate(models, 1):
        files[f"CAD/off/{cls}/{i:02d}.off"] = off_text(m.vertices, m.faces)
        for name, point in sorted(m.keypoints.items()):
            files[f"CAD/off/{cls}/{i:02d}_{name}.off"] = off_text(np.asarray(point).reshape(1, 3), np.zeros((0, 3)))
    return files


def list_files(classes: tuple[str, ...], made: list[MadeImage]) -> dict[str, bytes]:
    """``Image_sets/classes.txt`` and ``Image_sets/{train,val,test}.txt`` (ids in index order)."""
    files = {CLASSES_FILE: "".join(f"{c}\n" for c in classes).encode()}
    for split in ("train", "val", "test"):
        files[f"Image_sets/{split}.txt"] = "".join(f"{m.name}\n" for m in made if m.split == split).encode()
    return files


def summary_lines(classes: tuple[str, ...], made: list[MadeImage]) -> list[str]:
    lines = ["class          objects  train    val   test  tool-angles  no-viewpoint  distance-0"]
    for cls in classes:
        pairs = [(m, k) for m in made for c, k in zip(m.classes, m.kinds) if c == cls]
        by_split = {sp: sum(1 for m, _ in pairs if m.split == sp) for sp in ("train", "val", "test")}
        kinds = [k for _, k in pairs]
        lines.append(f"{cls:14s} {len(pairs):7d} {by_split['train']:6d} {by_split['val']:6d} {by_split['test']:6d}"
                     f" {kinds.count('tool'):12d} {kinds.count('none'):13d} {kinds.count('zero-distance'):11d}")
    lines.append(f"{len(made)} images, {sum(m.v73 for m in made)} records as MAT v7.3")
    return lines


def write_all(out: Path, files: dict[str, bytes]) -> None:
    from posepipe.core.files import write_bytes_atomically

    for rel, data in files.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomically(out / rel, data)
