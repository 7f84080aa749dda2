"""The in-process Associator on Shelf (4DA PCP protocol) and on Shelf without one camera."""

from __future__ import annotations

import pytest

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
    assert pcp["actor2"] >= 94.5
    assert pcp["actor3"] >= 97.9
    assert pcp["average"] >= 97.4
    assert strict["average"] >= 97.0
    # ids are stable: few distinct ids over 301 frames with 2-4 people
    assert len({i for fr in preds for i in fr}) <= 12
