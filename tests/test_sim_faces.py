"""Faces that move: speech opens the jaw (landmarks, mesh, detections), eyes turn, ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE, landmark_basis, load_anny_model, pose_landmarks
from appliance.sim import face_motion as F
from appliance.sim.scenes import build_scene
from appliance.skeletons import face68
from appliance.skeletons.smplx_layout import JOINT_INDEX as SJ

CHIN, UPPER_LIP_IN, LOWER_LIP_IN = 8, 62, 66
UPPER_FACE = list(range(17, 31))  # brows and nose bridge: the jaw does not move them


@pytest.fixture(scope="module")
def studio():
    return build_scene("studio", 300, 0)


def _face_at_rest(model, weights: dict[str, float]) -> np.ndarray:
    """(68, 3) face landmarks of the default body in the rest pose with these expression weights."""
    rest = model.rest(torch.tensor([DEFAULT_PHENOTYPE]))
    reg = face68.face68_regressor(model)
    basis = landmark_basis(model, rest, reg.indices, reg.weights)
    tr = torch.eye(4).expand(1, model.num_bones, 4, 4).contiguous()
    w = torch.zeros((1, len(model.expression_labels)))
    for name, value in weights.items():
        w[0, model.expression_labels.index(name)] = value
    return pose_landmarks(basis, tr, w)[0, 0].numpy().astype(np.float64)


def test_jaw_opening_moves_the_chin_and_lips_not_the_upper_face():
    model = load_anny_model()
    closed = _face_at_rest(model, {})
    opened = _face_at_rest(model, {"jawOpen": 0.5})
    drop = closed[CHIN, 2] - opened[CHIN, 2]
    assert 0.010 < drop < 0.030, f"chin drop {drop * 1000:.1f} mm at jawOpen 0.5"
    gap_closed = np.linalg.norm(closed[UPPER_LIP_IN] - closed[LOWER_LIP_IN])
    gap_open = np.linalg.norm(opened[UPPER_LIP_IN] - opened[LOWER_LIP_IN])
    assert gap_open - gap_closed > 0.008
    assert np.abs(opened[UPPER_FACE] - closed[UPPER_FACE]).max() < 1e-3


def test_jaw_rotation_opens_about_the_left_axis():
    model = load_anny_model()
    rest = model.rest(torch.tensor([DEFAULT_PHENOTYPE]))
    labels = model.expression_labels
    w = np.zeros((4, 1, len(labels)))
    w[1, 0, labels.index("jawOpen")] = 0.25
    w[2, 0, labels.index("jawOpen")] = 0.5
    w[3, 0, labels.index("jawLeft")] = 0.5
    rv = F.jaw_rotvec(model, rest, w)[:, 0].astype(np.float64)
    np.testing.assert_allclose(rv[0], 0.0, atol=1e-7)
    # opening: + about the person's left axis (x), growing with the weight
    assert rv[1, 0] > 0.02 and rv[2, 0] > 1.8 * rv[1, 0] and np.abs(rv[2, 1:]).max() < 0.2 * rv[2, 0]
    assert np.degrees(rv[2, 0]) < 20.0
    # jawLeft: the chin (in front of and below the pivot) swings to the person's left (+x):
    # a turn + about z (up) and - about y (back), little about x
    assert rv[3, 2] > 0.01 and rv[3, 1] < 0 and np.linalg.norm(rv[3, 1:]) > 2 * abs(rv[3, 0])


def test_speech_moves_the_jaw_only_while_talking_and_smoothly(studio):
    labels = list(studio.expression_labels)
    e = studio.params["expression"]
    jaw = e[..., labels.index("jawOpen")]
    talking = studio.params["talking"]
    assert talking.any() and (~talking).any()
    assert np.all(jaw[~talking] < 0.03), "the jaw moves outside speech"
    assert jaw[talking].mean() > 0.06 and jaw.max() > 0.25
    assert np.abs(np.diff(jaw, axis=0)).max() < 0.2, "the jaw jumps between frames"
    assert e.min() >= 0.0 and e.max() <= 1.0
    # some variety: visemes beyond the jaw
    for name in ("mouthFunnel", "mouthStretchLeft", "mouthPressLeft"):
        assert e[..., labels.index(name)][talking].max() > 0.1, name


def test_landmarks_and_jaw_rotation_follow_the_jaw(studio):
    labels = list(studio.expression_labels)
    jaw = studio.params["expression"][..., labels.index("jawOpen")]
    gap = np.linalg.norm(studio.face68[:, :, LOWER_LIP_IN] - studio.face68[:, :, UPPER_LIP_IN], axis=-1)
    angle = studio.params["jaw_rotvec"][..., 0]
    for p in range(studio.num_people):
        assert np.corrcoef(gap[:, p], jaw[:, p])[0, 1] > 0.9
        assert np.corrcoef(angle[:, p], jaw[:, p])[0, 1] > 0.98
    # the mesh opens too: the chin vertex of the rendered mesh is the chin landmark
    t, p = np.unravel_index(np.argmax(jaw), jaw.shape)
    chin = studio.vertices(int(t))[p, face68.face68_vertex_ids(studio._model)[CHIN]]
    np.testing.assert_allclose(chin, studio.face68[t, p, CHIN], atol=1e-4)


def test_eyes_turn_with_the_gaze_in_the_mesh(studio):
    from appliance.sim.people import iris_vertices

    gaze = studio.params["gaze"]
    lo, hi = F.EYE_LIMITS_DEG["eye_yaw"]
    assert gaze[..., 0].min() >= lo and gaze[..., 0].max() <= hi
    assert gaze[..., 0].std() > 3.0 and gaze[..., 1].std() > 2.0
    rv = studio.params["eye_rotvec"]
    assert rv.shape == (studio.num_frames, studio.num_people, 2, 3)
    bi = {n: i for i, n in enumerate(studio.bone_labels)}
    np.testing.assert_allclose(rv, studio.params["bone_rotvec"][:, :, [bi["eye.L"], bi["eye.R"]]])
    # the iris of the left eye moves along the head's left axis as sin(yaw)
    model = studio._model
    iris = iris_vertices(model)
    left_iris = iris[: len(iris) // 2]
    p = 0
    frames = np.arange(0, studio.num_frames, 10)
    side, want = [], []
    for t in frames:
        v = studio.vertices(int(t))[p].astype(np.float64)
        f = studio.face68[t, p].astype(np.float64)
        left_axis = f[16] - f[0]
        left_axis /= np.linalg.norm(left_axis)
        centre = studio.joints_smplx[t, p, SJ["left_eye_smplhf"]]
        d = v[left_iris].mean(0) - centre
        side.append(d @ left_axis / np.linalg.norm(d))
        want.append(np.sin(np.radians(gaze[t, p, 0, 0])))
    assert np.corrcoef(side, want)[0, 1] > 0.95


def test_face_detections_open_their_mouths(studio):
    from appliance.sim.config import sim_config_from_dict
    from appliance.sim.detections import FrameSimulator
    from appliance.sim.rig import make_rig

    labels = list(studio.expression_labels)
    jaw = studio.params["expression"][..., labels.index("jawOpen")]
    p = int(np.argmax(jaw.max(0)))
    t_open = int(np.argmax(jaw[:, p]))
    t_shut = int(np.argmin(np.abs(np.arange(studio.num_frames) - t_open) + 1000 * jaw[:, p]))
    rig = make_rig(num_cameras=6, width=1024, height=1024, seed=0)
    cfg = sim_config_from_dict({"face": {"noise_px": 0.0, "noise_per_metre": 0.0, "miss_rate": 0.0}})
    sim = FrameSimulator(rig, cfg, seed=0)
    gaps = {}
    for t in (t_open, t_shut):
        fd = sim.simulate(studio, t)
        best = 0.0
        for v, cam in enumerate(rig):
            for det, who in zip(fd.faces[v], fd.face_truth[v]):
                if who == p:
                    uv = det.landmarks[:, :2]
                    best = max(best, np.linalg.norm(uv[LOWER_LIP_IN] - uv[UPPER_LIP_IN])
                               / np.linalg.norm(uv[16] - uv[0]))
        gaps[t] = best
    assert gaps[t_open] > 0.0, "the face was not detected in any view"
    assert gaps[t_open] > gaps[t_shut] + 0.05


def test_face_tracks_are_seeded():
    labels = load_anny_model().expression_labels
    a = [F.gaze_track(np.random.default_rng(s), 90, 30.0) for s in (1, 1, 2)]
    np.testing.assert_array_equal(a[0], a[1])
    assert not np.array_equal(a[0], a[2])
    talk = np.zeros(90, bool)
    talk[10:80] = True
    s = F.speech_weights(np.random.default_rng(3), talk, 30.0, labels)
    assert s[:10].max() == 0.0 and s[80:].max() == 0.0 and s[10:80, labels.index("jawOpen")].max() > 0.1


def test_groundtruth_npz_holds_the_face(tmp_path):
    from appliance.sim.export import write_full_groundtruth

    seq = build_scene("solo", 6, 1)
    write_full_groundtruth(tmp_path / "gt.npz", seq)
    with np.load(tmp_path / "gt.npz") as gt:
        T, P = 6, 1
        assert gt["expression"].shape == (T, P, 52) and list(gt["expression_labels"]) == list(seq.expression_labels)
        assert gt["jaw_rotvec"].shape == (T, P, 3) and gt["eye_rotvec"].shape == (T, P, 2, 3)
        assert list(gt["eye_bones"]) == ["eye.L", "eye.R"]
        assert gt["gaze"].shape == (T, P, 2, 2) and gt["talking"].shape == (T, P)
        assert gt["joints_smplx"].shape == (T, P, 55, 3) and gt["face68"].shape == (T, P, 68, 3)
        np.testing.assert_array_equal(gt["expression"], seq.params["expression"])
