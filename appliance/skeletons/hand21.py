"""OpenPose 21-joint hand layout and its realisation on anny.

Order: 0 wrist; thumb 1 CMC, 2 MCP, 3 IP, 4 tip; then index, middle, ring, pinky, each
MCP, PIP, DIP, tip (5-8, 9-12, 13-16, 17-20). On anny: the wrist is the wrist bone head,
the joints are the finger bone heads (anny finger1 = thumb: finger1-1/1-2/1-3 heads are
CMC/MCP/IP; finger2..5-1/-2/-3 heads are MCP/PIP/DIP), and each tip is the mesh vertex of
the distal segment furthest along that segment (on the surface, at the finger tip).

Hand pose parameters (``seq.hand_pose``): for each hand, the local rotation vectors
(radians, anny local-ref axes, see :mod:`appliance.bodymodels.anny_model`) of the 15 finger
bones in SMPL-X finger order (index, middle, pinky, ring, thumb; proximal to distal),
flattened to K = 45 values; :data:`HAND_POSE_BONES` names them.
"""

from __future__ import annotations

import functools

import numpy as np

from appliance.bodymodels.landmarks import LandmarkRegressor

JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)
NUM_JOINTS = 21
#: Parent of each hand joint (OpenPose hand tree).
PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)
#: Bone pairs to draw / PAF-like limbs.
EDGES: tuple[tuple[int, int], ...] = tuple((p, c) for c, p in enumerate(PARENTS) if p >= 0)

_ANNY_FINGER_OF = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}
SMPLX_FINGER_ORDER = ("index", "middle", "pinky", "ring", "thumb")


def hand_pose_bones(side: str) -> tuple[str, ...]:
    """The 15 anny finger bones whose rotations form the hand pose, side 'L' or 'R'."""
    return tuple(f"finger{_ANNY_FINGER_OF[f]}-{i}.{side}" for f in SMPLX_FINGER_ORDER for i in (1, 2, 3))


HAND_POSE_BONES = {"left": hand_pose_bones("L"), "right": hand_pose_bones("R")}
HAND_POSE_DIM = 45


@functools.lru_cache(maxsize=4)
def fingertip_vertex_ids(model) -> dict[str, int]:
    """Name like 'index.L' -> the fingertip vertex (furthest along the distal bone)."""
    import torch

    from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE, dominant_bone

    rest = model.rest(torch.tensor([DEFAULT_PHENOTYPE]))
    v = rest.vertices[0].numpy()
    poses = rest.bone_poses[0].numpy()
    dom = dominant_bone(model)
    out = {}
    for finger, k in _ANNY_FINGER_OF.items():
        for side in "LR":
            b = model.bone_index[f"finger{k}-3.{side}"]
            cand = np.nonzero(dom == b)[0]
            along = (v[cand] - poses[b, :3, 3]) @ poses[b, :3, 1]  # bone y axis
            out[f"{finger}.{side}"] = int(cand[np.argmax(along)])
    return out


@functools.lru_cache(maxsize=4)
def hand21_regressor(model, side: str) -> LandmarkRegressor:
    """The 21 hand joints of one hand (side 'L' = person's left, 'R') over anny's points."""
    if side not in ("L", "R"):
        raise ValueError(f"side must be 'L' or 'R', got {side!r}")
    tips = fingertip_vertex_ids(model)
    nv = model.num_vertices

    def head(bone: str) -> list[tuple[int, float]]:
        return [(nv + model.bone_index[bone], 1.0)]

    terms = [head(f"wrist.{side}")]
    for finger in ("thumb", "index", "middle", "ring", "pinky"):
        k = _ANNY_FINGER_OF[finger]
        for i in (1, 2, 3):
            terms.append(head(f"finger{k}-{i}.{side}"))
        terms.append([(tips[f"{finger}.{side}"], 1.0)])
    return LandmarkRegressor.from_terms(JOINT_NAMES, terms)
