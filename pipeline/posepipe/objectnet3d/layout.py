"""Facts of the ObjectNet3D release layout (the toolbox, yuxng/ObjectNet3D_toolbox).

Paths are relative to a release root::

    Images/<id>.JPEG                 every image in one folder
    Annotations/<id>.mat             one record per image, objects of several classes (MAT v5 or v7.3)
    Image_sets/classes.txt           the class names, one a line (100 in the release)
    Image_sets/{train,val,test}.txt  the image ids of each global split, one a line
    CAD/mat/<cls>.mat                the CAD models of a class (variable <cls>, a struct array)
    CAD/off/<cls>/NN.off             the same models as OFF meshes (NN = cad_index, two digits)
    CAD/off/<cls>/NN_<keypoint>.off  a model's keypoint (anchor point) as a one-vertex OFF file

The class list is the release's own (``classes.txt``), not a constant of posepipe.
"""

from __future__ import annotations

from pathlib import Path

from posepipe.core.errors import InputError, did_you_mean

DATASET = "objectnet3d"
IMAGES = "Images"
ANNOTATIONS = "Annotations"
IMAGE_SETS = "Image_sets"
CLASSES_FILE = f"{IMAGE_SETS}/classes.txt"
SPLIT_LISTS = ("train", "val", "test")
IMAGE_EXTENSION = ".JPEG"
SOURCE = "imagenet"  # every ObjectNet3D image comes from ImageNet (the ``source`` column of annotations.h5)
# The annotation tool's viewport where a record leaves it empty (annotate_pose.m; Pascal3D+'s is 3000).
DEFAULT_VIEWPORT = 2000.0


def image_path(image_id: str) -> str:
    return f"{IMAGES}/{image_id}{IMAGE_EXTENSION}"


def annotation_path(image_id: str) -> str:
    return f"{ANNOTATIONS}/{image_id}.mat"


def split_list_path(root: Path | str, name: str) -> Path:
    return Path(root) / IMAGE_SETS / f"{name}.txt"


def read_id_list(path: Path | str) -> list[str]:
    """The ids of a list file (the first word of each non-empty line, a file extension dropped),
    in file order without duplicates."""
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        raise InputError("list not found", path=path, hint="check --root") from None
    except OSError as exc:
        raise InputError(f"cannot read list: {exc.strerror}", path=path) from None
    seen: dict[str, None] = {}
    for line in text.splitlines():
        words = line.split()
        if words:
            seen.setdefault(Path(words[0]).stem if words[0].endswith(IMAGE_EXTENSION) else words[0], None)
    return list(seen)


def read_classes(root: Path | str) -> tuple[str, ...]:
    """The class names of ``Image_sets/classes.txt``, in its order."""
    path = Path(root) / CLASSES_FILE
    classes = tuple(read_id_list(path))
    if not classes:
        raise InputError("class list is empty", path=path)
    return classes


def check_classes(names, known: tuple[str, ...], path: Path | str | None = None) -> list[str]:
    """``names`` in the release's order; an unknown name is refused with the closest known one."""
    for name in names:
        if name not in known:
            raise InputError(f"unknown class {name!r}", path=path,
                             hint=did_you_mean(name, known, f"{len(known)} classes in {CLASSES_FILE}"))
    wanted = set(names)
    return [c for c in known if c in wanted]


# ShapeNetCore synsets (WordNet offsets of ShapeNetCore v2's taxonomy) of ObjectNet3D classes that
# are not Pascal3D+'s: the folders a rendered set names them by, as Render-for-CNN names Pascal3D+'s
# 12 (:data:`posepipe.pascal3d.layout.SYNSETS`). The records' ``shapenet`` field names the synset of
# the classes the release aligned with ShapeNet; a class without one here is not rendered.
SHAPENET_SYNSETS: dict[str, str] = {
    "bed": "02818832", "bench": "02828884", "can": "02946921", "cup": "03797390", "desk_lamp": "03636649",
    "jar": "03593526", "laptop": "03642806", "trash_bin": "02747177",
}


def synset_table() -> dict[str, str]:
    """Class -> ShapeNetCore synset of every class a rendered set can hold: Pascal3D+'s 12, then
    ObjectNet3D's :data:`SHAPENET_SYNSETS`."""
    from posepipe.pascal3d.layout import SYNSETS

    return {**SYNSETS, **SHAPENET_SYNSETS}


def render_class_number(cls: str) -> int:
    """A class's number in the rendered set's seeds: its position in Pascal3D+'s 12 (as
    Render-for-CNN's recipe always drew them), then 12 + its position in :data:`SHAPENET_SYNSETS`."""
    from posepipe.pascal3d.layout import CLASSES

    if cls in CLASSES:
        return CLASSES.index(cls)
    return len(CLASSES) + list(SHAPENET_SYNSETS).index(cls)
