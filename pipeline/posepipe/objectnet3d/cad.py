"""ObjectNet3D CAD models: ``CAD/mat/<cls>.mat`` or, where absent, ``CAD/off/<cls>/NN.off``.

``CAD/mat/<cls>.mat`` holds the struct array of Pascal3D+'s ``CAD/<cls>.mat`` (``vertices``,
1-based ``faces``, ``pnames`` and one field per keypoint), MAT v5 or v7.3, read by
:func:`posepipe.pascal3d.cad.read_cad_mat`. ``CAD/off/<cls>/NN.off`` holds model NN (its
``cad_index``, two digits) as an OFF mesh, 0-based faces, and ``NN_<keypoint>.off`` one keypoint
each (the toolbox's ``draw_cad_off_file.m``): its first vertex is the point.

Convention: the CAD frame of Pascal3D+ (posepipe.pascal3d.cad): the same camera model and angles.
Convention: a model's position in the list of :func:`load_cad_class` is its ``cad_index - 1``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError
from posepipe.pascal3d.cad import CadModel, load_off, read_cad_mat

_MODEL = re.compile(r"^(\d+)$")
_KEYPOINT = re.compile(r"^(\d+)_(.+)$")


def mat_path(root: Path | str, cls: str) -> Path:
    return Path(root) / "CAD" / "mat" / f"{cls}.mat"


def off_dir(root: Path | str, cls: str) -> Path:
    return Path(root) / "CAD" / "off" / cls


def cad_sources(root: Path | str, cls: str) -> list[Path]:
    """The files :func:`load_cad_class` reads: the ``.mat`` file, else the models' (and their
    keypoints') ``.off`` files, in ``cad_index`` order; [] when the class has none."""
    mat = mat_path(root, cls)
    if mat.is_file():
        return [mat]
    folder = off_dir(root, cls)
    if not folder.is_dir():
        return []
    models = sorted((int(m.group(1)), p) for p in folder.glob("*.off") if (m := _MODEL.match(p.stem)))
    keypoints = sorted((int(m.group(1)), m.group(2), p) for p in folder.glob("*.off")
                       if (m := _KEYPOINT.match(p.stem)))
    return [p for _, p in models] + [p for _, _, p in keypoints]


def load_cad_class(root: Path | str, cls: str) -> list[CadModel]:
    """The CAD models of one class, in ``cad_index`` order (raises :class:`InputError` naming the
    file when it is missing or malformed)."""
    sources = cad_sources(root, cls)
    if not sources:
        raise InputError(f"no CAD models for class {cls!r}", path=mat_path(root, cls),
                         hint=f"expected {mat_path(root, cls)} or {off_dir(root, cls)}/NN.off")
    if sources[0].suffix == ".mat":
        return read_cad_mat(sources[0], cls)
    models: dict[int, CadModel] = {}
    for path in sources:
        if (m := _MODEL.match(path.stem)):
            models[int(m.group(1))] = load_off(path, name=f"{cls}{path.stem}")
    numbers = sorted(models)
    if numbers != list(range(1, len(numbers) + 1)):
        raise InputError(f"CAD models of {cls!r} are numbered {numbers}, expected 01 .. {len(numbers):02d}",
                         path=off_dir(root, cls))
    for path in sources:
        if (m := _KEYPOINT.match(path.stem)) and int(m.group(1)) in models:
            point = load_off_point(path)
            models[int(m.group(1))].keypoints[m.group(2)] = point
    return [models[n] for n in numbers]


def load_off_point(path: Path) -> np.ndarray:
    """The first vertex of a keypoint's OFF file (``NN_<keypoint>.off``)."""
    tokens = " ".join(line.split("#", 1)[0] for line in Path(path).read_text(errors="replace").splitlines()).split()
    try:
        if not tokens or not tokens[0].upper().endswith("OFF") or int(tokens[1]) < 1:
            raise ValueError
        return np.array(tokens[4:7], dtype=np.float64).reshape(3)
    except (IndexError, ValueError):
        raise InputError("not a keypoint OFF file (an 'OFF' header and at least one vertex)", path=path) from None
