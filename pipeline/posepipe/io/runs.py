"""What a run is, for tables: its model, the paper's name for it, and the factors ablations vary.

Reads ``runs/<name>/run.json`` (written by ``train``: model, repr, convention, backbone,
trials, image size, manifest) defensively: keys the train stage may add later are looked up
by name anywhere in its manifest.
"""

from __future__ import annotations

import json
from pathlib import Path

HISTORY_FILE = "history.json"  # runs/<name>/trial-<i>/: the trial's epochs (losses, errors, monitor)
TRIAL_MANIFEST = "manifest.json"  # runs/<name>/trial-<i>/: the run's manifest with the trial's seed

# Our model names to the labels of the paper's tables (../shared/paper/README.md).
PAPER_LABELS = {
    "re": "R_E", "rg": "R_G", "c": "C", "ms": "M_S", "ms+": "M_S+", "mg": "M_G", "mg+": "M_G+",
    "mr": "M_R", "mr+": "M_R+", "mp": "M_P", "mp+": "M_P+", "mx": "M_X", "mx+": "M_X+",
    "mxp": "M_XP", "mxp+": "M_XP+", "mle": "M_LE", "mle+": "M_LE+",
}

# Factors an ablation table varies, and the manifest leaf names they may be stored under.
FACTORS = ("repr", "K", "alpha", "gamma", "backbone", "width", "data")
_FACTOR_KEYS = {
    "repr": ("repr", "representation"),
    "K": ("k", "K", "num_bins", "bins"),
    "alpha": ("alpha",),
    "gamma": ("gamma",),
    "backbone": ("backbone", "feature_network", "features"),
    "width": ("width",),  # network.width: the small networks' channels (0: their own)
    "data": ("data", "source", "data_source", "sources", "training_data"),
}
# a factor's value where the manifest has none: runs trained before network.width have the network's own
_FACTOR_DEFAULTS = {"width": 0}


def _flatten(node, prefix="") -> dict[str, object]:
    out = {}
    if isinstance(node, dict):
        for key, value in node.items():
            out.update(_flatten(value, f"{prefix}{key}."))
    else:
        out[prefix[:-1]] = node
    return out


def _scalar(value):
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return json.dumps(value, sort_keys=True)


def run_info(run_dir: Path) -> dict | None:
    """``{"model", "label", "convention", "trials", "steps", "factors": {factor: value}}`` of a run,
    None if absent. ``steps``: a trial's optimisation steps (warm-up and the model's own epochs
    times ``data.steps_per_epoch``), None when an epoch is "every real sample once" (0)."""
    path = Path(run_dir) / "run.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    recorded = data.get("manifest") or {}  # the train stage's effective manifest, as run.json stores it
    flat = _flatten(recorded)
    factors = {}
    for factor, names in _FACTOR_KEYS.items():
        value = next((data[n] for n in (factor,) + names if n in data and not isinstance(data[n], (list, dict))),
                     None)
        if value is None:
            for dotted, v in sorted(flat.items()):
                if dotted.split(".")[-1] in names and not isinstance(v, (list, dict)):
                    value = v
                    break
        factors[factor] = _scalar(_FACTOR_DEFAULTS.get(factor) if value is None else value)
    model = str(data.get("model", "")) or None
    return {"model": model, "label": PAPER_LABELS.get(model or "", model), "convention": data.get("convention"),
            "trials": data.get("trials"), "steps": _steps(recorded), "factors": factors}


def _steps(recorded: dict) -> int | None:
    """A trial's optimisation steps from the manifest a run recorded (a stored document, read
    defensively: runs of older versions may lack a key)."""
    try:
        per_epoch = int((recorded.get("data") or {}).get("steps_per_epoch") or 0)
        epochs = int(recorded.get("epochs") or 0) + int((recorded.get("loss") or {}).get("warmup_epochs") or 0)
    except (TypeError, ValueError, AttributeError):
        return None
    return per_epoch * epochs if per_epoch > 0 and epochs > 0 else None


def trial_dirs(run_dir: Path) -> list[Path]:
    """``trial-<i>`` folders of a run in numeric order."""
    found = []
    for p in Path(run_dir).glob("trial-*"):
        suffix = p.name[len("trial-"):]
        if p.is_dir() and suffix.isdigit():
            found.append((int(suffix), p))
    return [p for _, p in sorted(found)]
