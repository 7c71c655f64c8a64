"""Reading the jitter stage's inputs: the crops of ``crops.h5`` and their objects in ``annotations.h5``.

Every problem is an :class:`~posepipe.core.errors.InputError` naming the file, raised before any
work starts: a missing file or column, an object row out of range, a crop whose CAD model
is missing, a split with no crops.

Convention: angles in degrees, bbox 1-based, homographies between 0-based pixels (see
    docs/contracts.md). Optional columns used when present: crops.h5 ``bbox`` (the box that was
    cut; else the crop's whole region) and ``turn`` (label rotation of perspective crops, else
    the identity); annotations.h5 ``record_width``/``record_height`` and ``quarter_turns`` (how
    the photo is decoded, as the crop stage does).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import overload

import h5py
import numpy as np

from posepipe.core.errors import InputError
from posepipe.geometry.camera import Viewpoint
from posepipe.io import contracts as C
from posepipe.io.h5 import read_strings, recorded_root
from posepipe.jitter.homographies import CropFrame
from posepipe.jitter.worker import WorkItem, find_cad_group
from posepipe.names import ANGLE_KEYS

CROP_COLUMNS = ("object", "homography", "split")
VIEWPOINT_COLUMNS = ANGLE_KEYS + ("distance", "focal", "viewport", "px", "py")  # Viewpoint's fields, in order
OBJECT_COLUMNS = ("image", "class") + VIEWPOINT_COLUMNS + ("cad_index", "width", "height")


class WorkItems(Sequence):
    """The work items of chosen crops, each made when it is asked for (from the crops' and
    objects' columns), so that a selection of N crops holds N crop rows, not N items: the jitter
    stage's memory stays bounded by the items in flight. Indexing and iteration give
    :class:`~posepipe.jitter.worker.WorkItem`; :meth:`pick` a lazy sub-selection."""

    def __init__(self, rows: np.ndarray, crops: _Crops, objects: _Objects):
        self.rows = np.asarray(rows, dtype=np.int64)
        self._crops, self._objects = crops, objects

    def __len__(self) -> int:
        return len(self.rows)

    @overload
    def __getitem__(self, index: int) -> WorkItem: ...

    @overload
    def __getitem__(self, index: slice) -> WorkItems: ...

    def __getitem__(self, index):
        if isinstance(index, slice):
            return WorkItems(self.rows[index], self._crops, self._objects)
        crop = int(self.rows[index])
        return _work_item(crop, int(self._crops.object[crop]), self._crops, self._objects)

    def pick(self, positions) -> WorkItems:
        """The items at ``positions`` (of this selection), lazily."""
        return WorkItems(self.rows[np.asarray(positions, dtype=np.int64)], self._crops, self._objects)


class Paired(Sequence):
    """``(first, item)`` for each item of a :class:`WorkItems`, made when asked for (the jitter
    workers' jobs)."""

    def __init__(self, first, items: WorkItems):
        self.first, self.items = first, items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return Paired(self.first, self.items[index])
        return self.first, self.items[index]


@dataclass
class Selection:
    """The work items of the selected crops (made on demand), and what was left out."""

    items: WorkItems
    crop_size: int
    root: Path | None
    without_viewpoint: int = 0


def _require(group, names, path: Path, where: str, contract: str) -> None:
    for name in names:
        if name not in group:
            raise InputError(f"{where} has no {name!r} column", path=path, hint=C.rerun_hint(contract))


def _crop_size(fh: h5py.File, path: Path) -> int:
    if "images" in fh and fh["images"].ndim == 4:
        return int(fh["images"].shape[1])
    if "size" in fh.attrs:
        return int(fh.attrs["size"])
    raise InputError("crops.h5 has neither 'images' nor a 'size' attribute, so the crop size is unknown", path=path)


@dataclass
class _Crops:
    """The columns of crops.h5 the jitter stage reads (``bbox`` and ``turn`` None when absent)."""

    size: int
    split: np.ndarray
    object: np.ndarray
    homography: np.ndarray
    bbox: np.ndarray | None
    turn: np.ndarray | None


def _read_crops(path: Path) -> _Crops:
    with C.open_input(path, "crops") as fh:
        _require(fh, CROP_COLUMNS, path, "crops.h5", "crops")
        crops = _Crops(size=_crop_size(fh, path), split=np.array(read_strings(fh["split"]), dtype=object),
                       object=np.asarray(fh["object"][()], dtype=np.int64),
                       homography=np.asarray(fh["homography"][()], dtype=np.float64),
                       bbox=np.asarray(fh["bbox"][()], dtype=np.float64) if "bbox" in fh else None,
                       turn=np.asarray(fh["turn"][()], dtype=np.float64) if "turn" in fh else None)
    if crops.homography.shape != (len(crops.object), 3, 3):
        raise InputError(f"crops.h5 'homography' has shape {crops.homography.shape}, "
                         f"expected ({len(crops.object)}, 3, 3)",
                         path=path)
    return crops


def _chosen_rows(crops: _Crops, splits, crop_rows, path: Path, available: tuple[str, ...]) -> np.ndarray:
    """The crops.h5 rows of ``splits`` (all for an empty list), or exactly ``crop_rows``."""
    if crop_rows is not None:
        return np.asarray(crop_rows, dtype=np.int64)
    wanted = list(splits)
    rows = np.flatnonzero(np.isin(crops.split, wanted)) if wanted else np.arange(len(crops.object))
    if len(rows) == 0:
        raise InputError(f"crops.h5 has no crops of split {', '.join(wanted)}", path=path,
                         hint=f"splits in the file: {', '.join(available) or 'none (it is empty)'}")
    return rows


@dataclass
class _Objects:
    """The columns of annotations.h5 ``objects`` the jitter stage reads, and the dataset root."""

    columns: dict[str, np.ndarray]
    classes: list[str]
    images: list[str]
    has_viewpoint: np.ndarray
    expected: np.ndarray | None  # (N, 2) record width, height
    quarter_turns: np.ndarray | None
    root: Path | None


def _read_objects(fh: h5py.File, path: Path, objects_of_rows: np.ndarray, need_images: bool,
                  crops_path: Path) -> _Objects:
    g = fh["objects"]
    _require(g, OBJECT_COLUMNS, path, "annotations.h5 objects", "annotations")
    count = int(g["class"].shape[0])
    bad = objects_of_rows[(objects_of_rows < 0) | (objects_of_rows >= count)]
    if len(bad):
        raise InputError(f"crops.h5 names object {int(bad[0])}, but annotations.h5 has {count} objects",
                         path=crops_path,
                         hint=f"crops.h5 and annotations.h5 are from different runs; {C.rerun_hint('crops')}")
    objects = _Objects(
        columns={name: g[name][()] for name in OBJECT_COLUMNS if name not in ("image", "class")},
        classes=read_strings(g["class"]), images=read_strings(g["image"]),
        has_viewpoint=np.asarray(g["has_viewpoint"][()], dtype=bool) if "has_viewpoint" in g
        else np.ones(count, dtype=bool),
        expected=(np.stack([g["record_width"][()], g["record_height"][()]], -1)
                  if "record_width" in g and "record_height" in g else None),
        quarter_turns=np.asarray(g["quarter_turns"][()]) if "quarter_turns" in g else None,
        root=recorded_root(path, fh, must_exist=need_images))
    if need_images and objects.root is None:
        raise InputError("annotations.h5 has no 'root' attribute, so the source images cannot be found",
                         path=path, hint=C.rerun_hint("annotations"))
    return objects


def _has_viewpoint(objects: _Objects, obj: int) -> bool:
    distance = float(objects.columns["distance"][obj])
    return bool(objects.has_viewpoint[obj]) and np.isfinite(distance) and distance > 0


def _work_item(crop: int, obj: int, crops: _Crops, objects: _Objects) -> WorkItem:
    columns = objects.columns
    viewpoint = Viewpoint(*(float(columns[n][obj]) for n in VIEWPOINT_COLUMNS))
    frame = CropFrame.of_crop(crops.homography[crop], crops.size, None if crops.bbox is None else crops.bbox[crop],
                              None if crops.turn is None else crops.turn[crop])
    expected = None
    if objects.expected is not None and objects.expected[obj].min() > 0:
        expected = (int(objects.expected[obj][0]), int(objects.expected[obj][1]))
    return WorkItem(crop=crop, object=obj, cls=objects.classes[obj], split=str(crops.split[crop]),
                    cad_index=int(columns["cad_index"][obj]), viewpoint=viewpoint,
                    image_size=(int(columns["width"][obj]), int(columns["height"][obj])), crop_frame=frame,
                    image_path=str(objects.root / objects.images[obj]) if objects.root is not None else None,
                    expected_size=expected,
                    quarter_turns=0 if objects.quarter_turns is None else int(objects.quarter_turns[obj]))


def select_crops(crops_path: Path, annotations_path: Path, splits=None, crop_rows=None,
                 need_images: bool = False) -> Selection:
    """Work items for the crops of ``splits`` (or exactly ``crop_rows``), in crops.h5 order.

    Objects without a 3D viewpoint (``has_viewpoint`` false or ``distance`` 0) are left out
    and counted. ``need_images``: check that the dataset root is known (materialising).
    """
    crops_path, annotations_path = Path(crops_path), Path(annotations_path)
    crops = _read_crops(crops_path)
    available = tuple(sorted(set(crops.split.tolist())))
    rows = _chosen_rows(crops, splits, crop_rows, crops_path, available)
    with C.open_input(annotations_path, "annotations", require=("objects/",)) as fh:
        objects = _read_objects(fh, annotations_path, crops.object[rows], need_images, crops_path)
        kept, without_viewpoint, checked = [], 0, {}
        for crop in rows.tolist():
            obj = int(crops.object[crop])
            if not _has_viewpoint(objects, obj):
                without_viewpoint += 1
                continue
            cls, cad_index = objects.classes[obj], int(objects.columns["cad_index"][obj])
            if (cls, cad_index) not in checked:
                checked[(cls, cad_index)] = find_cad_group(fh, cls, cad_index) is not None
            if not checked[(cls, cad_index)]:
                raise InputError(f"crop {crop} (object {obj}, {cls}) needs CAD model cad/{cls}/{cad_index}, "
                                 "which annotations.h5 does not have", path=annotations_path,
                                 hint=C.rerun_hint("annotations", suffix=" with the release's CAD folder"))
            kept.append(crop)
    items = WorkItems(np.asarray(kept, dtype=np.int64), crops, objects)
    if need_images:
        assert objects.root is not None
        for path in dict.fromkeys(str(objects.root / objects.images[int(crops.object[c])]) for c in kept):
            if not Path(path).is_file():
                raise InputError("source image not found", path=path,
                                 hint=f"annotations.h5 attr root is {objects.root}; is the dataset still there?")
    return Selection(items=items, crop_size=crops.size, root=objects.root, without_viewpoint=without_viewpoint)
