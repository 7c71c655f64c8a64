"""A Render-for-CNN image tree (``syn_images_cropped_bkg_overlaid``) indexed and resized into ``rendered.h5``.

:func:`index_tree` finds the images of the 12 classes by their synset folders and parses their
file names (:func:`parse_name`); :func:`sample` draws a seeded sample a class;
:func:`resize_one` decodes and resizes one image (in worker processes); :func:`write_rendered`
writes the file of docs/contracts.md ("rendered.h5").

Convention: degrees for angles; ``theta = wrap(-tilt)`` to (-180, 180]; rotations act on
    column vectors (object to camera), ``rotation`` camera and ``rotation_paper`` paper
    (posepipe.geometry).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.so3 import rotation_columns, viewpoint_to_rotmat, wrap_degrees
from posepipe.io.h5 import write_strings
from posepipe.io.image_stacks import create_image_stack, encode_chunk, write_chunk
from posepipe.names import ANGLE_KEYS, CONVENTIONS
from posepipe.pascal3d.layout import CLASS_OF_SYNSET, CLASSES

NAME = re.compile(r"^(?P<synset>\d{8})_(?P<model>[0-9A-Za-z]+)_a(?P<a>-?\d+)_e(?P<e>-?\d+)_t(?P<t>-?\d+)"
                  r"_d(?P<d>-?\d+)\.(?P<ext>png|jpg|jpeg|PNG|JPG|JPEG)$")
EXTENSIONS = {".png", ".jpg", ".jpeg"}
NUMBER_COLUMNS = ANGLE_KEYS + ("distance", "tilt")


@dataclass(frozen=True)
class Entry:
    """One image kept for ``rendered.h5``: its class, path relative to the tree and name fields."""

    cls: str
    path: str
    fields: dict


def parse_name(name: str) -> dict | None:
    """The fields of a Render-for-CNN file name, or None when it does not parse.

    Convention: degrees; ``theta = wrap(-tilt)`` to (-180, 180].
    """
    m = NAME.match(name)
    if not m:
        return None
    tilt = float(m.group("t"))
    return {"synset": m.group("synset"), "model": m.group("model"), "azimuth": float(m.group("a")),
            "elevation": float(m.group("e")), "tilt": tilt, "theta": float(wrap_degrees(-tilt)),
            "distance": float(m.group("d"))}


def _why_refused(rel: str, folder: str, cls: str | None, fields: dict | None) -> str | None:
    """Why an image file of ``folder`` is left out, or None when it is kept."""
    parts = Path(rel).parts
    if fields is None:
        return "name is not {synset}_{md5}_a{az}_e{el}_t{tilt}_d{dist}.{png|jpg}"
    if cls is None:
        return f"folder {folder} is not the synset of one of the 12 classes"
    if fields["synset"] != folder or (len(parts) == 3 and fields["model"] != parts[1]):
        return "synset or model id in the name disagrees with its folders"
    return None


def index_tree(tree: Path, classes: list[str]) -> tuple[dict[str, list[tuple[str, dict]]], list[tuple[str, str]]]:
    """``({class: [(relative path, fields), ...] in path order}, [(relative path, why), ...] bad)``."""
    found: dict[str, list] = {c: [] for c in classes}
    bad: list[tuple[str, str]] = []
    for synset_dir in sorted(p for p in tree.iterdir() if p.is_dir()):
        cls = CLASS_OF_SYNSET.get(synset_dir.name)
        if cls is not None and cls not in classes:
            continue
        for path in sorted(p for p in synset_dir.rglob("*") if p.is_file()):
            if path.suffix.lower() not in EXTENSIONS:
                continue  # e.g. a README or a .txt list beside the images
            rel = path.relative_to(tree).as_posix()
            fields = parse_name(path.name)
            why = _why_refused(rel, synset_dir.name, cls, fields)
            if why is None:
                found[cls].append((rel, fields))
            else:
                bad.append((rel, why))
    return found, bad


def sample(found: dict[str, list], per_class: int, seed: int) -> list[Entry]:
    """The kept images in class then path order; ``per_class > 0``: a sample of that many a class,
    seeded per class."""
    out = []
    for cls, entries in found.items():
        if per_class > 0 and len(entries) > per_class:
            rng = np.random.default_rng([int(seed), CLASSES.index(cls)])
            chosen = np.sort(rng.choice(len(entries), size=per_class, replace=False))
            entries = [entries[i] for i in chosen]
        out += [Entry(cls, rel, fields) for rel, fields in entries]
    return out


def resize_one(item: tuple) -> tuple:
    """Decode and resize one image; returns ``(gzip chunk bytes, None)`` or ``(None, error line)``."""
    import cv2

    from posepipe.geometry.crops import crop_image
    from posepipe.io.images import read_image_rgb

    cv2.setNumThreads(1)
    path, size, level = item
    try:
        image = read_image_rgb(path)
    except InputError as exc:
        return None, exc.line()
    h, w = image.shape[:2]
    crop = crop_image(image, [1, 1, w, h], size, "stretch")
    return encode_chunk(crop, level), None


def write_rendered(path: Path, entries: list[Entry], chunks: Iterable[tuple], size: int, level: int, root: str,
                   unreadable: Callable[[int, str], None]) -> list[Entry]:
    """Write ``rendered.h5``: the resized images as they arrive (``chunks``, the results of
    :func:`resize_one` in entry order), then each kept image's class, model, path, angles and
    rotations; ``root``: the stored ``root`` attr. ``unreadable(k, error line)`` is told of
    each entry whose image could not be read (it may raise); returns the kept entries."""
    kept: list[Entry] = []
    with h5py.File(path, "w", track_order=True) as out:
        images = create_image_stack(out, "images", len(entries), size, level)
        for k, (chunk, error) in enumerate(chunks):
            if chunk is None:
                unreadable(k, error)
                continue
            write_chunk(images, len(kept), chunk)
            kept.append(entries[k])
        if len(kept) < len(entries):
            images.resize(len(kept), axis=0)
        write_strings(out, "class", [e.cls for e in kept])
        write_strings(out, "model", [e.fields["model"] for e in kept])
        write_strings(out, "path", [e.path for e in kept])
        columns = {k: np.array([e.fields[k] for e in kept], dtype=np.float64) for k in NUMBER_COLUMNS}
        for name, values in columns.items():
            out.create_dataset(name, data=values)
        angles = [columns[k] for k in ANGLE_KEYS]
        camera, paper = (viewpoint_to_rotmat(*angles, c).reshape(-1, 3, 3) for c in CONVENTIONS)
        for name, values in rotation_columns(camera, paper).items():
            out.create_dataset(name, data=values)
        out.attrs["root"] = root
        out.attrs["size"] = size
    return kept
