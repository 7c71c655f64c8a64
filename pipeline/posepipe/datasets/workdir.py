"""``open_workdir(path)``: every prepared dataset of a work directory (see :mod:`posepipe.datasets`).

Convention: camera or paper (posepipe.geometry), chosen by ``convention``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.datasets.h5sets import CropsDataset, JitterDataset, RenderedDataset, default_classes, target_column
from posepipe.io import contracts as C


@dataclass
class Workdir:
    """The datasets of a work directory (None where the file is absent) and their paths."""

    path: Path
    crops: CropsDataset | None
    rendered: RenderedDataset | None
    jitter: JitterDataset | None
    paths: dict[str, Path] = field(default_factory=dict)

    def split(self, name: str = "test") -> CropsDataset:
        """The crops of one split, as a dataset with the same target, convention and dictionary."""
        if self.crops is None:
            raise InputError("has no crops.h5", path=self.path, hint=C.first_hint("crops"))
        c = self.crops
        return CropsDataset(c.path, target=c.target, convention=c.convention, transform=c.transform,
                            image_size=c.image_size, classes=c.classes, split=name,
                            dictionary=None if c.dictionary is None else c.dictionary.path)

    def balanced_sampler(self, r: int = 4, sources: str = "both", **kwargs):
        """:class:`BalancedBatchSampler` over rendered.h5 and jitter.h5 (``sources``: both | rendered | real)."""
        from posepipe.datasets.sampler import BalancedBatchSampler

        if sources not in ("both", "rendered", "real"):
            raise InputError(f"unknown sources {sources!r}", hint="both, rendered or real")
        rendered = self.rendered if sources in ("both", "rendered") else None
        real = self.jitter if sources in ("both", "real") else None
        for name, d in (("rendered.h5", rendered), ("jitter.h5", real)):
            if d is None and (sources == "both" or (name == "rendered.h5") == (sources == "rendered")):
                raise InputError(f"has no {name}", path=self.path,
                                 hint=C.first_hint("rendered" if name == "rendered.h5" else "jitter"))
        return BalancedBatchSampler(rendered, real, r=r, **kwargs)


def _validate(path: Path, kind: str) -> None:
    """The file opens as the contract ``kind`` of :mod:`posepipe.io.contracts` (one error line if not)."""
    C.open_input(path, kind).close()


def open_workdir(path, *, target: str = "axis-angle", convention: str = "camera", dictionary=None,
                 transform=None, image_size: int | None = None, classes=None) -> Workdir:
    """Open ``crops.h5``, ``rendered.h5`` and ``jitter.h5`` of the work directory ``path``.

    ``dictionary``: a file name in the work directory or a path (``"dictionary.h5"``), or None
    for no labels. ``classes``: the classes (and their order) of ``category``; default: the
    classes present in every training file, in their data set's order. Files are checked when
    opened: a missing column or a wrong shape is one :class:`InputError` naming the file.
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError("work directory not found", path=path,
                         hint="give the work directory of a `posepipe demo` or `posepipe run`")
    target_column(target, convention)
    files = {name: path / f"{name}.h5" for name in ("crops", "rendered", "jitter", "annotations")}
    present = {k: v for k, v in files.items() if v.exists()}
    if not any(k in present for k in ("crops", "rendered", "jitter")):
        raise InputError("has no crops.h5, rendered.h5 or jitter.h5", path=path,
                         hint="the work directory of a `posepipe demo` or `posepipe run` has them")
    dict_path = None
    if dictionary is not None:
        dict_path = Path(dictionary)
        if not dict_path.is_absolute() and not dict_path.exists():
            dict_path = path / dict_path
        if not dict_path.exists():
            raise InputError("pose dictionary not found", path=dict_path, hint=C.first_hint("dictionary"))
        present["dictionary"] = dict_path
    for kind in ("crops", "rendered", "jitter"):
        if kind in present:
            _validate(present[kind], kind)
    common = dict(target=target, convention=convention, transform=transform, image_size=image_size,
                  dictionary=dict_path)
    if classes is None:
        # the training sources decide the classes
        sources = {f"{kind}.h5": present[kind] for kind in ("rendered", "jitter") if kind in present}
        if sources:
            classes = default_classes(sources)
    common["classes"] = classes
    crops = CropsDataset(present["crops"], **common) if "crops" in present else None
    rendered = RenderedDataset(present["rendered"], **common) if "rendered" in present else None
    jitter = (JitterDataset(present["jitter"], present.get("annotations"), **common)
              if "jitter" in present else None)
    return Workdir(path=path, crops=crops, rendered=rendered, jitter=jitter, paths=present)
