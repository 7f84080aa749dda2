"""Shared fixtures: the ../shared data folder (tests that need it skip with a reason when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SHELF = SHARED / "datasets" / "shelf"


@pytest.fixture(scope="session")
def shelf_dir() -> Path:
    """The Shelf dataset in the 4D Association layout (../shared/datasets/shelf)."""
    if not (SHELF / "calibration.json").exists():
        pytest.skip(f"Shelf dataset not found at {SHELF} (needs ../shared beside the checkout)")
    return SHELF
