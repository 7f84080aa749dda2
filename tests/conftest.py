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


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory):
    """Factory: ``sim_dataset(scene, frames)`` -> folder of an ``appliance sim`` export (seed 0,
    detections only), made once per session for each (scene, frames)."""
    from appliance.cli import main

    made: dict[tuple[str, int], Path] = {}

    def make(scene: str, frames: int) -> Path:
        key = (scene, frames)
        if key not in made:
            out = tmp_path_factory.mktemp(f"{scene}{frames}") / "ds"
            assert main(["sim", "--scene", scene, "--frames", str(frames), "--seed", "0", "--out", str(out),
                         "--json"]) == 0
            made[key] = out
        return made[key]

    return make


@pytest.fixture
def last_json(capsys):
    """Callable: the JSON object on the last line of what was printed so far."""
    import json

    return lambda: json.loads(capsys.readouterr().out.strip().splitlines()[-1])
