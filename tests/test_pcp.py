"""Shelf PCP: reproduce the scores of the public C++ output, and the protocol rules."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.datasets.groundtruth import read_skeleton_file
from appliance.evaluation.shelf_pcp import (body25_to_shelf, evaluate_pcp, evaluate_pcp_shelf15, scored_actors,
                                            skel19_to_shelf)
from appliance.skeletons import body25 as B


def test_reproduces_public_cpp_scores(shelf_dir):
    _, gt = read_skeleton_file(shelf_dir / "gt.txt")
    _, skel = read_skeleton_file(shelf_dir / "skel_linux_branch.txt")
    preds = [[skel19_to_shelf(p) for _, p in sorted(fr.items())] for fr in skel]
    res = evaluate_pcp_shelf15(preds, gt)
    got = {k: round(v, 1) for k, v in res["pcp"].items()}
    assert got == {"actor1": 99.6, "actor2": 96.2, "actor3": 97.9, "average": 97.9}
    # every GT person gets a prediction here, so strict == lenient
    assert res["pcp_strict"] == res["pcp"]
    _, skel2 = read_skeleton_file(shelf_dir / "skel.txt")
    res2 = evaluate_pcp_shelf15([[skel19_to_shelf(p) for _, p in sorted(fr.items())] for fr in skel2], gt)
    assert {k: round(v, 1) for k, v in res2["pcp"].items()} == {"actor1": 99.7, "actor2": 91.4, "actor3": 97.7,
                                                                "average": 96.3}


def _gt_person(offset=(0.0, 0.0, 0.0)):
    """A Shelf-layout GT person (15, 4) and a matching BODY25 prediction (25, 4)."""
    from _synthetic_scene import TEMPLATE

    b25 = TEMPLATE + np.asarray(offset)
    shelf = body25_to_shelf(b25)
    gt = np.concatenate([shelf, np.ones((15, 1))], axis=1)
    pred = np.concatenate([b25, np.ones((25, 1))], axis=1)
    return gt, pred


def test_lenient_vs_strict_and_wrong_parts():
    gt0, pred0 = _gt_person()
    gt1, pred1 = _gt_person((2.0, 0.0, 0.0))
    bad = pred0.copy()
    bad[B.JOINT_INDEX["r_wrist"], :3] += [0.0, 0.0, 0.5]  # right lower arm wrong
    frames_gt = [{0: gt0, 1: gt1}, {0: gt0, 1: gt1}]
    frames_pred = [{7: bad, 9: pred1}, {7: pred0}]  # actor 2 missed in frame 1
    res = evaluate_pcp(frames_pred, frames_gt)
    assert res["pcp"]["actor1"] == pytest.approx(95.0)      # 19 of 20 parts
    assert res["pcp"]["actor2"] == pytest.approx(100.0)     # lenient: missed frame drops out
    assert res["pcp_strict"]["actor2"] == pytest.approx(50.0)
    assert res["pcp_parts"]["actor1"]["r_lower_arm"] == pytest.approx(50.0)


def test_scored_actors_shelf_protocol_or_every_gt_person():
    gt0, pred0 = _gt_person()
    gt1, pred1 = _gt_person((2.0, 0.0, 0.0))
    gt3, _ = _gt_person((4.0, 0.0, 0.0))
    frames_gt = [{0: gt0, 1: gt1, 3: gt3}]
    frames_pred = [{5: pred0, 6: pred1}]
    assert scored_actors(frames_gt, "shelf") == (0, 1, 2)
    assert scored_actors(frames_gt, "all") == (0, 1, 3)
    shelf = evaluate_pcp(frames_pred, frames_gt)
    assert set(shelf["pcp"]) == {"actor1", "actor2", "actor3", "average"}
    assert shelf["pcp"]["average"] == pytest.approx(100.0)          # actor 3 absent: not averaged
    every = evaluate_pcp(frames_pred, frames_gt, actors=scored_actors(frames_gt, "all"))
    assert set(every["pcp"]) == {"actor1", "actor2", "actor4", "average"}
    assert every["pcp"]["actor4"] != every["pcp"]["actor4"]          # matched nobody: NaN (lenient)
    assert every["pcp_strict"]["actor4"] == 0.0
    assert every["pcp_strict"]["average"] == pytest.approx(200.0 / 3)
    with pytest.raises(ValueError):
        scored_actors(frames_gt, "some")


def test_missing_ears_fall_back_and_missing_limb_is_wrong():
    gt0, pred0 = _gt_person()
    p = pred0.copy()
    p[[B.JOINT_INDEX["r_ear"], B.JOINT_INDEX["l_ear"]], :3] = np.nan
    p[B.JOINT_INDEX["l_knee"], :3] = np.nan
    res = evaluate_pcp([{0: p}], [{0: gt0}])
    parts = res["pcp_parts"]["actor1"]
    assert parts["head"] == 100.0 and parts["torso"] == 100.0   # eye centre stands in for the ears
    assert parts["l_upper_leg"] == 0.0 and parts["l_lower_leg"] == 0.0


def test_eval_shelf_scores_a_cpp_skel19_file_and_lists_its_missed_parts(shelf_dir, capsys):
    """``appliance eval shelf --reference FILE --missed``: the public C++ output scored with the
    same protocol, and per actor and part the frames it gets wrong (as many as the PCP says)."""
    from appliance.cli import main
    from appliance.evaluation.shelf_pcp import evaluate_pcp_skel19

    _, gt = read_skeleton_file(shelf_dir / "gt.txt")
    res = evaluate_pcp_skel19(shelf_dir / "skel_linux_branch.txt", gt)
    assert round(res["pcp"]["average"], 1) == 97.9
    for actor, parts in res["missed_parts"].items():
        n_missed = sum(len(f) for f in parts.values())
        scored = res["frames_scored"][actor]
        assert abs(100.0 * (10 * scored - n_missed) / (10 * scored) - res["pcp"][actor]) < 1e-9
    assert res["missed_parts"]["actor3"]["r_upper_arm"] == list(range(13))
    assert main(["eval", "shelf", "--data", str(shelf_dir), "--reference", str(shelf_dir / "skel_linux_branch.txt"),
                 "--missed"]) == 0
    out = capsys.readouterr().out
    assert "average  PCP  97.92" in out and "missed actor3 r_upper_arm: frames 0-12" in out
    with pytest.raises(Exception, match="SKEL19"):
        evaluate_pcp_skel19(shelf_dir / "gt.txt", gt)
