"""anny body model backend and landmark layouts (SMPL-X 55, BODY25, hand21, face68)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from appliance.bodymodels.anny_model import (
    DEFAULT_PHENOTYPE, landmark_basis, load_anny_model, pose_landmarks, rest_heights,
)
from appliance.skeletons import body25 as B25
from appliance.skeletons import face68, hand21, smplx_layout


@pytest.fixture(scope="module")
def model():
    return load_anny_model()


@pytest.fixture(scope="module")
def rest(model):
    return model.rest(torch.tensor([DEFAULT_PHENOTYPE]))


def test_mesh_and_rig_sizes(model):
    assert model.num_vertices == 13718
    assert tuple(model.faces.shape) == (27420, 3)
    assert int(model.faces.min()) >= 0 and int(model.faces.max()) < model.num_vertices
    assert model.num_bones == 104
    assert len(model.expression_labels) == 52
    assert {"finger2-3.L", "finger1-1.R", "eye.L", "head"} <= set(model.bone_labels)


def test_fk_matches_anny_reference(model, rest):
    import anny.utils.kinematics as K
    import roma

    g = torch.Generator().manual_seed(0)
    b = 3
    rot = roma.rotvec_to_rotmat(0.4 * torch.randn(b, model.num_bones, 3, generator=g))
    trans = torch.randn(b, 3, generator=g)
    rp = rest.bone_poses.expand(b, -1, -1, -1)
    t1, w1 = model.forward_kinematics(rp, rot, trans)
    delta = torch.zeros((b, model.num_bones, 4, 4))
    delta[..., :3, :3] = rot
    delta[..., 3, 3] = 1.0
    delta[:, 0, :3, 3] = trans
    t2, w2 = K.forward_kinematic(model._chain, rp, delta, "local-ref", model.reference_orientations)
    assert torch.allclose(t1, t2, atol=1e-5) and torch.allclose(w1, w2, atol=1e-5)


def test_collapsed_landmarks_equal_full_skinning(model, rest):
    """Landmarks from the bone-collapsed basis equal skinning every vertex, expressions included."""
    from appliance.sim.scenes import _regressors

    reg, _ = _regressors(model)
    g = torch.Generator().manual_seed(1)
    rot = model.rotvec_to_matrix(0.3 * torch.randn(1, model.num_bones, 3, generator=g))
    tr, _ = model.forward_kinematics(rest.bone_poses, rot, torch.zeros(1, 3))
    expr = torch.zeros(1, 52)
    expr[0, model.expression_labels.index("jawOpen")] = 0.8
    expr[0, model.expression_labels.index("mouthSmileLeft")] = 0.6
    basis = landmark_basis(model, rest, reg.indices, reg.weights)
    fast = pose_landmarks(basis, tr, expr)[0, 0].numpy()
    rest_pts = rest.points().clone()
    all_ids = torch.arange(model.num_points)
    rest_pts += model.expression_offsets(expr, all_ids)
    full = model.skin(rest_pts, all_ids, tr)[0].numpy()
    slow = reg.apply(full)
    assert np.abs(fast - slow).max() < 1e-4


def test_cached_rest_equals_fresh_anny(model):
    """The disk-cached rest shapes (used without importing anny) equal anny's own."""
    phen = torch.tensor([[0.2, 0.7, 0.4, 0.6, 0.55, 0.45]])
    cached = model.rest(phen)  # memory/disk cache (filled on first use)
    fresh = model._rest_one(phen)
    assert torch.equal(cached.vertices, fresh.vertices)
    assert torch.equal(cached.bone_poses, fresh.bone_poses)
    rot = model.rotvec_to_matrix(torch.tensor([[0.0, 0.0, np.pi / 2]]))
    assert torch.allclose(rot[0] @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]), atol=1e-6)


def test_height_parameter_calibration(model):
    from appliance.sim.people import phenotype_for_height

    for target in (1.52, 1.70, 1.93):
        phen = phenotype_for_height(model, 0.3, 0.7, 0.5, 0.5, 0.5, target)
        got = float(rest_heights(model, torch.tensor(phen[None]))[0])
        assert abs(got - target) < 0.005


