"""Two-stage fitting: a noiseless fit recovers the generating pose and shape; missing parts still
give a body fit; body-only fitting; settings; the smplx stream record."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from appliance.errors import ConfigError
from appliance.fitting import FittingConfig, PersonObservation, TotalFitter
from appliance.fitting.fitter import BLOCK
from appliance.fitting.kinematics import ShapeBatch
from appliance.fitting.observations import FaceView, HandObservation, HandView
from appliance.geometry import CameraGroup
from appliance.sim.rig import make_rig

PHENOTYPE = np.array([0.3, 0.7, 0.6, 0.4, 0.65, 0.45])


@pytest.fixture(scope="module")
def fitter_parts():
    from appliance.bodymodels.anny_model import load_anny_model

    model = load_anny_model()
    rig = CameraGroup(list(make_rig(6, seed=0)))
    return model, rig


def _true_motion(layout, frames: int, rng):
    """A smooth synthetic motion: parameters (frames, N) of the SMPL-X layout."""
    x = np.zeros((frames, layout.size))
    base = rng.normal(0, 0.25, layout.size)
    base[layout.slice("body_pose")] = rng.normal(0, 0.2, 63)
    for name in ("left_hand_pose", "right_hand_pose"):
        base[layout.slice(name)] = np.abs(rng.normal(0, 0.4, 45)) * np.tile([1.0, 0.2, 0.2], 15)
    base[layout.slice("expression")] = 0.0
    # feet (not estimated) at rest, collars nearly (the prior holds them stiffly)
    fixed = [layout.slice("body_pose").start + 3 * i + k for i in (9, 10) for k in range(3)]
    base[fixed] = 0.0
    collars = [layout.slice("body_pose").start + 3 * i + k for i in (12, 13) for k in range(3)]
    base[collars] *= 0.2
    for t in range(frames):
        x[t] = base
        x[t, 0:3] = [0.2 + 0.01 * t, -0.3, 0.95]
        x[t, 3:6] = [0.0, 0.0, 0.3 + 0.02 * t]
        e = np.zeros(layout.slice("expression").stop - layout.slice("expression").start)
        e[24] = 0.5 + 0.4 * np.sin(0.3 * t)  # jawOpen
        e[43] = 0.6  # mouthSmileLeft
        x[t, layout.slice("expression")] = e
    return x


def _observe(fitter, shape, x, rig, track_id=0, hands=True, face=True):
    """Noiseless observations of one person posed by ``x``."""
    pts = fitter.kin.points(ShapeBatch.stack([shape]), x[None])[0]
    joints = np.ones((25, 4))
    joints[:, :3] = pts[BLOCK["body25"]]
    obs = PersonObservation(track_id, joints)
    if hands:
        for side in ("left", "right"):
            views = [HandView(v, np.concatenate([cam.project(pts[BLOCK[f"{side}_hand"]]), np.ones((21, 1))], 1))
                     for v, cam in enumerate(rig)]
            reg = x[fitter.layout.slice(f"{side}_hand_pose")] + 0.05
            obs.hands[side] = HandObservation(side, views, reg)
    if face:
        obs.face = [FaceView(v, np.concatenate([cam.project(pts[BLOCK["face68"]]), np.ones((68, 1))], 1))
                    for v, cam in enumerate(rig)]
    return obs, pts


def test_noiseless_fit_recovers_pose_and_shape(fitter_parts):
    model, rig = fitter_parts
    fitter = TotalFitter(rig, FittingConfig(), model)
    true_rest = model.rest(torch.tensor(PHENOTYPE[None], dtype=torch.float32))
    true_shape = fitter.kin.body_shape(true_rest)
    rng = np.random.default_rng(0)
    xs = _true_motion(fitter.layout, 16, rng)
    for t, x in enumerate(xs):
        obs, pts = _observe(fitter, true_shape, x, rig)
        res = fitter.fit(t, [obs])[0]
    err = {part: np.linalg.norm(np.concatenate([res.body25, res.hands[0], res.hands[1], res.face68])
                                [BLOCK[part]] - pts[BLOCK[part]], axis=1).max() for part in BLOCK}
    assert err["body25"] < 0.008 and err["left_hand"] < 0.005 and err["right_hand"] < 0.005, err
    assert err["face68"] < 0.003, err
    mean_body = np.linalg.norm(res.body25 - pts[BLOCK["body25"]], axis=1).mean()
    assert mean_body < 0.004
    assert res.shape_final
    # the shape: the same bone lengths as the true body (phenotype directions that do not change
    # lengths are not observable, so compare what is)
    est = fitter.shapes.model_lengths(res.shape)
    true = fitter.shapes.model_lengths(PHENOTYPE)
    assert np.abs(est - true)[:8].max() < 0.005  # arm and leg segments
    assert np.abs(est - true).max() < 0.015
    # the pose: the well-observed joints' rotations come back
    p = res.params
    true_p = fitter.layout.unpack(xs[-1])
    from appliance.fitting.kinematics import matrix_to_rotvec, rotvec_to_matrix

    assert np.abs(p["transl"] - true_p["transl"]).max() < 0.02
    # the pelvis pitch trades off against the hips and spine (the joints hardly move): the
    # heading is what the data fix
    rel = rotvec_to_matrix(p["global_orient"]).T @ rotvec_to_matrix(true_p["global_orient"])
    assert np.linalg.norm(matrix_to_rotvec(rel)) < 0.15
    fwd = lambda v: (rotvec_to_matrix(v) @ [0.0, -1.0, 0.0])[:2]  # noqa: E731
    assert fwd(p["global_orient"]) @ fwd(true_p["global_orient"]) / (
        np.linalg.norm(fwd(p["global_orient"])) * np.linalg.norm(fwd(true_p["global_orient"]))) > np.cos(0.05)
    # twists about a limb's own axis trade off along the chain (elbow vs shoulder vs wrist);
    # the finger curls and the mouth are seen directly
    for side in ("left_hand_pose", "right_hand_pose"):
        assert np.abs(p[side] - true_p[side]).mean() < 0.1, side
    jaw = model.expression_labels.index("jawOpen")
    assert abs(p["expression"][jaw] - true_p["expression"][jaw]) < 0.1


def test_a_person_never_seen_by_hands_or_face_still_gets_a_body_fit(fitter_parts):
    model, rig = fitter_parts
    fitter = TotalFitter(rig, FittingConfig(), model)
    shape = fitter.kin.body_shape(fitter.shapes.default_rest())
    x = _true_motion(fitter.layout, 1, np.random.default_rng(3))[0]
    seen, _ = _observe(fitter, shape, x, rig, track_id=1)
    unseen, pts = _observe(fitter, shape, x + np.r_[1.5, 0, 0, np.zeros(fitter.layout.size - 3)], rig,
                           track_id=2, hands=False, face=False)
    for t in range(4):
        res = {r.track_id: r for r in fitter.fit(t, [seen, unseen])}
    r = res[2]
    assert np.linalg.norm(r.body25 - pts[BLOCK["body25"]], axis=1).mean() < 0.02
    assert r.confidence["left_hand"] == 0.0 and r.confidence["face"] == 0.0
    assert res[1].confidence["face"] > 0.0
    assert np.isfinite(r.joints55).all() and r.joints55.shape == (55, 3)


def test_a_tracked_persons_fit_does_not_depend_on_a_new_track_beside_it(fitter_parts):
    # people of a frame are fitted in one batch, but each with its own iteration limits: a new
    # track (30 stage-1 iterations, a second stage 2 with its first detector offsets) must not
    # change the fit of a person tracked for frames (1 stage-1 iteration)
    model, rig = fitter_parts
    xs = _true_motion(TotalFitter(rig, FittingConfig(), model).layout, 4, np.random.default_rng(5))
    out = []
    for with_new in (False, True):
        fitter = TotalFitter(rig, FittingConfig(), model)
        shape = fitter.kin.body_shape(fitter.shapes.default_rest())
        for t, x in enumerate(xs):
            people = [_observe(fitter, shape, x, rig, track_id=1)[0]]
            if with_new and t == len(xs) - 1:
                moved = x + np.r_[1.5, 0, 0, np.zeros(fitter.layout.size - 3)]
                people.append(_observe(fitter, shape, moved, rig, track_id=2)[0])
            res = {r.track_id: r for r in fitter.fit(t, people)}
        out.append(res)
    alone, beside = out
    assert set(beside) == {1, 2}
    for part in ("transl", "global_orient", "body_pose", "left_hand_pose", "expression"):
        np.testing.assert_allclose(beside[1].params[part], alone[1].params[part], atol=1e-9, err_msg=part)
    assert beside[2].energy["iterations"][0] > 1  # the new track did run its longer stage 1


def test_shape_lengths_from_the_affine_landmarks_equal_a_whole_rest_body(fitter_parts):
    # the shape estimator evaluates the BODY25 segment lengths from anny's blendshapes at the
    # landmarks' points only; they must be the lengths of the whole rest body it stands for
    from appliance.fitting.shape import BONE_PAIRS

    model, rig = fitter_parts
    shapes = TotalFitter(rig, FittingConfig(), model).shapes
    a, b = np.array(BONE_PAIRS).T
    for phen in (PHENOTYPE, np.array([0.9, 0.1, 0.8, 0.2, 0.3, 0.7])):
        pts = shapes._body25.apply(shapes.rest(phen, keep=False).points()[0].numpy().astype(np.float64))
        whole = np.linalg.norm(pts[a] - pts[b], axis=1)
        np.testing.assert_allclose(shapes.model_lengths(phen, keep=False), whole, atol=1e-5)
    assert shapes._affine is not None  # the affine path ran


def test_body_only_fitting_ignores_hands_and_faces(fitter_parts):
    model, rig = fitter_parts
    fitter = TotalFitter(rig, FittingConfig(hands=False, face=False), model)
    shape = fitter.kin.body_shape(fitter.shapes.default_rest())
    x = _true_motion(fitter.layout, 1, np.random.default_rng(4))[0]
    obs, pts = _observe(fitter, shape, x, rig)
    for v in obs.hands["left"].views:  # garbage hand keypoints must not matter
        v.keypoints[:, :2] += 300.0
    for t in range(3):
        res = fitter.fit(t, [obs])[0]
    assert np.linalg.norm(res.body25 - pts[BLOCK["body25"]], axis=1).mean() < 0.01
    assert np.abs(res.params["left_hand_pose"]).max() == 0.0  # never fitted, never set
    assert res.confidence["left_hand"] == 0.0


def test_config_checks_keys_types_and_modes(tmp_path):
    import tomllib
    from pathlib import Path

    with pytest.raises(ConfigError, match="did you mean 'lambda_b3d'"):
        FittingConfig.from_table({"lambda_b3": 1.0})
    with pytest.raises(ConfigError, match="expected float"):
        FittingConfig.from_table({"lambda_b3d": "10"})
    with pytest.raises(ConfigError, match="mode"):
        FittingConfig.from_table({"mode": "three_stage"})
    with pytest.raises(ConfigError, match=">= 0"):
        FittingConfig.from_table({"stage2_iterations": -1})
    # configs/fitting.toml documents exactly the defaults
    table = tomllib.loads((Path(__file__).resolve().parents[1] / "configs" / "fitting.toml").read_text())["fitting"]
    assert FittingConfig.from_table(table) == FittingConfig()
    assert set(table) == set(FittingConfig.__dataclass_fields__)


def test_detector_offsets_are_learned_per_track(fitter_parts):
    """A detector whose BODY25 points sit at constant offsets from the model's landmarks (in the
    bones' frames, as OpenPose's ears and shoulders do): the fitted BODY25 joints converge to the
    detector's points, and with the observation model off they do not."""
    model, rig = fitter_parts
    rng = np.random.default_rng(5)
    probe = TotalFitter(rig, FittingConfig(hands=False, face=False), model)
    true_rest = model.rest(torch.tensor(PHENOTYPE[None], dtype=torch.float32))
    off = np.zeros((probe.kin.num_landmarks, 3))
    off[BLOCK["body25"]] = rng.normal(0, 0.025, (25, 3))
    detector_shape = probe.kin.with_offsets(probe.kin.body_shape(true_rest), off)
    xs = _true_motion(probe.layout, 60, rng)
    errors = {}
    for frames in (30, 0):
        fitter = TotalFitter(rig, FittingConfig(hands=False, face=False, offset_frames=frames), model)
        for t, x in enumerate(xs):
            obs, pts = _observe(fitter, detector_shape, x, rig, hands=False, face=False)
            res = fitter.fit(t, [obs])[0]
        errors[frames] = np.linalg.norm(res.body25 - pts[BLOCK["body25"]], axis=1).mean()
    assert errors[30] < 0.005, errors
    assert errors[0] > 2 * errors[30], errors


