"""Detection simulator: agreement with projected ground truth, noise, visibility, failure modes."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.sim.config import BodySimConfig, SimConfig
from appliance.sim.detections import (
    FrameSimulator,
    depth_visibility,
    noise_sigma,
    scaled_camera,
    simulate_body_view,
)
from appliance.sim.hand_detections import HandRoi, simulate_hand_view
from appliance.sim.rig import make_rig
from appliance.skeletons import body25 as B
from test_sim_standin import REST_BODY25, StandInSequence


@pytest.fixture(scope="module")
def rig():
    return make_rig(num_cameras=4, width=512, height=512, seed=3)


def _two_people():
    return np.stack([REST_BODY25 + [-0.5, 0.0, 0.0], REST_BODY25 + [0.5, 0.0, 0.0]])


def test_noiseless_body_detections_are_the_projections(rig):
    cfg = SimConfig.noiseless().body
    cfg.occluded_detect_rate = 1.0
    X = _two_people()
    for cam in rig:
        det, truth = simulate_body_view(X, cam, np.ones((2, 25), bool), cfg, np.random.default_rng(0), with_truth=True)
        det.validate()
        uv = cam.project(X)
        for j in range(25):
            assert len(det.joints[j]) == 2
            for i, p in enumerate(truth.person[j]):
                assert truth.physical_joint[j][i] == j
                np.testing.assert_allclose(det.joints[j][i, :2], uv[p, j], atol=1e-9)
            assert np.all(det.joints[j][:, 2] >= cfg.min_score)
        # true limbs score high, pairs across the two people (1 m apart) score low
        for k, (a, b) in enumerate(B.PAF_PAIRS):
            same = truth.person[a][:, None] == truth.person[b][None, :]
            m = det.pafs[k]
            assert m.shape == (2, 2)
            assert np.all(m[same] > 0.5), (cam.name, k, m)
            assert np.all(m >= 0) and np.all(m < 1.3)


def test_noise_matches_the_configured_sigma(rig):
    cfg = BodySimConfig(miss_rate=0.0, limb_swap_rate=0.0, false_positive_rate=0.0)
    X = _two_people()
    cam = rig[1]
    uv, depth = cam.project(X, return_depth=True)
    sigma = noise_sigma(cfg.noise_px, cfg.noise_per_metre, cfg.noise_ref_depth_m, depth)
    z = []
    for s in range(150):
        det, truth = simulate_body_view(X, cam, np.ones((2, 25), bool), cfg, np.random.default_rng(s), with_truth=True)
        for j in range(25):
            for i, p in enumerate(truth.person[j]):
                z.append((det.joints[j][i, :2] - uv[p, j]) / sigma[p, j])
    z = np.concatenate(z)
    assert abs(z.std() - 1.0) < 0.05
    assert np.abs(z).max() < 6.0
    assert abs(z.mean()) < 0.05


def test_occluded_noise_grows_and_scores_drop(rig):
    cfg = BodySimConfig(miss_rate=0.0, limb_swap_rate=0.0, false_positive_rate=0.0, occluded_detect_rate=1.0)
    X = _two_people()[:1]
    cam = rig[0]
    uv = cam.project(X)
    res_v, res_o, sc_v, sc_o = [], [], [], []
    for s in range(60):
        for visible, res, sc in ((True, res_v, sc_v), (False, res_o, sc_o)):
            det = simulate_body_view(X, cam, np.full((1, 25), visible), cfg, np.random.default_rng(s))
            for j in range(25):
                if len(det.joints[j]):
                    res.append(np.linalg.norm(det.joints[j][0, :2] - uv[0, j]))
                    sc.append(det.joints[j][0, 2])
    assert np.median(res_o) > 2.5 * np.median(res_v)
    assert max(sc_o) < min(sc_v)


def test_swaps_misses_and_false_positives_follow_their_rates(rig):
    X = _two_people()
    cam = rig[2]
    cfg = SimConfig.noiseless().body
    cfg.limb_swap_rate = 1.0
    det, truth = simulate_body_view(X, cam, np.ones((2, 25), bool), cfg, np.random.default_rng(1), with_truth=True)
    swapped = sum(int(np.any(truth.physical_joint[j] != j)) for j in range(25))
    assert swapped >= 3  # a whole chain (3 joints) of each person reports the mirrored side
    r_w = B.JOINT_INDEX["r_wrist"]
    for i, phys in enumerate(truth.physical_joint[r_w]):
        p = truth.person[r_w][i]
        np.testing.assert_allclose(det.joints[r_w][i, :2], cam.project(X[p, phys]), atol=1e-9)

    cfg = SimConfig.noiseless().body
    cfg.false_positive_rate = 2.0
    cfg.miss_rate = 0.5
    n_fp, n_real = [], []
    for s in range(40):
        det, truth = simulate_body_view(X, cam, np.ones((2, 25), bool), cfg, np.random.default_rng(s), with_truth=True)
        n_fp.append(sum(int((truth.person[j] < 0).sum()) for j in range(25)))
        n_real.append(sum(int((truth.person[j] >= 0).sum()) for j in range(25)))
        fp_scores = np.concatenate([det.joints[j][truth.person[j] < 0, 2] for j in range(25)])
        assert np.all((fp_scores >= 0.15) & (fp_scores <= 0.4))
    assert abs(np.mean(n_fp) / 25 - 2.0) < 0.25
    assert abs(np.mean(n_real) / 50 - 0.5) < 0.06


def test_close_people_confuse_pafs(rig):
    """Two people 0.25 m apart overlap in some view: some wrong pairs get a non-zero PAF score."""
    X = np.stack([REST_BODY25, REST_BODY25 + [0.25, 0.05, 0.0]])
    cfg = SimConfig.noiseless().body
    confused = 0
    for cam in rig:
        det, truth = simulate_body_view(X, cam, np.ones((2, 25), bool), cfg, np.random.default_rng(0), with_truth=True)
        for k, (a, b) in enumerate(B.PAF_PAIRS):
            other = truth.person[a][:, None] != truth.person[b][None, :]
            confused += int(np.sum(det.pafs[k][other] > 0.3))
    assert confused > 0


def test_occluded_joints_are_hidden_in_the_depth_buffer():
    """A person directly behind another (seen along the line joining them) is occluded, and only by the other."""
    from appliance.render import Renderer
    from appliance.render.mesh import Mesh

    rig = make_rig(num_cameras=4, width=512, height=512, seed=3, distortion=False)
    cam = rig[0]
    toward = cam.center.copy()
    toward[2] = 0.0
    toward /= np.linalg.norm(toward)
    starts = [tuple(0.9 * toward[:2]), tuple(-0.6 * toward[:2])]      # front person, person behind
    seq = StandInSequence(starts, T=1)
    cfg = SimConfig()
    sim = FrameSimulator(rig, cfg, seed=0)
    vis = sim.visibility(seq, 0, seq.present[0])
    hidden = ~vis.body[0, 1, :15]
    assert hidden.sum() >= 5                 # most of the back person is hidden in camera 0
    assert vis.body[0, 0, :15].mean() > 0.8  # the front person is seen
    # check against an independent render: hidden joints have a nearer surface of the front person
    vcam = scaled_camera(cam, cfg.visibility.depth_scale)
    meshes = [Mesh(seq.vertices(0)[p], seq.faces, seq.vertex_colors[p], instance=p) for p in range(2)]
    res = Renderer(vcam.width, vcam.height, room=False).render_instance_depth(vcam, meshes)
    uv, z = vcam.project(seq.joints_body25[0, 1, :15], return_depth=True)
    ui, vi = np.rint(uv).astype(int).T
    assert np.all(res.depth[vi[hidden], ui[hidden]] < z[hidden] - cfg.visibility.depth_tolerance_m)
    assert np.all(res.instance[vi[hidden], ui[hidden]] == 0)
    # without the front person most of them are visible; the rest are hidden by their own body
    alone = Renderer(vcam.width, vcam.height, room=False).render_instance_depth(vcam, meshes[1:])
    again = depth_visibility(alone.depth, alone.instance, vcam, seq.joints_body25[0, 1, :15], 1,
                             cfg.visibility.depth_tolerance_m, cfg.visibility.self_occlusion_m)
    assert again[hidden].mean() > 0.6
    still = hidden & ~again
    assert np.all(alone.instance[vi[still], ui[still]] == 1)
    assert np.all(alone.depth[vi[still], ui[still]] < z[still] - cfg.visibility.self_occlusion_m)


def test_hand_rois_see_close_hands_of_others_and_regress_by_chirality(rig):
    """Hands of two people close together: one RoI gets both boxes; keypoints are chirality-blind,
    the regression is mirrored for the hand of the other chirality."""
    cam = rig[0]
    cfg = SimConfig.noiseless().hand
    seq = StandInSequence([(0.0, 0.0), (0.5, 0.0)], T=1)
    hands = seq.hands[0].copy()
    # put person 1's right hand right next to person 0's left hand
    hands[1, 1] = hands[0, 0] + [0.06, 0.0, 0.0]
    uv_l = cam.project(hands[0, 0]).mean(0)
    f = cam.K[0, 0]
    depth = cam.world_to_camera(hands[0, 0].mean(0))[2]
    radius = f * 0.25 / depth
    rois = [HandRoi(person=0, side=0, center=uv_l, radius=radius), HandRoi(person=1, side=1, center=uv_l, radius=radius)]
    vis = np.ones((2, 2, 21), bool)
    out = simulate_hand_view(hands, seq.hand_pose[0], vis, cam, rois, cfg, np.random.default_rng(0))
    assert {(0, 0), (1, 1)} <= set(out[0].truth)
    assert set(out[0].truth) == set(out[1].truth)
    for a, ta in zip(out[0].detections, out[0].truth):
        b = out[1].detections[out[1].truth.index(ta)]
        np.testing.assert_array_equal(a.keypoints, b.keypoints)          # chirality-blind
        np.testing.assert_array_equal(a.box, b.box)
        proj = cam.project(hands[ta[0], ta[1]])
        np.testing.assert_allclose(a.keypoints[:, :2], proj, atol=1e-9)    # pixel-accurate when visible
        right = (ta[1] == 0, ta[1] == 1)                                   # RoI 0 asks left, RoI 1 right
        for det, ok in ((a, right[0]), (b, right[1])):
            err = np.linalg.norm(det.joints2d - proj, axis=1).mean()
            size = det.box[2] - det.box[0]
            if ok:
                assert err < 0.2 * size
            else:
                mirrored = det.joints2d.copy()
                mirrored[:, 0] = det.box[0] + det.box[2] - mirrored[:, 0]
                assert np.linalg.norm(mirrored - proj, axis=1).mean() < 0.2 * size


def test_self_occluded_hand_is_marked_hidden():
    """A hand behind its own torso (seen from the front) is hidden; the same hand seen from behind is visible."""
    rig = make_rig(num_cameras=4, width=512, height=512, seed=3, distortion=False)
    cam = rig[0]
    toward = cam.center[:2] / np.linalg.norm(cam.center[:2])
    seq = StandInSequence([(0.0, 0.0)], T=1)
    # move the right hand to the torso's back side, away from camera 0
    torso_c = 0.5 * (seq.joints_body25[0, 0, 1] + seq.joints_body25[0, 0, 8])
    seq.hands[0, 0, 1] = seq.hands[0, 0, 1] - seq.hands[0, 0, 1].mean(0) + torso_c - np.r_[0.25 * toward, 0.0]
    sim = FrameSimulator(rig, SimConfig(), seed=0)
    vis = sim.visibility(seq, 0, seq.present[0])
    assert vis.hands[0, 0, 1].mean() < 0.2
    opposite = int(np.argmin([np.dot(c.center[:2], toward) for c in rig]))
    assert vis.hands[opposite, 0, 1].mean() > 0.8


def test_frame_simulation_is_deterministic_and_order_free():
    rig = make_rig(num_cameras=3, width=384, height=384, seed=1)
    seq = StandInSequence([(-0.4, 0.0), (0.4, 0.1)], T=3)
    a = FrameSimulator(rig, SimConfig(), seed=7)
    b = FrameSimulator(rig, SimConfig(), seed=7)
    fa = [a.simulate(seq, t) for t in range(3)]
    fb = [b.simulate(seq, t) for t in (2, 0, 1)]
    fb = {f.frame: f for f in fb}
    for f in fa:
        g = fb[f.frame]
        for v in range(3):
            for x, y in zip(f.body[v].joints + f.body[v].pafs, g.body[v].joints + g.body[v].pafs):
                np.testing.assert_array_equal(x, y)
            assert len(f.hands[v]) == len(g.hands[v])
            for r, s in zip(f.hands[v], g.hands[v]):
                for d, e in zip(r.detections, s.detections):
                    np.testing.assert_array_equal(d.joints2d, e.joints2d)
    c = FrameSimulator(rig, SimConfig(), seed=8).simulate(seq, 0)
    assert any(not np.array_equal(x, y) for x, y in zip(fa[0].body[0].joints, c.body[0].joints))
