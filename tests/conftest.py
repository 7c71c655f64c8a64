"""Shared test settings: no progress bars, a path to ../shared (tests using it skip when absent)."""

import os
from pathlib import Path

import pytest

os.environ.setdefault("POSEPIPE_PROGRESS", "0")

SHARED = Path(__file__).resolve().parents[2] / "shared"


@pytest.fixture
def shared_dir() -> Path:
    if not (SHARED / "pascal3d").is_dir():
        pytest.skip("../shared/pascal3d is absent")
    return SHARED
