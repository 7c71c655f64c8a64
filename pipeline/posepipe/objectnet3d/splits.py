"""ObjectNet3D's global split lists turned into posepipe's train / val / test.

The release has one list per split for all classes (``Image_sets/{train,val,test}.txt``, image
ids); its test labels are not public and the toolbox evaluates on ``val``. The protocol
(:class:`SplitRule`): ``train`` is the release's ``train_list`` less a share of its images, that
share (``validation_share``) is ``val``, and the release's ``test_list`` (``val`` by default) is
``test``. Images of no list named there are in no split ("").

Convention: the validation share is drawn per image, not per object (all objects of an image are
    in one split): image ``id`` is in ``val`` when the first 8 bytes of SHA-256 of
    ``"{validation_seed}:{id}"``, as a fraction of 2**64, are below ``validation_share``. The draw
    depends on the image alone, so selecting other classes keeps every image where it was.
Convention: an image in both lists goes to ``test`` (a test image never leaks into training);
    such images are counted (``conflicts``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

from posepipe.objectnet3d.layout import read_id_list, split_list_path
from posepipe.pascal3d.splits import SplitTable


@dataclass(frozen=True)
class SplitRule:
    train_list: str = "train"
    test_list: str = "val"
    validation_share: float = 0.1
    validation_seed: int = 0

    def describe(self) -> dict[str, str]:
        """The rule as the ``splits`` attribute of annotations.h5 records it."""
        share = f"{self.validation_share:g} of Image_sets/{self.train_list}.txt (seed {self.validation_seed})"
        return {"train": f"Image_sets/{self.train_list}.txt less the validation share", "val": share,
                "test": f"Image_sets/{self.test_list}.txt"}


def in_validation_share(image_id: str, share: float, seed: int) -> bool:
    digest = hashlib.sha256(f"{seed}:{image_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64 < share


@dataclass
class GlobalSplits(SplitTable):
    """The split of every listed image id (:meth:`split_of` ignores class and source: the lists
    are global)."""

    by_id: dict[str, str] = field(default_factory=dict)

    def split_of(self, cls: str, kind: str, basename: str) -> str:
        return self.by_id.get(basename, "")


def build_global_splits(root: Path | str, rule: SplitRule) -> GlobalSplits:
    """Read the rule's two lists (a missing one raises :class:`InputError` naming it)."""
    table = GlobalSplits()
    test_path, train_path = split_list_path(root, rule.test_list), split_list_path(root, rule.train_list)
    test_ids = read_id_list(test_path)
    train_ids = read_id_list(train_path)
    table.files += [train_path, test_path]
    for image_id in test_ids:
        table.by_id[image_id] = "test"
    for image_id in train_ids:
        if image_id in table.by_id:
            table.conflicts += 1
            continue
        table.by_id[image_id] = ("val" if in_validation_share(image_id, rule.validation_share, rule.validation_seed)
                                 else "train")
    return table
