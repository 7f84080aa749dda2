"""PCP on `appliance sim` datasets: the studio head rule (fitted on simulator ground truth)
reproduces the ground-truth heads, `appliance eval shelf` picks it automatically, and a replay
of a short studio export scores PCP >= 99 with it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from appliance.cli import main
from appliance.evaluation import head_rules as H
from appliance.evaluation.shelf_pcp import body25_to_shelf


@pytest.fixture(scope="module")
def studio40(sim_dataset):
    """40 frames of the studio scene (2 people, 6 cameras), seed 0, detections only."""
    return sim_dataset("studio", 40)


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_studio_rule_on_gt_body25_reproduces_gt_heads(studio40):
    joints, heads = H.head_pairs(studio40)
    assert len(joints) == 80  # 2 people x 40 frames
    made = np.array([np.stack(H.studio_head_joints(j)) for j in joints])
    err = np.linalg.norm(made - heads, axis=2)   # (N, 2) metres: bottom, top
    assert np.all(np.isfinite(err))
    assert err[:, 0].max() < 0.02 and err[:, 1].max() < 0.03
    # the 4DA rule (tuned for Shelf's annotations) is centimetres off on these heads
    made_4da = np.array([body25_to_shelf(j)[12:14] for j in joints])
    assert np.linalg.norm(made_4da - heads, axis=2)[:, 0].mean() > 0.04
    # the same through body25_to_shelf: limbs untouched, head from the studio rule
    s = body25_to_shelf(joints[0], "studio")
    np.testing.assert_allclose(s[12:14], made[0])
    np.testing.assert_allclose(s[:12], body25_to_shelf(joints[0])[:12])


def test_refit_on_gt_recovers_small_residuals(studio40):
    fit = H.fit_head_rule(*H.head_pairs(studio40))
    assert fit["samples"] == 80
    assert fit["residual_m"]["bottom"]["max"] < 0.01 and fit["residual_m"]["top"]["max"] < 0.02


def test_head_rule_choice(studio40, tmp_path):
    assert H.choose_head_rule(studio40) == "studio"
    assert H.choose_head_rule(tmp_path) == "4da"                       # no scene.json (e.g. Shelf)
    (tmp_path / "scene.json").write_text(json.dumps({"scene": "x"}))    # not written by appliance sim
    assert H.choose_head_rule(tmp_path) == "4da"
    assert H.choose_head_rule(studio40, "4da") == "4da"
    assert H.choose_head_rule(tmp_path, "studio") == "studio"
    with pytest.raises(ValueError, match="unknown head rule"):
        H.choose_head_rule(tmp_path, "shelf")
    with pytest.raises(ValueError, match="unknown head rule"):
        body25_to_shelf(np.zeros((25, 3)), "nope")


def test_shelf_keeps_the_4da_rule(shelf_dir):
    assert H.choose_head_rule(shelf_dir) == "4da"


def test_replay_of_studio_export_scores_pcp_99(studio40, tmp_path, capsys):
    pred = tmp_path / "studio40.jsonl"
    assert main(["replay", "--dataset", str(studio40), "--out", str(pred)]) == 0
    capsys.readouterr()
    assert main(["eval", "shelf", "--data", str(studio40), "--pred", str(pred), "--json"]) == 0
    res = _last_json(capsys)
    assert res["head_rule"] == "studio"
    assert res["pcp"]["average"] >= 99.0
    assert min(res["pcp_head"]["actor1"], res["pcp_head"]["actor2"]) >= 95.0
    # forced 4DA rule: the head part fails on the anatomical GT heads
    assert main(["eval", "shelf", "--data", str(studio40), "--pred", str(pred), "--head-rule", "4da",
                 "--json"]) == 0
    res_4da = _last_json(capsys)
    assert res_4da["head_rule"] == "4da" and res_4da["pcp"]["average"] < 95.0
