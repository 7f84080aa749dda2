"""The optional SMPL-X backend on a synthetic SMPLX_NEUTRAL.npz (right keys and shapes, made-up
numbers): loading and its errors, rest shapes, forward kinematics against hand-computed
cases, skinning, pose correctives, expressions, landmark regressors, config selection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from appliance.bodymodels.anny_model import landmark_basis, pose_landmarks
from appliance.bodymodels.smplx_model import (
    SURFACE_VERTEX_IDS, kinematic_chain, load_body_model, load_smplx_model,
)
from appliance.errors import ConfigError, DataFormatError
from appliance.skeletons import smplx_layout
from appliance.skeletons.smplx_layout import JOINT_INDEX as SJ
from tests._smplx_synthetic import joint_positions, synthetic_smplx, write_synthetic_smplx


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    """A synthetic file with the official vertex count (10475) and face landmarks."""
    path = tmp_path_factory.mktemp("smplx") / "SMPLX_NEUTRAL.npz"
    write_synthetic_smplx(path)
    return load_smplx_model(path)


@pytest.fixture(scope="module")
def small_path(tmp_path_factory):
    """A small synthetic file (330 vertices, 400 shape + expression components, posedirs)."""
    path = tmp_path_factory.mktemp("smplx_small") / "SMPLX_SMALL.npz"
    return write_synthetic_smplx(path, num_vertices=330, shape_components=400, posedirs=True, landmarks=False)


def _rot(axis, deg):
    a = np.radians(deg)
    x, y, z = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _pose(model, rest, rots: dict, transl=(0.0, 0.0, 0.0)):
    R = torch.eye(3).repeat(1, model.num_bones, 1, 1)
    for name, m in rots.items():
        R[0, SJ[name]] = torch.as_tensor(m, dtype=torch.float32)
    return model.forward_kinematics(rest.bone_poses, R, torch.tensor(np.asarray(transl, dtype=np.float32)[None]))


def test_loads_the_interface_the_fitter_uses(official):
    m = official
    assert m.name == "smplx" and m.num_vertices == 10475 and m.num_bones == 55
    assert m.bone_labels == list(smplx_layout.JOINT_NAMES) and m.bone_parents == list(smplx_layout.PARENTS)
    assert m.phenotype_labels == [f"beta{i}" for i in range(10)]
    assert m.expression_labels == [f"expression{i}" for i in range(10)]  # < 400 components: 10 + 10
    assert m.faces.shape[1] == 3 and m.faces.dtype == torch.int64
    np.testing.assert_array_equal(m.reference_orientations.numpy(), np.broadcast_to(np.eye(3), (55, 3, 3)))
    assert m.point_weights.shape[0] == m.num_points == 10475 + 55
    np.testing.assert_allclose(m.point_weights.sum(1).numpy(), 1.0, atol=1e-6)


def test_rest_joints_are_the_regressed_shaped_vertices(official):
    rest = official.rest(torch.zeros((1, 10)))
    np.testing.assert_allclose(rest.bone_heads[0].numpy(), joint_positions(), atol=1e-5)
    np.testing.assert_array_equal(rest.bone_poses[0, :, :3, :3].numpy(), np.broadcast_to(np.eye(3), (55, 3, 3)))
    data = synthetic_smplx()
    betas = np.linspace(-2, 2, 10)
    rest2 = official.rest(torch.tensor(betas[None], dtype=torch.float32))
    want_v = data["v_template"] + data["shapedirs"][:, :, :10] @ betas
    np.testing.assert_allclose(rest2.vertices[0].numpy(), want_v, atol=1e-5)
    np.testing.assert_allclose(rest2.bone_heads[0].numpy(), data["J_regressor"] @ want_v, atol=1e-5)


def test_forward_kinematics_against_hand_computed_cases(official):
    m = official
    rest = m.rest(torch.zeros((1, 10)))
    j = rest.bone_heads[0].numpy().astype(np.float64)
    hip, knee, ankle, foot = (SJ[n] for n in ("left_hip", "left_knee", "left_ankle", "left_foot"))
    # identity: every joint at rest, transforms identity
    T, W = _pose(m, rest, {}, transl=j[0])
    np.testing.assert_allclose(W[0, :, :3, 3].numpy(), j, atol=1e-5)
    np.testing.assert_allclose(T[0, :, :3, :3].numpy(), np.broadcast_to(np.eye(3), (55, 3, 3)), atol=1e-6)
    # the knee bent 90 degrees about x: the ankle swings about the knee, the hip stays
    Rk = _rot([1, 0, 0], 90)
    _, W = _pose(m, rest, {"left_knee": Rk}, transl=j[0])
    p = W[0, :, :3, 3].numpy()
    np.testing.assert_allclose(p[ankle], j[knee] + Rk @ (j[ankle] - j[knee]), atol=1e-5)
    np.testing.assert_allclose(p[foot], j[knee] + Rk @ (j[foot] - j[knee]), atol=1e-5)
    np.testing.assert_allclose(p[SJ["right_ankle"]], j[SJ["right_ankle"]], atol=1e-6)
    # local rotations compose down the chain (SMPL convention: in the parent's frame)
    Rh = _rot([0, 0, 1], 30)
    _, W = _pose(m, rest, {"left_hip": Rh, "left_knee": Rk}, transl=j[0])
    p = W[0, :, :3, 3].numpy()
    np.testing.assert_allclose(p[knee], j[hip] + Rh @ (j[knee] - j[hip]), atol=1e-5)
    np.testing.assert_allclose(p[ankle], j[hip] + Rh @ (j[knee] - j[hip]) + Rh @ Rk @ (j[ankle] - j[knee]), atol=1e-5)
    np.testing.assert_allclose(W[0, ankle, :3, :3].numpy(), Rh @ Rk, atol=1e-5)
    # the root: global orientation about the pelvis, then the translation (the posed pelvis)
    Rr = _rot([0, 1, 0], -70)
    t = np.array([0.5, 1.0, -2.0])
    _, W = _pose(m, rest, {"pelvis": Rr}, transl=t)
    np.testing.assert_allclose(W[0, :, :3, 3].numpy(), t + (j - j[0]) @ Rr.T, atol=1e-5)


def test_skinning_follows_the_joints(official):
    m = official
    rest = m.rest(torch.zeros((1, 10)))
    Rk = _rot([1, 0, 0], 45)
    T, W = _pose(m, rest, {"left_knee": Rk}, transl=rest.bone_heads[0, 0].numpy())
    v = m.skin_all_vertices(rest.vertices, T)[0].numpy()
    w = synthetic_smplx()["weights"]
    only_knee = np.flatnonzero(np.isclose(w[:, SJ["left_knee"]], 1.0))
    j = rest.bone_heads[0].numpy()
    want = j[SJ["left_knee"]] + (rest.vertices[0].numpy()[only_knee] - j[SJ["left_knee"]]) @ Rk.T
    np.testing.assert_allclose(v[only_knee], want, atol=1e-5)
    # the sparse path (vertices + joint points) agrees with the dense one, joints included
    ids = torch.tensor([int(only_knee[0]), 10475 + SJ["left_ankle"]])
    pts = m.skin(rest.points()[:, ids], ids, T)[0].numpy()
    np.testing.assert_allclose(pts[0], v[only_knee[0]], atol=1e-5)
    np.testing.assert_allclose(pts[1], W[0, SJ["left_ankle"], :3, 3].numpy(), atol=1e-5)


def test_pose_correctives_are_optional_and_linear_in_the_rotations(small_path):
    plain = load_smplx_model(small_path)
    corr = load_smplx_model(small_path, pose_correctives=True)
    assert plain.expression_labels == [f"expression{i}" for i in range(10)] and not plain.pose_correctives
    rest = corr.rest(torch.zeros((1, 10)))
    Re = _rot([0, 0, 1], 60)
    T, _ = _pose(corr, rest, {"left_elbow": Re, "pelvis": _rot([1, 0, 0], 20)})
    offsets = corr.pose_offsets(T)[0].numpy()
    data = synthetic_smplx(num_vertices=330, shape_components=400, posedirs=True, landmarks=False)
    feat = np.zeros((54, 3, 3))
    feat[SJ["left_elbow"] - 1] = Re - np.eye(3)  # the root's rotation is not a feature
    want = data["posedirs"].reshape(-1, 486) @ feat.reshape(-1)
    np.testing.assert_allclose(offsets, want.reshape(330, 3), atol=1e-5)
    diff = corr.skin_all_vertices(rest.vertices, T) - plain.skin_all_vertices(rest.vertices, T)
    assert diff.abs().max() > 1e-4
    np.testing.assert_allclose(corr.pose_offsets(_pose(corr, rest, {})[0]).numpy(), 0.0, atol=1e-7)


def test_expressions_from_the_400_component_layout(small_path):
    m = load_smplx_model(small_path, num_betas=5, num_expressions=3)
    data = synthetic_smplx(num_vertices=330, shape_components=400, posedirs=True, landmarks=False)
    w = torch.tensor([[0.5, -1.0, 2.0]])
    ids = torch.arange(330)
    off = m.expression_offsets(w, ids)[0].numpy()
    np.testing.assert_allclose(off, data["shapedirs"][:, :, 300:303] @ w[0].numpy(), atol=1e-5)
    assert len(m.phenotype_labels) == 5


def test_landmark_basis_and_regressors_work_on_it(official):
    m = official
    regs = m.regressors()
    assert set(regs) == {"body25", "left_hand", "right_hand", "face68", "smplx55"}
    assert [len(regs[k].names) for k in ("body25", "left_hand", "right_hand", "face68", "smplx55")] == [25, 21, 21, 68, 55]
    assert regs["body25"].indices[0, 0] == SURFACE_VERTEX_IDS["nose"]
    rest = m.rest(torch.zeros((1, 10)))
    T, W = _pose(m, rest, {"left_shoulder": _rot([0, 0, 1], -40), "right_knee": _rot([1, 0, 0], 30)},
                 transl=(0.1, 0.9, 0.0))
    for name, reg in regs.items():
        basis = landmark_basis(m, rest, reg.indices, reg.weights)
        got = pose_landmarks(basis, T, torch.zeros((1, 10)))[0, 0].numpy()
        pts = m.skin(rest.points(), torch.arange(m.num_points), T)[0].numpy()
        np.testing.assert_allclose(got, reg.apply(pts), atol=1e-4, err_msg=name)
    np.testing.assert_allclose(pose_landmarks(landmark_basis(m, rest, regs["smplx55"].indices, regs["smplx55"].weights),
                                              T, torch.zeros((1, 10)))[0, 0].numpy(), W[0, :, :3, 3].numpy(), atol=1e-5)


def test_regressors_need_the_official_topology(small_path):
    with pytest.raises(DataFormatError, match="SMPLX_SMALL.npz: 330 vertices.*10475"):
        load_smplx_model(small_path).regressors()


def test_bad_files_get_errors_naming_the_file_and_key(tmp_path):
    with pytest.raises(DataFormatError, match="nowhere.npz: SMPL-X model file not found"):
        load_smplx_model(tmp_path / "nowhere.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(DataFormatError, match="junk.npz"):
        load_smplx_model(junk)
    base = synthetic_smplx(num_vertices=330, landmarks=False)
    cases = {
        "J_regressor": ("missing", "missing J_regressor"),
        "weights": (np.ones((330, 54)) / 54, r"weights: expected \(330, 55\)"),
        "kintree_table": (np.zeros((2, 55), np.int64), "not the SMPL-X joint tree"),
        "v_template": (np.full((330, 3), np.nan), "v_template: non-finite"),
        "f": (np.array([[0, 1, 999]]), "f: expected"),
    }
    for key, (value, msg) in cases.items():
        data = dict(base)
        if isinstance(value, str):
            del data[key]
        else:
            data[key] = value
        path = tmp_path / f"bad_{key}.npz"
        np.savez(path, **data)
        with pytest.raises(DataFormatError, match=f"bad_{key}.npz: .*{msg}"):
            load_smplx_model(path)
    ok = tmp_path / "ok.npz"
    np.savez(ok, **base)
    with pytest.raises(ConfigError, match="11 betas asked"):
        load_smplx_model(ok, num_betas=11)
    with pytest.raises(DataFormatError, match="no posedirs"):
        np.savez(ok, **{k: v for k, v in base.items() if k != "posedirs"})
        load_smplx_model(ok, pose_correctives=True)


def test_the_config_selects_the_backend(tmp_path):
    path = write_synthetic_smplx(tmp_path / "m.npz", num_vertices=330, landmarks=False)
    m = load_body_model({"body_model": "smplx", "smplx_path": str(path), "smplx_betas": 4})
    assert m.name == "smplx" and len(m.phenotype_labels) == 4
    with pytest.raises(ConfigError, match='needs smplx_path'):
        load_body_model({"body_model": "smplx"})
    with pytest.raises(ConfigError, match='expected "anny" or "smplx"'):
        load_body_model({"body_model": "smpl"}, where="fitting")
    with pytest.raises(DataFormatError, match="missing.npz: SMPL-X model file not found"):
        load_body_model({"body_model": "smplx", "smplx_path": str(tmp_path / "missing.npz")})


def test_kinematic_chain_orders_levels():
    levels, idx = kinematic_chain([-1, 0, 0, 1, 3, 2])
    local, order, inverse, parent = idx.tolist()
    assert levels == [(0, 1), (1, 3), (3, 5), (5, 6)]
    assert order == [0, 1, 2, 3, 5, 4] and [order[i] for i in inverse] == list(range(6))
    assert parent == [0, 0, 0, 1, 3, 2]
    # local: index of the parent inside the previous level
    assert local == [0, 0, 0, 0, 1, 0]


def test_the_fitter_fits_the_synthetic_smplx_body(official):
    """The two-stage fitter (body terms) runs on this backend: a posed synthetic SMPL-X body's
    BODY25 joints are fitted back (the pose prior and the made-up geometry keep it from exact)."""
    from appliance.fitting.fitter import TotalFitter
    from appliance.fitting.observations import PersonObservation
    from appliance.geometry import Camera, CameraGroup

    m = official
    cams = CameraGroup([Camera("0", [[500, 0, 320], [0, 500, 240], [0, 0, 1]], np.eye(3), [0, 0, 3.0], 640, 480)])
    fitter = TotalFitter(cams, model=m)
    rest = m.rest(torch.zeros((1, 10)))
    T, _ = _pose(m, rest, {"pelvis": _rot([0, 0, 1], 30) @ _rot([1, 0, 0], 90), "left_knee": _rot([1, 0, 0], 40),
                           "right_shoulder": _rot([0, 0, 1], -30)}, transl=(0.2, 0.1, 1.0))
    pts = m.skin(rest.points(), torch.arange(m.num_points), T)[0].numpy()
    b25 = m.regressors()["body25"].apply(pts)
    obs = PersonObservation(1, np.hstack([b25, np.ones((25, 1))]))
    for frame in range(3):
        (res,) = fitter.fit(frame, [obs])
    err = np.linalg.norm(res.body25 - b25, axis=1)
    assert np.median(err) < 0.015 and err.max() < 0.04, err
    assert res.joints55.shape == (55, 3) and len(res.shape) == 10
    # a client posing this backend with the stream's record gets the fitted joints back
    from appliance.fitting.posing import Poser
    from appliance.fitting.stream import person_record

    record = person_record(res, m.expression_labels)
    joints = Poser(m).joints(record)
    assert np.abs(joints - res.joints55).max() < 0.002


def test_the_fitting_config_selects_the_backend(tmp_path):
    from appliance.fitting.config import FittingConfig

    path = write_synthetic_smplx(tmp_path / "m.npz", num_vertices=330, landmarks=False)
    cfg = FittingConfig.from_table({"body_model": "smplx", "smplx_path": str(path), "smplx_betas": 6})
    m = load_body_model(cfg.body_model_table())
    assert m.name == "smplx" and len(m.phenotype_labels) == 6
    assert load_body_model(FittingConfig().body_model_table()).name == "anny"
    with pytest.raises(ConfigError, match="body_model = 'smpl'"):
        FittingConfig.from_table({"body_model": "smpl"})
