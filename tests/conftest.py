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


@pytest.fixture
def one_torch_thread():
    """One intra-op torch thread: on a shared 2-core machine a second one mostly waits."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
