"""Motion generators: IK, collision-free walking plans, joint limits of generated motion."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.sim import motion as M
from appliance.skeletons.smplx_layout import JOINT_INDEX as SJ


def test_two_bone_ik_reaches_targets():
    rng = np.random.default_rng(0)
    l1, l2 = 0.3, 0.27
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tgt = d * rng.uniform(0.1, 0.55, (200, 1))
    pole = np.broadcast_to(np.array([0.5, 0.3, -1.0]), (200, 3))
    a, n, e = M.two_bone_ik(tgt, pole, l1, l2)
    # forward: shoulder -> elbow along a, forearm = a rotated by e about n
    f = M._axis_angle(n, e) @ a[..., None]
    wrist = l1 * a + l2 * f[..., 0]
    assert np.abs(wrist - tgt).max() < 1e-6
    assert (e >= 0).all() and (e <= np.pi).all()
    assert np.allclose(np.linalg.norm(n, axis=1), 1) and np.abs((a * n).sum(1)).max() < 1e-9


def test_walk_plans_keep_clearance_and_stay_inside():
    rng = np.random.default_rng(3)
    starts = np.array([[-1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [0.0, 0.0]])
    plan = M.plan_walks(rng, 240, 30.0, starts, half_extent=1.6, clearance_m=1.0)
    pos = plan.position
    assert np.abs(pos).max() <= 1.6 + 1e-9
    moved = np.linalg.norm(pos[-1] - pos[0], axis=1) + np.linalg.norm(pos[120] - pos[0], axis=1)
    assert (moved > 0.3).sum() >= 2, "some people actually walk"
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    iu = np.triu_indices(5, 1)
    assert d[:, iu[0], iu[1]].min() >= 1.0 - 1e-9
    step = np.linalg.norm(np.diff(pos, axis=0), axis=-1) * 30.0
    assert step.max() < 1.5, "walking speed stays human (< 1.5 m/s)"


def test_limits_table_covers_angle_names():
    for name in M.ANGLE_NAMES:
        lo, hi = M.limit_of(name)
        assert lo < hi


def _angle(u, v):
    c = (u * v).sum(-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


@pytest.fixture(scope="module")
def solo():
    from appliance.sim.scenes import build_scene

    return build_scene("solo", 150, 2)


@pytest.fixture(scope="module")
def duo():
    from appliance.sim.scenes import build_scene

    return build_scene("duo_close", 150, 1)


@pytest.mark.parametrize("which", ["solo", "duo"])
def test_generated_angles_within_limits(which, request):
    seq = request.getfixturevalue(which)
    ja = seq.params["joint_angles"]
    for k, name in enumerate(M.ANGLE_NAMES):
        lo, hi = M.limit_of(name)
        assert ja[..., k].min() >= lo - 1e-3 and ja[..., k].max() <= hi + 1e-3, name
    curl = seq.params["finger_curl"]
    assert curl.min() >= 0 and curl.max() <= 1
    j = seq.joints_smplx.astype(np.float64)
    for s in ("left", "right"):
        elbow = _angle(j[..., SJ[f"{s}_elbow"], :] - j[..., SJ[f"{s}_shoulder"], :],
                       j[..., SJ[f"{s}_wrist"], :] - j[..., SJ[f"{s}_elbow"], :])
        knee = _angle(j[..., SJ[f"{s}_knee"], :] - j[..., SJ[f"{s}_hip"], :],
                      j[..., SJ[f"{s}_ankle"], :] - j[..., SJ[f"{s}_knee"], :])
        assert elbow.max() < 150 and knee.max() < 145
        # the knee only bends backwards: (thigh x shank) points to the person's left
        yaw = seq.params["root_yaw"].astype(np.float64)
        left = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], -1)
        cr = np.cross(j[..., SJ[f"{s}_knee"], :] - j[..., SJ[f"{s}_hip"], :],
                      j[..., SJ[f"{s}_ankle"], :] - j[..., SJ[f"{s}_knee"], :])
        bent = knee > 15
        if bent.any():
            assert ((cr * left).sum(-1)[bent] > 0).all()
    # finger joints stay within human flexion: MCP < 105, PIP < 115 degrees (the tips are
    # surface points, so the DIP is not measured here)
    h = seq.hands.astype(np.float64)
    for chain in ((0, 5, 6, 7), (0, 9, 10, 11), (0, 13, 14, 15), (0, 17, 18, 19)):
        mcp = _angle(h[..., chain[1], :] - h[..., chain[0], :], h[..., chain[2], :] - h[..., chain[1], :])
        pip = _angle(h[..., chain[2], :] - h[..., chain[1], :], h[..., chain[3], :] - h[..., chain[2], :])
        assert mcp.max() < 105 and pip.max() < 115


def test_solo_walks_and_turns(solo):
    root = solo.params["root_translation"][:, 0, :2]
    path = np.linalg.norm(np.diff(root, axis=0), axis=1).sum()
    assert path > 1.0
    yaw = np.unwrap(solo.params["root_yaw"][:, 0])
    assert np.ptp(yaw) > np.radians(20), "the walker turns"
    # feet step: each ankle alternates between moving and planted while the pelvis moves
    ank = solo.joints_smplx[:, 0, SJ["left_ankle"], :2]
    v = np.linalg.norm(np.diff(ank, axis=0), axis=1) * solo.fps
    moving = solo.params["gait_speed"][1:, 0] > 0.5
    if moving.sum() > 30:
        assert v[moving].max() > 1.5 * solo.params["gait_speed"][1:, 0][moving].mean()
