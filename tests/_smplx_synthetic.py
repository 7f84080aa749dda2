"""A synthetic SMPL-X model file: the keys and shapes of the official ``SMPLX_NEUTRAL.npz``
with made-up numbers (no licensed data), so the real loading path runs in tests.

Each of the 55 joints owns a small cluster of vertices around a made-up T-pose joint position
(metres, y up, z forward, x the person's left); the joint regressor averages the cluster, the
skinning weights give each vertex to its joint (some split with the parent), the shape and
expression directions are smooth random fields.
"""

from __future__ import annotations

import numpy as np

from appliance.skeletons.smplx_layout import JOINT_NAMES, PARENTS

_BODY = {  # rough T-pose joint positions, metres
    "pelvis": (0, 0, 0), "left_hip": (0.09, -0.08, 0), "right_hip": (-0.09, -0.08, 0),
    "spine1": (0, 0.1, 0), "left_knee": (0.1, -0.48, 0), "right_knee": (-0.1, -0.48, 0),
    "spine2": (0, 0.24, 0), "left_ankle": (0.1, -0.88, -0.02), "right_ankle": (-0.1, -0.88, -0.02),
    "spine3": (0, 0.3, 0), "left_foot": (0.11, -0.94, 0.1), "right_foot": (-0.11, -0.94, 0.1),
    "neck": (0, 0.5, -0.01), "left_collar": (0.07, 0.42, 0), "right_collar": (-0.07, 0.42, 0),
    "head": (0, 0.6, 0.01), "left_shoulder": (0.18, 0.45, 0), "right_shoulder": (-0.18, 0.45, 0),
    "left_elbow": (0.45, 0.45, 0), "right_elbow": (-0.45, 0.45, 0), "left_wrist": (0.7, 0.45, 0),
    "right_wrist": (-0.7, 0.45, 0), "jaw": (0, 0.58, 0.03), "left_eye_smplhf": (0.03, 0.66, 0.08),
    "right_eye_smplhf": (-0.03, 0.66, 0.08),
}
_FINGER_Y = {"index": 0.02, "middle": 0.0, "pinky": -0.04, "ring": -0.02, "thumb": 0.0}


def joint_positions() -> np.ndarray:
    """(55, 3) made-up rest joint positions (T-pose)."""
    out = np.zeros((55, 3))
    for i, name in enumerate(JOINT_NAMES):
        if name in _BODY:
            out[i] = _BODY[name]
            continue
        side, rest = name.split("_")
        finger, k = rest[:-1], int(rest[-1])
        s = 1.0 if side == "left" else -1.0
        if finger == "thumb":
            out[i] = (s * (0.72 + 0.025 * k), 0.43, 0.03 + 0.01 * k)
        else:
            out[i] = (s * (0.78 + 0.03 * (k - 1)), 0.45 + 0.005, _FINGER_Y[finger])
    return out


def synthetic_smplx(num_vertices: int = 10475, shape_components: int = 20, posedirs: bool = False,
                    landmarks: bool = True, seed: int = 0) -> dict:
    """The arrays of a synthetic SMPL-X file (see module docstring)."""
    rng = np.random.default_rng(seed)
    J = 55
    joints = joint_positions()
    owner = np.arange(num_vertices) % J
    v = joints[owner] + rng.normal(0, 0.015, (num_vertices, 3))
    J_reg = np.zeros((J, num_vertices))
    for j in range(J):
        mine = np.flatnonzero(owner == j)
        J_reg[j, mine] = 1.0 / len(mine)
    # the regressor averages each cluster: shift the clusters so the joints land exactly
    for j in range(J):
        mine = owner == j
        v[mine] += joints[j] - v[mine].mean(0)
    weights = np.zeros((num_vertices, J))
    weights[np.arange(num_vertices), owner] = 1.0
    split = rng.random(num_vertices) < 0.3  # some vertices share with the parent joint
    par = np.array([max(p, 0) for p in PARENTS])[owner]
    weights[split, owner[split]] = 0.7
    weights[split, par[split]] += 0.3
    faces = []
    for j in range(J):
        mine = np.flatnonzero(owner == j)
        for a in range(len(mine) - 2):
            faces.append((mine[a], mine[a + 1], mine[a + 2]))
    faces = np.array(faces, dtype=np.int32)
    basis = rng.normal(0, 1.0, (4, 3, shape_components))
    shapedirs = 0.01 * np.einsum("vk,kdc->vdc", np.stack([np.ones(num_vertices), v[:, 0], v[:, 1], v[:, 2]], 1), basis)
    kintree = np.array([[np.uint32(2 ** 32 - 1) if p < 0 else p for p in PARENTS], np.arange(J)], dtype=np.uint32)
    data = {
        "v_template": v.astype(np.float64), "f": faces, "shapedirs": shapedirs,
        "J_regressor": J_reg, "weights": weights, "kintree_table": kintree,
        "hands_componentsl": rng.normal(0, 1, (45, 45)), "hands_meanl": np.zeros(45),
    }
    if posedirs:
        data["posedirs"] = 0.001 * rng.normal(0, 1, (num_vertices, 3, 9 * (J - 1)))
    if landmarks:
        F = len(faces)
        data["lmk_faces_idx"] = rng.integers(0, F, 51).astype(np.uint32)
        bary = rng.random((51, 3))
        data["lmk_bary_coords"] = bary / bary.sum(1, keepdims=True)
        data["dynamic_lmk_faces_idx"] = rng.integers(0, F, (79, 17)).astype(np.uint32)
        dbary = rng.random((79, 17, 3))
        data["dynamic_lmk_bary_coords"] = dbary / dbary.sum(-1, keepdims=True)
    return data


def write_synthetic_smplx(path, **kw):
    np.savez(path, **synthetic_smplx(**kw))
    return path
