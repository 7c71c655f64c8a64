"""ShapeNetCore's folder layouts and Render-for-CNN's view files.

ShapeNetCore v1: ``ROOT/<synset>/<model_id>/model.obj`` with ``model.mtl`` and ``images/`` beside
it; v2: ``ROOT/<synset>/<model_id>/models/model_normalized.obj`` with its ``.mtl``, textures in
``ROOT/<synset>/<model_id>/images/``. The 12 classes are Render-for-CNN's synsets
(:data:`posepipe.pascal3d.layout.SYNSETS`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from posepipe.core.errors import InputError, did_you_mean
from posepipe.geometry.textured_mesh import TexturedMesh
from posepipe.objectnet3d.layout import synset_table
from posepipe.pascal3d.layout import CLASSES, SYNSETS, check_class
from posepipe.shapenet.obj import DEFAULT_MAX_FACES, ModelError, read_obj

V1_OBJ = "model.obj"
V2_OBJ = "models/model_normalized.obj"


@dataclass(frozen=True)
class ModelRef:
    """One ShapeNet model: its class, synset, model id (the folder's name) and OBJ file."""

    cls: str
    synset: str
    model_id: str
    obj_path: Path

    @property
    def model_dir(self) -> Path:
        return self.obj_path.parent.parent if self.obj_path.parent.name == "models" else self.obj_path.parent


def _is_shapenet(root: Path) -> bool:
    return any((root / s).is_dir() for s in synset_table().values())


def check_rendered_class(name: str) -> str:
    """``name``, a class with a ShapeNet synset (:func:`posepipe.objectnet3d.layout.synset_table`),
    or the one-line :class:`InputError`."""
    if name in CLASSES:
        return check_class(name)
    known = list(synset_table())
    if name not in known:
        raise InputError(f"unknown class {name!r} (no ShapeNet synset)",
                         hint=did_you_mean(name, known, f"classes: {', '.join(known)}"))
    return name


def find_models(root: Path | str, classes=CLASSES) -> dict[str, list[ModelRef]]:
    """The models of each class in a ShapeNetCore v1 or v2 folder, sorted by model id.

    A class whose synset folder is absent has no models. A model folder with neither a v1 nor a
    v2 OBJ is listed with the v1 path, so that loading it reports it. A folder with none of the
    12 synset folders is not ShapeNet: one InputError naming it.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("ShapeNetCore folder not found", path=root)
    if not _is_shapenet(root):
        inner = sorted(p for p in root.iterdir() if p.is_dir() and _is_shapenet(p)) if root.is_dir() else []
        hint = f"did you mean {inner[0]}?" if inner else \
            f"expected synset folders such as {SYNSETS['car']}/ (car) or {SYNSETS['chair']}/ (chair)"
        raise InputError("not a ShapeNetCore folder: none of Render-for-CNN's 12 synset folders is in it",
                         path=root, hint=hint)
    found: dict[str, list[ModelRef]] = {}
    synsets = synset_table()
    for cls in classes:
        check_rendered_class(cls)
        folder = root / synsets[cls]
        refs = []
        if folder.is_dir():
            for model_dir in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
                v2 = model_dir / V2_OBJ
                obj = v2 if v2.is_file() and not (model_dir / V1_OBJ).is_file() else model_dir / V1_OBJ
                refs.append(ModelRef(cls, synsets[cls], model_dir.name, obj))
        found[cls] = refs
    return found


def load_model(ref: ModelRef, max_faces: int = DEFAULT_MAX_FACES) -> TexturedMesh:
    """One model's OBJ, materials and textures (OBJ frame), or one :class:`ModelError` naming the file."""
    if not ref.obj_path.is_file():
        raise ModelError(f"no {V1_OBJ} (ShapeNetCore v1) or {V2_OBJ} (v2) in the model folder", path=ref.model_dir)
    return read_obj(ref.obj_path, ref.model_dir, max_faces=max_faces)


@dataclass(frozen=True)
class View:
    """One line of a Render-for-CNN view file: degrees, degrees, degrees, model units."""

    azimuth: float
    elevation: float
    theta: float
    distance: float


def read_views(path: Path | str) -> list[View]:
    """A Render-for-CNN view-parameter file: ``azimuth elevation theta distance`` a line
    (spaces or tabs; blank lines and ``#`` comments skipped). A bad line: one InputError naming
    the file and the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise InputError(f"cannot read the view file ({err.strerror or err})", path=path) from None
    views = []
    for number, line in enumerate(text.splitlines(), 1):
        body = line.split("#", 1)[0].strip()
        if not body:
            continue
        parts = body.split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(parts) != 4 or len(values) != 4 or not all(v == v and abs(v) != float("inf") for v in values):
            raise InputError(f"line {number}: expected 'azimuth elevation theta distance' (4 numbers), "
                             f"got {body[:60]!r}", path=path)
        if values[3] <= 0:
            raise InputError(f"line {number}: the distance must be positive, got {parts[3]}", path=path)
        if not -90.0 < values[1] < 90.0:
            raise InputError(f"line {number}: the elevation must be inside (-90, 90), got {parts[1]}", path=path)
        views.append(View(*values))
    if not views:
        raise InputError("the view file has no views", path=path)
    return views
