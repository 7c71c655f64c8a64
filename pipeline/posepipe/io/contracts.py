"""The files of docs/contracts.md by name, and one way to open them with validation.

Every file a stage reads from another stage is a :class:`Contract`: its default name in the
work directory, the registry name of the stage that writes it (``producer``), and the
datasets / columns and root attributes docs/contracts.md promises. :func:`open_input` opens
one for reading and turns every problem into one :class:`~posepipe.core.errors.InputError`
line naming the file and what is missing, with the hint "rerun `posepipe <command>`" built
from :mod:`posepipe.core.registry` (the command of the producing stage), never written out
by hand: :func:`rerun_hint` and :func:`first_hint` give that hint for the other checks.

A reader asks only for what it reads (``require=``): files written by older versions or by
tests may lack documented columns that the reader does not need. ``Contract.datasets`` is
the full documented list (tests check it against what the producers write).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py

from posepipe.core.errors import InputError
from posepipe.names import ANGLE_KEYS

ANNOTATIONS = "annotations.h5"
RENDERED = "rendered.h5"
CROPS = "crops.h5"
JITTER = "jitter.h5"
DICTIONARY = "dictionary.h5"
RUNS = "runs"
EVALUATIONS = "evaluations"
REPORT = "report"
RUN_JSON = "run.json"
MODEL_FILE = "model.pt"
PREDICTIONS = "predictions.h5"
METRICS = "metrics.json"

ANGLES = ANGLE_KEYS
ROTATIONS = ("rotation", "rotation_paper", "rotvec", "rotvec_paper", "quat", "quat_paper")


@dataclass(frozen=True)
class Contract:
    """One file (or folder) between stages: ``file`` its default name, ``producer`` the registry
    name of the stage that writes it, ``datasets`` / ``attrs`` what docs/contracts.md promises
    (dataset paths inside the file; a trailing ``/`` is a group)."""

    key: str
    file: str
    producer: str
    datasets: tuple[str, ...] = ()
    attrs: tuple[str, ...] = ()


OBJECT_COLUMNS = ("image", "record", "index", "class", "split", "bbox") + ANGLES + (
    "distance", "focal", "viewport", "px", "py", "has_viewpoint", "cad_index", "truncated", "occluded", "difficult",
    "rotation", "width", "height")

CONTRACTS: dict[str, Contract] = {c.key: c for c in (
    Contract("annotations", ANNOTATIONS, "prepare-pascal3d",
             ("objects/", "cad/") + tuple(f"objects/{c}" for c in OBJECT_COLUMNS), ("root",)),
    Contract("rendered", RENDERED, "prepare-renderforcnn",
             ("images", "class", "model", "path") + ANGLES + ROTATIONS, ("root",)),
    Contract("crops", CROPS, "crop",
             ("images", "object", "class", "split") + ANGLES + ROTATIONS + ("homography",)),
    Contract("jitter", JITTER, "jitter",
             ("homography", "object", "crop", "offset", "flip", "class") + ANGLES + ROTATIONS + ("split",), ("size",)),
    Contract("dictionary", DICTIONARY, "dictionary"),  # groups /{class} or /shared with `centers`
    Contract("runs", RUNS, "train"),  # runs/<name>/run.json, trial-<i>/model.pt
    Contract("evaluations", EVALUATIONS, "evaluate"),  # evaluations/<name>/<split>/{predictions.h5,metrics.json}
)}


def contract(which: str | Contract) -> Contract:
    """The contract named ``which`` (a key of :data:`CONTRACTS`, or a contract)."""
    if isinstance(which, Contract):
        return which
    try:
        return CONTRACTS[which]
    except KeyError:
        raise KeyError(f"no contract {which!r}; known: {', '.join(CONTRACTS)}") from None


def command(stage: str) -> str:
    """``posepipe <command>`` of the registry stage ``stage`` (e.g. ``prepare-pascal3d`` ->
    ``posepipe prepare pascal3d``)."""
    from posepipe.core import registry

    return "posepipe " + " ".join(registry.entry(stage).command)


def producer_of(which: str | Contract, attrs=None) -> str:
    """The registry stage that wrote a file of contract ``which``: ``annotations.h5`` is written
    by the prepare stage of its data set (``prepare-<dataset>``, from the root attributes
    ``attrs`` of the file: ``dataset``; a file without it is ``prepare pascal3d``'s)."""
    c = contract(which)
    dataset = attrs.get("dataset") if (attrs is not None and c.key == "annotations") else None
    if dataset is None:
        return c.producer
    from posepipe.core import registry

    name = f"prepare-{dataset.decode() if isinstance(dataset, bytes) else dataset}"
    try:
        registry.entry(name)
    except InputError:  # a data set without a prepare stage of its own
        return c.producer
    return name


def producer_command(which: str | Contract, attrs=None) -> str:
    """``posepipe <command>`` of the stage that writes the contract's file (``attrs``: the
    file's root attributes, where it is open: :func:`producer_of`)."""
    return command(producer_of(which, attrs))


def rerun_hint(which: str | Contract, args: str = "", suffix: str = "", attrs=None) -> str:
    """``rerun `posepipe <command>[ args]`[suffix]`` for the producer of ``which`` (of the file
    with root attributes ``attrs``, where it is open)."""
    return f"rerun `{producer_command(which, attrs)}{' ' + args if args else ''}`{suffix}"


def first_hint(which: str | Contract, args: str = "") -> str:
    """``run `posepipe <command>[ args]` first`` for the producer of ``which``."""
    return f"run `{producer_command(which)}{' ' + args if args else ''}` first"


def open_input(path, which: str | Contract, require=(), what: str | None = None) -> h5py.File:
    """Open the HDF5 file ``path`` (contract ``which``) for reading, validated.

    ``require``: dataset paths it must have (a trailing ``/``: a group). Raises one
    :class:`InputError` naming ``path``: "<file> not found" (hint: run the producer first),
    "not a readable HDF5 file (<error>)" or "has no dataset <name>" / "has no group <name>"
    (hint: rerun the producer). ``what`` names the file in the not-found line (default the
    contract's file name). The caller closes the file (``with open_input(...) as fh``).
    """
    c = contract(which)
    path = Path(path)
    try:
        fh = h5py.File(path, "r")
    except FileNotFoundError:
        raise InputError(f"{what or c.file} not found", path=path, hint=first_hint(c)) from None
    except OSError as exc:
        raise InputError(f"not a readable HDF5 file ({exc.__class__.__name__})", path=path,
                         hint=rerun_hint(c)) from None
    try:
        require_datasets(fh, require, path, c)
    except InputError:
        fh.close()
        raise
    return fh


def require_datasets(node, names, path, which: str | Contract, where: str = "") -> None:
    """Raise the one-line :class:`InputError` for the first of ``names`` missing from the HDF5
    group ``node`` (``where`` prefixes the message, e.g. ``"objects "``)."""
    for name in names:
        group = name.endswith("/")
        key = name.rstrip("/")
        item = node.get(key)
        ok = isinstance(item, h5py.Group) if group else isinstance(item, h5py.Dataset)
        if not ok:
            raise InputError(f"{where}has no {'group' if group else 'dataset'} {key!r}", path=Path(path),
                             hint=rerun_hint(which, attrs=_root_attrs(node)))


def _root_attrs(node):
    """The root attributes of the file of an HDF5 node, None when it has none (a plain mapping)."""
    file = getattr(node, "file", None)
    return file.attrs if file is not None else None


def dataset(node, name: str, path, which: str | Contract) -> h5py.Dataset:
    """``node[name]``, or the one-line :class:`InputError` of :func:`require_datasets`."""
    require_datasets(node, (name,), path, which)
    return node[name]
