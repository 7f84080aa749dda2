"""Association that scales to crowds: the bundle-enumeration cap and its greedy cover, bitsets
over more than 63 limb candidates, tracks claiming their candidates, the larger crowd room,
and the tracking figures (MPJPE, false person-frames, identity switches)."""

from __future__ import annotations

import numpy as np
import pytest

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.association import AssociationConfig, Associator
from appliance.evaluation.tracking_metrics import tracking_metrics


def _ring(n: int, radius: float, frame: int) -> list[np.ndarray]:
    """``n`` people on a ring, slowly turning and swinging their arms."""
    return [person_pose((radius * np.cos(2 * np.pi * k / n), radius * np.sin(2 * np.pi * k / n)),
                        0.7 * k + 0.02 * frame, 0.3 * frame + k) for k in range(n)]


def _run(cfg: AssociationConfig, n_people: int, n_cams: int, frames: int, cross_paf: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    cams = make_rig(n_cams)
    assoc = Associator(cams, cfg)
    preds, truth, stats = [], [], []
    for f in range(frames):
        people = _ring(n_people, 1.6, f)
        out = assoc.step(render_detections(cams, people, rng, cross_paf=cross_paf)[0])
        preds.append({p.id: p.joints for p in out})
        truth.append(np.stack(people))
        stats.append(dict(assoc.stats))
    return preds, np.stack(truth), stats


def test_enumeration_cap_engages_and_the_greedy_cover_still_associates():
    """Noisy PAFs between everybody make many ambiguous bundles; a tiny cap forces the greedy
    cover on most enumerations, and every person still comes out whole, once, stable."""
    frames, n = 8, 5
    capped_preds, gt, capped_stats = _run(AssociationConfig(max_bundles=2), n, 4, frames, cross_paf=0.1)
    free_preds, _, free_stats = _run(AssociationConfig(max_bundles=0), n, 4, frames, cross_paf=0.1)
    assert sum(s["capped"] for s in capped_stats) > 10
    assert all(s["capped"] == 0 for s in free_stats)
    assert capped_stats[0]["bundles"] < free_stats[0]["bundles"]
    present = np.ones(gt.shape[:2], bool)
    for preds in (capped_preds, free_preds):
        m = tracking_metrics(preds, gt, present)
        assert m["false_person_frames"] == 0 and m["identity_switches"] == 0
        assert m["missed_person_frames"] == n  # the first frame only (tracks report from their 2nd frame)
        assert m["mpjpe_mm"] < 20.0


def test_more_than_63_limb_candidates_per_pair():
    """12 people x 6 cameras: ~72 candidates of each limb, more than one 63-bit word."""
    cfg = AssociationConfig()
    preds, gt, stats = _run(cfg, 12, 6, 4, cross_paf=0.0, seed=1)
    m = tracking_metrics(preds, gt, np.ones(gt.shape[:2], bool))
    assert m["false_person_frames"] == 0 and m["identity_switches"] == 0 and m["missed_person_frames"] == 12
    assert m["mpjpe_mm"] < 20.0
    # once everybody is tracked, the tracks claim their candidates: few untracked bundles
    assert stats[-1]["bundles"] < 0.5 * stats[0]["bundles"]


def test_track_claim_off_gives_the_same_people():
    """Leaving every candidate to the untracked enumeration (track_claim = 0) changes cost, not people."""
    a, gt, sa = _run(AssociationConfig(track_claim=0.0), 6, 4, 5, cross_paf=0.0)
    b, _, sb = _run(AssociationConfig(), 6, 4, 5, cross_paf=0.0)
    assert sum(s["bundles"] for s in sb) < sum(s["bundles"] for s in sa)
    for f in range(2, 5):
        assert sorted(a[f]) == sorted(b[f])
        for pid in a[f]:
            np.testing.assert_allclose(a[f][pid][:, :3], b[f][pid][:, :3], atol=0.01)


def test_tracking_metrics_count_ghosts_misses_and_switches():
    gt = np.zeros((4, 2, 25, 3))
    gt[:, 1, :, 0] = 2.0  # person 1 stands 2 m from person 0
    present = np.ones((4, 2), bool)
    joints = lambda x: np.concatenate([np.full((25, 1), x), np.zeros((25, 2))], axis=1) + 0.01  # noqa: E731
    preds = [
        {7: joints(0.0), 8: joints(2.0)},
        {7: joints(0.0), 8: joints(2.0), 9: joints(5.0)},   # a ghost far from everybody
        {7: joints(0.0)},                                    # person 1 missed
        {7: joints(2.0), 8: joints(0.0)},                    # both swap ids
    ]
    m = tracking_metrics(preds, gt, present)
    assert m["true_person_frames"] == 8 and m["false_person_frames"] == 1 and m["missed_person_frames"] == 1
    assert m["identity_switches"] == 2
    assert m["mpjpe_mm"] == pytest.approx(1e3 * np.sqrt(3 * 0.01 ** 2))


def test_crowd_room_grows_and_keeps_people_apart():
    from appliance.sim.scenes import HALF_EXTENT_M, build_scene, rig_radius, room_half_extent

    assert room_half_extent("crowd", 6) == HALF_EXTENT_M and room_half_extent("studio", 2) == HALF_EXTENT_M
    assert room_half_extent("crowd", 12) == pytest.approx(HALF_EXTENT_M * np.sqrt(2))
    assert rig_radius("crowd", 12) == pytest.approx(3.0 * np.sqrt(2))
    seq = build_scene("crowd", 15, 0, num_people=12)
    pelvis = np.asarray(seq.joints_body25)[:, :, 8, :2]
    d = np.linalg.norm(pelvis[:, :, None] - pelvis[:, None], axis=3)
    d[:, np.arange(12), np.arange(12)] = np.inf
    assert d.min() > 0.95, "the crowd keeps >= 1 m between pelvises"
    assert np.abs(pelvis).max() <= room_half_extent("crowd", 12) + 0.05


def test_simulated_crowd_of_12_associates_without_identity_switches():
    """A 12-person crowd in its room, 8 cameras, 8 frames: every person once, stable ids."""
    from appliance.commands.bench_crowd import bench_run

    r = bench_run("crowd", 12, 8, frames=8, warmup=1, seed=0)
    assert r["identity_switches"] == 0
    assert r["false_person_frames"] <= 1
    assert r["missed_person_frames"] == 12  # the first frame: tracks are reported from their second
    assert r["mpjpe_mm"] < 30.0 and r["pcp"] > 98.0
