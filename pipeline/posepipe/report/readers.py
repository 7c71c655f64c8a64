"""What the report reads besides the evaluations: train histories, the pose dictionaries'
quantization floors, the jitter stage's validation and a preview of its samples.

Each reader is defensive (the report shows what it finds): a history without the fields a
figure needs gives no points; the files are opened through :mod:`posepipe.io.contracts`.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from posepipe.io import contracts as C


def history_points(path: Path) -> list[tuple[float, float]]:
    """(epoch, loss) points of a train history: per-step losses spread over their epoch when
    present, else one point per epoch."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return []
    epochs = data
    if isinstance(data, dict):
        epochs = next((v for k, v in data.items() if isinstance(v, list) and v and isinstance(v[0], dict)), [])
    points = []
    for i, e in enumerate(epochs if isinstance(epochs, list) else []):
        if not isinstance(e, dict):
            continue
        epoch = float(e.get("epoch", i + 1))
        steps = e.get("step_losses")
        if isinstance(steps, list) and steps:
            n = len(steps)
            points += [(epoch - 1 + (j + 1) / n, float(s)) for j, s in enumerate(steps) if s is not None]
        elif e.get("loss") is not None:
            points.append((epoch, float(e["loss"])))
    return [p for p in points if np.isfinite(p[1])]


def convergence(path: Path) -> dict | None:
    """Training-batch error (step, median degrees of the step's batch), the held-out monitor's
    points (step, {split: MedErr}) and the phases (first step, model: a warm-up loss, then the
    model's own) of a train history, steps counted across epochs; None when the history has
    neither errors nor points."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    epochs = data.get("epochs", []) if isinstance(data, dict) else []
    train, held_out, phases, done = [], {}, [], 0
    for e in epochs if isinstance(epochs, list) else []:
        if not isinstance(e, dict):
            continue
        if isinstance(e.get("model"), str) and (not phases or phases[-1][1] != e["model"]):
            phases.append((done, e["model"]))
        errors = e.get("step_train_errors_deg") or []
        train += [(done + j + 1, float(v)) for j, v in enumerate(errors) if v is not None]
        for point in e.get("monitor") or []:
            for split, value in point.items():
                if split != "step":
                    held_out.setdefault(split, []).append((int(point["step"]), float(value)))
        done += int(e.get("steps", len(errors)))
    return {"train": train, "held_out": held_out, "phases": phases} if train or held_out else None


def _json_attr(value):
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return None
    return None


def quantization_floors(path: Path) -> dict | None:
    """``dictionary.h5``'s quantization floors: ``{group: {"k", "samples", "floor"}}`` (or its
    ``quantization_floor_deg`` attribute as written), None when it records none."""
    with C.open_input(path, "dictionary") as fh:
        floors = _json_attr(fh.attrs.get("quantization_floor_deg"))
        if isinstance(floors, dict):
            return floors
        out = {}
        for name, group in fh.items():
            if isinstance(group, h5py.Group) and "floor_deg" in group.attrs:
                out[name] = {"k": int(group.attrs.get("k", 0)), "samples": int(group.attrs.get("samples", 0)),
                             "floor": float(group.attrs["floor_deg"])}
        return out or None


def jitter_validation(path: Path) -> list[tuple[str, dict]]:
    """``jitter.h5``'s validation summaries (its JSON attributes named ``*validat*``)."""
    found = []
    with C.open_input(path, "jitter") as fh:
        for name in sorted(fh.attrs):
            if "validat" in name.lower():
                value = _json_attr(fh.attrs[name])
                if isinstance(value, dict):
                    found.append((name, value))
    return found


def jitter_preview(jitter: Path, annotations: Path | None, count: int, dpi: int) -> bytes | None:
    """A grid of the first ``count`` jittered samples of the first object of ``jitter.h5`` (their
    offsets in degrees as titles), or None when it has no samples."""
    from posepipe.jitter.dataset import JitterSource
    from posepipe.report import figures as F

    source = JitterSource(jitter, annotations)
    try:
        if not len(source):
            return None
        with C.open_input(jitter, "jitter", require=("object",)) as fh:
            objects = fh["object"][()]
        first = np.flatnonzero(objects == objects[0])[:count]
        images, titles = [], []
        for i in first:
            patch, row = source[int(i)]
            offset = np.asarray(row.get("offset", [0, 0, 0]), float).ravel()
            flip = " flip" if bool(row.get("flip", False)) else ""
            titles.append("az{:+g} el{:+g} ct{:+g}".format(*offset[:3]) + flip)
            images.append(np.asarray(patch))
    finally:
        close = getattr(source, "close", None)
        if close:
            close()
    return F.image_grid(images, titles, f"Jitter preview: object {int(objects[0])}", dpi)