def test_face68_landmarks_in_their_regions(model, rest):
    """Canonical frame: x = person's left, -y forward, z up."""
    ids = face68.face68_vertex_ids(model)
    assert len(set(ids.tolist())) == 68
    v = rest.vertices[0].numpy()
    lm = v[ids]
    heads = rest.bone_heads[0].numpy()
    eye_l, eye_r = heads[model.bone_index["eye.L"]], heads[model.bone_index["eye.R"]]
    head = heads[model.bone_index["head"]]
    assert (lm[:, 1] < head[1] - 0.01).all(), "all landmarks in front of the head joint"
    assert (lm[17:68, 1] < head[1] - 0.06).all(), "inner face well in front"
    assert (np.linalg.norm(lm[36:42] - eye_r, axis=1) < 0.035).all()
    assert (np.linalg.norm(lm[42:48] - eye_l, axis=1) < 0.035).all()
    assert eye_r[0] < 0 < eye_l[0]
    assert lm[0, 0] < -0.05 and lm[16, 0] > 0.05, "jaw contour starts on the person's right"
    assert lm[30, 1] == lm[27:36, 1].min(), "nose tip is the most anterior nose point"
    assert lm[8, 2] < lm[57, 2] < lm[51, 2] < lm[33, 2] < lm[27, 2]
    assert lm[17:22, 0].max() < 0 < lm[22:27, 0].min()
    assert (lm[17:27, 2] > lm[36:48, 2].max()).all(), "brows above the eyes"
    assert lm[48, 0] < lm[54, 0]


def test_hand21_layout(model, rest):
    pts = rest.points()[0].numpy()
    for side, other in (("L", "R"), ("R", "L")):
        hj = hand21.hand21_regressor(model, side).apply(pts)
        wrist = rest.bone_heads[0, model.bone_index[f"wrist.{side}"]].numpy()
        wrist_other = rest.bone_heads[0, model.bone_index[f"wrist.{other}"]].numpy()
        assert np.allclose(hj[0], wrist)
        d = np.linalg.norm(hj - wrist, axis=1)
        assert d.max() < 0.22 and (np.linalg.norm(hj - wrist_other, axis=1) > 0.5).all()
        for chain in ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20)):
            assert np.all(np.diff(d[list(chain)]) > 0), "joints move away from the wrist along a finger"


def test_smplx_and_body25_sides(model, rest):
    pts = rest.points()[0].numpy()
    sj = smplx_layout.smplx_regressor(model).apply(pts)
    bj = smplx_layout.body25_regressor(model).apply(pts)
    assert sj.shape == (55, 3) and bj.shape == (25, 3)
    J = smplx_layout.JOINT_INDEX
    for n in ("hip", "knee", "ankle", "shoulder", "elbow", "wrist", "collar", "foot"):
        assert sj[J[f"left_{n}"], 0] > 0 > sj[J[f"right_{n}"], 0], n
    for n in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle", "eye", "ear"):
        assert bj[B25.JOINT_INDEX[f"l_{n}"], 0] > 0 > bj[B25.JOINT_INDEX[f"r_{n}"], 0], n
    assert len(smplx_layout.PARENTS) == 55 and smplx_layout.PARENTS[0] == -1
    assert all(p < i for i, p in enumerate(smplx_layout.PARENTS))
    # the tree's bones have sane lengths (no joint mapped far from its parent)
    for i, p in enumerate(smplx_layout.PARENTS[1:], start=1):
        assert np.linalg.norm(sj[i] - sj[p]) < 0.5


def test_one_off_rests_are_not_kept_and_the_memory_cache_is_bounded(model, monkeypatch):
    import appliance.bodymodels.anny_model as am

    monkeypatch.setattr(am, "REST_CACHE_SIZE", 4)
    model._rest_cache.clear()
    written = []
    monkeypatch.setattr(am, "_atomic_save", lambda obj, path: written.append(path))
    rng = np.random.default_rng(7)
    one_off = torch.tensor(rng.uniform(0.2, 0.8, (1, 6)), dtype=torch.float32)
    a = model.rest(one_off, keep=False)
    assert len(model._rest_cache) == 0 and written == []      # an estimator step: neither kept nor saved
    b = model.rest(one_off)                                    # the same, kept: equal values
    assert torch.equal(a.vertices, b.vertices) and len(model._rest_cache) == 1 and len(written) == 1
    for row in rng.uniform(0.2, 0.8, (6, 6)):
        model.rest(torch.tensor(row[None], dtype=torch.float32))
    assert len(model._rest_cache) == 4                         # least recently used dropped
