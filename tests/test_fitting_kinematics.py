"""Fitting kinematics: SO(3) helpers, forward kinematics against the body model's own, analytic
Jacobians against finite differences, hand-computed cases, and the parameter layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE, landmark_basis, load_anny_model, pose_landmarks
from appliance.fitting.fitter import BLOCK, landmark_set
from appliance.fitting.kinematics import (
    Kinematics, ShapeBatch, block_jacobians, left_jacobian, matrix_to_rotvec, plan_blocks, rotvec_to_matrix,
)
from appliance.fitting.layout import ANNY_JOINT_BONES, BODY_JOINTS, bone_drive, jaw_pose_from_expression, make_layout
from appliance.skeletons import body25 as B25


@pytest.fixture(scope="module")
def model():
    return load_anny_model()


@pytest.fixture(scope="module")
def kin(model):
    return Kinematics(model, landmark_set(model), make_layout(len(model.expression_labels)))


@pytest.fixture(scope="module")
def rest(model):
    return model.rest(torch.tensor([[0.3, 0.6, 0.5, 0.4, 0.7, 0.5]]))


def _random_params(kin, rng, batch=2):
    x = rng.normal(0, 0.3, (batch, kin.layout.size))
    x[:, 0:3] = [0.4, -0.8, 0.95]
    x[:, kin.layout.slice("expression")] = rng.uniform(0, 0.6, (batch, len(kin.model.expression_labels)))
    return x


def test_rodrigues_and_left_jacobian():
    rng = np.random.default_rng(1)
    v = rng.normal(0, 1, (5, 3))
    R = rotvec_to_matrix(v)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(matrix_to_rotvec(R), v, atol=1e-9)
    # a quarter turn about z takes x to y
    assert np.allclose(rotvec_to_matrix(np.array([0, 0, np.pi / 2])) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # exp(v + d) ~ exp(J_l(v) d) exp(v)
    d = 1e-6 * rng.normal(0, 1, (5, 3))
    lhs = rotvec_to_matrix(v + d)
    rhs = rotvec_to_matrix(np.einsum("nij,nj->ni", left_jacobian(v), d)) @ R
    assert np.abs(lhs - rhs).max() < 1e-10


def test_forward_matches_the_body_model(model, kin, rest):
    rng = np.random.default_rng(0)
    x = _random_params(kin, rng)
    shapes = ShapeBatch.stack([kin.body_shape(rest)] * 2)
    L = kin.points(shapes, x)
    D = np.broadcast_to(np.eye(3), (2, model.num_bones, 3, 3)).copy()
    d = kin.drive
    D[:, d.bones] = rotvec_to_matrix(x[:, d.params[:, None] + np.arange(3)] * d.share[None, :, None])
    tr, _ = model.forward_kinematics(rest.bone_poses.expand(2, -1, -1, -1), torch.tensor(D, dtype=torch.float32),
                                     torch.tensor(x[:, :3], dtype=torch.float32))
    reg = landmark_set(model)
    basis = landmark_basis(model, rest, reg.indices, reg.weights)
    ref = pose_landmarks(basis, tr, torch.tensor(x[:, kin.layout.slice("expression")], dtype=torch.float32))[:, 0]
    assert np.abs(ref.numpy() - L).max() < 1e-5  # metres (float32 reference)


def test_jacobians_match_finite_differences(kin, rest):
    rng = np.random.default_rng(2)
    x = _random_params(kin, rng)
    shapes = ShapeBatch.stack([kin.body_shape(rest)] * 2)
    L, Jac = kin.points_and_jacobian(shapes, x)
    eps = 1e-6
    cols = rng.choice(kin.layout.size, 40, replace=False)
    for i in cols:
        xp, xm = x.copy(), x.copy()
        xp[:, i] += eps
        xm[:, i] -= eps
        num = (kin.points(shapes, xp) - kin.points(shapes, xm)) / (2 * eps)
        assert np.abs(num - Jac[..., i]).max() < 1e-5, f"column {i}"
    # the block Jacobians hold the same numbers without the zeros
    blocks = plan_blocks(kin, [np.r_[BLOCK[n]] for n in ("body25", "left_hand", "right_hand", "face68")])
    L2, Js = block_jacobians(kin, shapes, x, blocks)
    assert np.allclose(L, L2)
    for blk, Jb in zip(blocks, Js):
        assert np.allclose(Jac[:, blk.rows][..., blk.cols], Jb, atol=1e-12)
        rest_cols = np.setdiff1d(np.arange(kin.layout.size), blk.cols)
        assert np.abs(Jac[:, blk.rows][..., rest_cols]).max() == 0.0


def test_hand_computed_elbow_and_translation(model, kin, rest):
    """Bending the left elbow by 90 degrees about its local x axis turns the elbow-to-wrist
    vector a quarter turn about x (the elbow stays, the other arm too); translation moves every
    landmark by the same vector."""
    lay = kin.layout
    shapes = ShapeBatch.stack([kin.body_shape(rest)])
    x0 = np.zeros((1, lay.size))
    before = kin.points(shapes, x0)[0]
    x1 = x0.copy()
    elbow = lay.slice("body_pose").start + 3 * BODY_JOINTS.index("left_elbow")
    x1[0, elbow] = np.pi / 2
    after = kin.points(shapes, x1)[0]
    e, w = B25.JOINT_INDEX["l_elbow"], B25.JOINT_INDEX["l_wrist"]
    assert np.allclose(after[e], before[e], atol=1e-12)
    a, b = before[w] - before[e], after[w] - after[e]
    assert np.isclose(np.linalg.norm(a), np.linalg.norm(b), atol=1e-9)
    # a quarter turn about the rest x axis (anny local-ref = world axes at rest): (x, y, z) -> (x, -z, y)
    assert np.allclose(b, [a[0], -a[2], a[1]], atol=1e-9)
    assert np.allclose(after[B25.JOINT_INDEX["r_wrist"]], before[B25.JOINT_INDEX["r_wrist"]])
    x2 = x0.copy()
    x2[0, 0:3] = [0.1, -0.2, 0.3]
    assert np.allclose(kin.points(shapes, x2)[0] - before, [0.1, -0.2, 0.3], atol=1e-12)


def test_layout_and_split_joints(model):
    lay = make_layout(52)
    assert lay.size == 3 + 3 + 63 + 3 + 3 + 45 + 45 + 52
    x = np.arange(lay.size, dtype=float)
    assert np.array_equal(lay.pack(lay.unpack(x)), x)
    drive = bone_drive(model, lay)
    bones = [model.bone_labels[b] for b in drive.bones]
    assert {"spine04", "spine03", "neck01", "neck02", "finger2-1.L", "eye.R"} <= set(bones)
    shares = dict(zip(bones, drive.share))
    assert shares["spine04"] == shares["spine03"] == 0.5 and shares["head"] == 1.0
    assert ANNY_JOINT_BONES["jaw"] == () and ANNY_JOINT_BONES["left_foot"] == ()
    e = np.zeros(52)
    e[model.expression_labels.index("jawOpen")] = 1.0
    jaw = jaw_pose_from_expression(e, model.expression_labels)
    assert jaw[0] > 0.3 and abs(jaw[1]) == 0 and abs(jaw[2]) == 0


def test_landmark_offsets_move_landmarks_rigidly_with_their_bones(kin, rest):
    """A rest-frame offset of a landmark moves it by (sum_k w_lk G_k R_k^T) offset in every pose,
    other landmarks stay, and the analytic Jacobians still match finite differences."""
    rng = np.random.default_rng(3)
    x = _random_params(kin, rng)
    base = kin.body_shape(rest)
    off = np.zeros((kin.num_landmarks, 3))
    rows = np.r_[BLOCK["body25"]]
    off[rows] = rng.normal(0, 0.03, (25, 3))
    moved = kin.with_offsets(base, off)
    s0, s1 = ShapeBatch.stack([base] * 2), ShapeBatch.stack([moved] * 2)
    posed = kin.forward(s0, x)
    M = kin.landmark_rotations(posed, rows)
    d = kin.points(s1, x) - kin.points(s0, x)
    assert np.allclose(d[:, rows], np.einsum("bkij,kj->bki", M, off[rows]), atol=1e-12)
    assert np.abs(d[:, 25:]).max() == 0.0
    # a blend of rotations never lengthens the offset; a landmark on one bone keeps its length
    n_d, n_o = np.linalg.norm(d[:, rows], axis=-1), np.linalg.norm(off[rows], axis=-1)
    assert (n_d <= n_o * (1 + 1e-6)).all()  # (float32 rest orientations)
    single = kin.blend[:, rows].max(0) > 1 - 1e-9
    assert single.any() and np.allclose(n_d[:, single], n_o[single], rtol=1e-6)
    L, Jac = kin.points_and_jacobian(s1, x)
    eps = 1e-6
    for i in rng.choice(kin.layout.size, 15, replace=False):
        xp, xm = x.copy(), x.copy()
        xp[:, i] += eps
        xm[:, i] -= eps
        num = (kin.points(s1, xp) - kin.points(s1, xm)) / (2 * eps)
        assert np.abs(num - Jac[..., i]).max() < 1e-5, f"column {i}"
