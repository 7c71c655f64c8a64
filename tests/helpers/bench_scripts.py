"""The scripts of ``bench/`` loaded as modules, for the tests of their helpers."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "bench"


def load_bench_script(name: str):
    """``bench/<name>.py`` as a module (its imports of ``bench/record.py`` and the other scripts
    resolved); the ``POSEPIPE_PROGRESS`` the scripts set is put back as it was, for the other tests."""
    sys.path.insert(0, str(BENCH))
    progress = os.environ.get("POSEPIPE_PROGRESS")
    try:
        spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))
        if progress is None:
            os.environ.pop("POSEPIPE_PROGRESS", None)
        else:
            os.environ["POSEPIPE_PROGRESS"] = progress