def test_a_fitter_restored_from_saved_tracks_goes_on_as_if_never_stopped(fitter_parts, tmp_path):
    """Noisy skeletons: a fitter stopped after 5 frames (shape and offsets still being
    estimated) and rebuilt from its saved tracks (through the state file) fits the next
    frames exactly as one that never stopped; a fresh fitter estimates another shape."""
    from appliance.errors import DataFormatError
    from appliance.fitting.persistence import restore_tracks, tracks_state
    from appliance.service.state_file import load_state, save_state

    model, rig = fitter_parts
    config = FittingConfig(hands=False, face=False)
    probe = TotalFitter(rig, config, model)
    true_shape = probe.kin.body_shape(model.rest(torch.tensor(PHENOTYPE[None], dtype=torch.float32)))
    rng = np.random.default_rng(3)
    xs = _true_motion(probe.layout, 16, rng)
    obs = []
    for x in xs:
        o, _ = _observe(probe, true_shape, x, rig, track_id=7, hands=False, face=False)
        o.joints[:, :3] += rng.normal(0, 0.01, (25, 3))
        obs.append(o)

    def fit(fitter, frames):
        return [fitter.fit(t, [obs[t]])[0] for t in frames]

    steady = fit(TotalFitter(rig, config, model), range(16))
    first = TotalFitter(rig, config, model)
    fit(first, range(5))
    save_state(tmp_path / "fitting.npz", tracks_state(first), {"epoch": 1})
    arrays, meta = load_state(tmp_path / "fitting.npz", 60.0)
    resumed = TotalFitter(rig, config, model)
    assert restore_tracks(resumed, arrays) == 1 and meta["epoch"] == 1
    after = fit(resumed, range(5, 16))
    fresh = fit(TotalFitter(rig, config, model), range(5, 16))
    for a, b in zip(steady[5:], after):
        assert np.array_equal(a.shape, b.shape) and a.shape_final == b.shape_final
        np.testing.assert_allclose(a.joints55, b.joints55, atol=1e-9)
    assert steady[-1].shape_final and np.abs(fresh[-1].shape - steady[-1].shape).max() > 1e-3
    # tracks of another layout are refused, saying what does not fit
    bad = dict(arrays, x=arrays["x"][:, :10])
    with pytest.raises(DataFormatError, match="x is"):
        restore_tracks(TotalFitter(rig, config, model), bad)
