"""The exits scene's plan (people walk out of the capture volume and back in, 1-3 s away) and
the association over it: every returning person keeps their id and is reported in the first
frame they are back (skeletons placed on the plan, synthetic detections)."""

from __future__ import annotations

import numpy as np
import pytest

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.association import Associator
from appliance.evaluation.reentry import reentry_figures
from appliance.evaluation.tracking_metrics import tracking_metrics
from appliance.sim import motion as M
from appliance.sim import scenes as S

FPS = 30.0


def exits_plan(seed: int, T: int = 300, P: int = 3):
    """A walking plan made as the exits scene makes its own (the scene draws its people from the
    generator first, so the paths differ from ``build_scene("exits", T, seed)``)."""
    rng = S._rng("exits", seed)
    starts = S._spread_starts(rng, P, 1.2)
    return M.plan_walks(rng, T, FPS, starts, walk_prob=0.8, exits=S.exit_plan(rng, T, FPS, P))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_people_leave_beyond_the_cameras_for_one_to_three_seconds(seed):
    plan = exits_plan(seed)
    pr = plan.present
    assert pr[0].all()
    absences = 0
    for p in range(pr.shape[1]):
        gone = np.flatnonzero(np.diff(pr[:, p].astype(int)) == -1) + 1
        back = np.flatnonzero(np.diff(pr[:, p].astype(int)) == 1) + 1
        for g in gone:
            b = back[back > g]
            if not len(b):
                continue  # still away at the end
            absences += 1
            assert S.EXIT_AWAY_S[0] * FPS <= b[0] - g <= S.EXIT_AWAY_S[1] * FPS + 2
            r = np.linalg.norm(plan.position[g:b[0], p], axis=1)
            assert r.min() > S.EXIT_DOOR_RADIUS_M - 0.2  # away = beyond the door radius
        steps = np.linalg.norm(np.diff(plan.position[:, p], axis=0), axis=1)
        assert steps.max() < 0.07  # walking (and going round outside), no jumps
    assert absences >= 2
    for t in range(len(pr)):  # people in the volume keep their distance
        xy = plan.position[t, pr[t]]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=2)[np.triu_indices(len(xy), 1)]
        assert (d >= 0.95).all()


def test_returning_people_keep_their_ids_from_the_first_frame_back():
    plan = exits_plan(1)
    T, P = plan.present.shape
    scales = (1.0, 1.12, 0.9)  # three body sizes
    cams = make_rig(6, radius=5.5)
    assoc = Associator(cams)
    rng = np.random.default_rng(0)
    preds, truth = [], np.zeros((T, P, 25, 3))
    for t in range(T):
        poses = []
        for p in range(P):
            xy = plan.position[t, p]
            pose = person_pose(xy, plan.yaw[t, p], 0.2 * t)
            truth[t, p] = (pose - [xy[0], xy[1], 0.0]) * scales[p] + [xy[0], xy[1], 0.0]
            if plan.present[t, p]:
                poses.append(truth[t, p])
        people = assoc.step(render_detections(cams, poses, rng)[0])
        preds.append({q.id: q.joints for q in people})
    matches = []
    figures = tracking_metrics(preds, truth, plan.present, matches_out=matches)
    re = reentry_figures(matches, plan.present, plan.present)
    assert re["count"] >= 2
    assert figures["identity_switches"] == 0 and re["new_ids"] == 0
    assert re["missed_total"] == 0, re["reentries"]
    assert assoc.tracker.next_id == P


def test_a_frame_with_nobody_in_the_volume_simulates_no_hands():
    from appliance.sim.config import SimConfig
    from appliance.sim.hand_detections import simulate_hand_view

    cam = make_rig(2)[0]
    out = simulate_hand_view(np.zeros((0, 2, 21, 3)), np.zeros((0, 2, 45)), np.zeros((0, 2, 21), bool), cam, [],
                             SimConfig().hand, np.random.default_rng(0))
    assert out == []


def test_reentry_figures_on_a_hand_made_case():
    present = np.zeros((10, 2), bool)
    present[:4, 0] = present[7:, 0] = True
    present[:, 1] = True
    seen2 = present.copy()
    seen2[7, 0] = False                            # back at 7, two views see them from 8
    matches = [{0: 5, 1: 6}] * 4 + [{1: 6}] * 5 + [{0: 5, 1: 6}]
    r = reentry_figures(matches, present, seen2)
    assert r["count"] == 1 and r["missed_total"] == 1 and r["new_ids"] == 0
    assert r["reentries"][0] == {"person": 0, "back_frame": 7, "seen_frame": 8, "reported_frame": 9, "missed": 1,
                                 "same_id": True}
    matches[9] = {0: 7, 1: 6}                      # back under another id
    assert reentry_figures(matches, present, seen2)["new_ids"] == 1


def test_eval_scenes_names_a_bad_scene_or_feedback(capsys, tmp_path):
    from appliance.cli import main

    assert main(["eval", "scenes", "--scenes", "exits,nope", "--out", str(tmp_path)]) == 2
    assert "unknown nope" in capsys.readouterr().err
    assert main(["eval", "scenes", "--scenes", "exits", "--feedback", "maybe", "--out", str(tmp_path)]) == 2
    assert "--feedback 'maybe'" in capsys.readouterr().err
