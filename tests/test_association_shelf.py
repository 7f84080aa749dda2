"""The in-process Associator on Shelf (4DA PCP protocol) and on Shelf without one camera."""

from __future__ import annotations

import pytest

from appliance.association import AssociationConfig
from appliance.commands.eval_shelf import run_associator
from appliance.datasets.groundtruth import read_skeleton_file
from appliance.evaluation.shelf_pcp import evaluate_pcp

pytestmark = pytest.mark.slow


def test_shelf_pcp_in_process(shelf_dir):
    _, gt = read_skeleton_file(shelf_dir / "gt.txt")
    preds, _ = run_associator(str(shelf_dir))
    res = evaluate_pcp(preds, gt)
    pcp, strict = res["pcp"], res["pcp_strict"]
    # figures reached by this implementation (public C++: 99.6 / 96.2 / 97.9, avg 97.9)
    assert pcp["actor1"] >= 99.6
    assert pcp["actor2"] >= 96.2
    assert pcp["actor3"] >= 97.9
    assert pcp["average"] >= 97.9
    assert strict["average"] >= 97.5
    # the limb fit (association.limb_fit) is what lifts actor 2: without it the left forearm of
    # frames 276-293 follows views that agree with each other but not with the ground truth
    preds_nofit, _ = run_associator(str(shelf_dir), AssociationConfig(limb_fit=0))
    assert evaluate_pcp(preds_nofit, gt)["pcp"]["actor2"] < pcp["actor2"]
    # ids are stable: few distinct ids over 301 frames with 2-4 people
    assert len({i for fr in preds for i in fr}) <= 12


def test_shelf_without_one_camera(shelf_dir):
    """Any number of cameras: four of the five Shelf views still track everybody."""
    _, gt = read_skeleton_file(shelf_dir / "gt.txt")
    preds, _ = run_associator(str(shelf_dir), drop_cameras=["4"])
    res = evaluate_pcp(preds, gt)
    assert res["pcp"]["average"] >= 95.0
    assert res["pcp_strict"]["average"] >= 94.0
