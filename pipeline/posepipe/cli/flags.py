"""Command-line flags to manifest values: every conversion of flag text into typed manifest keys.

The manifest layer (:mod:`posepipe.core.manifest`) reads, merges and validates typed values;
this module turns the strings of Click options, arguments and ``--set KEY=VALUE`` into them,
taking each value's type from the stage's default manifest.
"""

from __future__ import annotations

from posepipe.core.errors import InputError, ManifestError
from posepipe.core.manifest import default_manifest, lookup
from posepipe.core.stage import Option, Stage


def _dest(key: str) -> str:
    return "opt_" + key.replace(".", "__").replace("-", "_")


def convert_flag(text, default, flag: str):
    """Turn a flag's string into the type of the manifest default (lists split on commas)."""
    if not isinstance(text, str):
        return text
    try:
        if isinstance(default, bool):
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
        if isinstance(default, list):
            items = [t.strip() for t in text.split(",") if t.strip()]
            if default:
                return [convert_flag(t, default[0], flag) for t in items]
            return [_guess_scalar(t) for t in items]  # no example element: int, float, else string
    except ValueError:
        kind = type(default).__name__
        raise ManifestError(f"{flag} expects a {kind}, got {text!r}", path="command line") from None
    return text


def _typed_by_check(value, check):
    """A flag's string for a key whose default is a word but which takes more (its Check's
    types): an integer for ``data.workers = "auto" | N``, true / false for ``data.preload``."""
    if not (isinstance(value, str) and check is not None and check.types):
        return value
    if bool in check.types:
        value = {"true": True, "false": False}.get(value.strip().lower(), value)
    if isinstance(value, str) and int in check.types and value.strip().lstrip("-").isdigit():
        value = int(value)
    return value


def _guess_scalar(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def stage_values(stage: Stage, kwargs: dict) -> dict:
    """Manifest values set by this invocation's flags and arguments (dotted keys)."""
    raw = {}
    for param in stage.options:
        if isinstance(param, Option) and param.action is not None:
            continue
        value = kwargs.get(_dest(param.key))
        if value is None or (param.multiple and not value):
            continue
        if isinstance(param, Option) and param.is_flag and value is False:
            continue
        label = param.flags[0].split("/")[0] if isinstance(param, Option) else param.name.upper()
        if param.multiple:  # each value may itself parse to a list (``a,b c``): flatten
            parsed = [param.parse(v) if param.parse is not None else v for v in value]
            value = [x for p in parsed for x in (p if isinstance(p, list) else [p])]
        elif param.parse is not None and isinstance(value, str):
            value = param.parse(value)
        raw[param.key] = (value, label)
    values = {k: v for k, (v, _) in raw.items()}
    # convert plain strings to the default's type (defaults may depend on arguments, e.g. train MODEL)
    defaults, _ = default_manifest(stage, values)
    return {key: _typed_by_check(convert_flag(value, lookup(defaults, key), label), stage.checks.get(key))
            for key, (value, label) in raw.items()}


def parse_sets(stage: Stage, items: list[str]) -> dict:
    """``--set KEY=VALUE`` items to manifest values (dotted keys) typed by the stage's defaults."""
    values = {}
    for item in items:
        if "=" not in item:
            raise InputError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        values[key.strip()] = value
    base, _ = default_manifest(stage, {"model": values["model"]} if "model" in values else {})
    out = {}
    for key, text in values.items():
        value = _typed_by_check(convert_flag(text, lookup(base, key), f"--set {key}"), stage.checks.get(key))
        if isinstance(value, list) and all(isinstance(v, str) and v.isdigit() for v in value):
            value = [int(v) for v in value]  # a list whose default is empty, e.g. network.head_widths
        out[key] = value
    return out
