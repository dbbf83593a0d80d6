"""Shared fixtures. Real reference data lives outside the repo in ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("D3NAV_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared(name: str) -> Path:
    """Path of a shared reference sample; skips the test with a reason when absent."""
    p = SHARED_DATA / name
    if not p.exists():
        pytest.skip(f"reference data {p} is absent (it is outside the repo; CI has it)")
    return p


@pytest.fixture
def kitti06() -> Path:
    return shared("kitti06")


@pytest.fixture
def cityscapes_sample() -> Path:
    return shared("cityscapes_sample")


@pytest.fixture
def commavq_tokens() -> Path:
    return shared("commavq/tokens.npy")
