"""Integration: `appliance replay` on all 301 Shelf frames.

Runs the real multi-process pipeline (router, replay source, association service with the
library Associator, JSONL recorder) once, then
- scores its output with appliance.evaluation.shelf_pcp (the 4D Association authors'
  protocol; the public C++ 4D Association scores 99.6 / 96.2 / 97.9, average 97.9);
- checks it is the library's own result: the same Associator run in-process on the same
  frames gives the same people and joints (the bus loses and changes nothing).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from appliance.datasets.groundtruth import read_skeleton_file

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def replay_output(shelf_dir, tmp_path_factory):
    from appliance.evaluation.shelf_pcp import read_replay_jsonl

    out = tmp_path_factory.mktemp("replay") / "shelf.jsonl"
    res = subprocess.run(
        [sys.executable, "-m", "appliance.cli", "replay", "--dataset", str(shelf_dir), "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert res.returncode == 0, res.stderr
    return read_replay_jsonl(out)


@pytest.mark.slow
def test_replay_shelf_pcp(replay_output, shelf_dir):
    from appliance.evaluation.shelf_pcp import evaluate_pcp

    assert len(replay_output) == 301
    _, gt = read_skeleton_file(shelf_dir / "gt.txt")
    scores = evaluate_pcp(replay_output, gt)
    # the numbers of issue 2: average >= 97.9, no actor below the public C++ (99.6 / 96.2 / 97.9)
    pcp = scores["pcp"]
    assert pcp["average"] >= 97.9, pcp
    assert pcp["actor1"] >= 99.6 and pcp["actor2"] >= 96.2 and pcp["actor3"] >= 97.9, pcp


@pytest.mark.slow
def test_replay_matches_in_process_association(replay_output, shelf_dir):
    from appliance.association import AssociationConfig, Associator
    from appliance.datasets.fourda import load_dataset

    from appliance.commands.replay import base_config
    from appliance.service.config import load_config

    # the association settings `appliance replay` uses (configs/replay.toml -> association_config)
    base = base_config() or {}
    table = {}
    path = base.get("services", {}).get("association", {}).get("association_config", "")
    if path:
        file_cfg = load_config(REPO / path)
        table.update(file_cfg.get("association", file_cfg))
    table.update(base.get("association", {}))
    ds = load_dataset(shelf_dir)
    assoc = Associator(ds.cameras, config=AssociationConfig.from_dict(table))
    assert len(replay_output) == ds.num_frames
    for k, (frame, got) in enumerate(zip(ds.frames, replay_output)):
        want = {p.id: np.asarray(p.joints) for p in assoc.step(frame)}
        assert sorted(got) == sorted(want), f"frame {k}: ids {sorted(got)} != {sorted(want)}"
        for pid, joints in want.items():
            present = (joints[:, 3] > 0) & np.all(np.isfinite(joints[:, :3]), axis=1)
            np.testing.assert_array_equal(np.isfinite(got[pid][:, 0]), present, err_msg=f"frame {k} id {pid}")
            np.testing.assert_allclose(got[pid][present], joints[present], atol=2e-6, err_msg=f"frame {k} id {pid}")
