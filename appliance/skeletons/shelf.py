"""The Shelf ground-truth joint order (15 joints, the 4D Association authors' layout).

Conversion from BODY25 follows ../shared/datasets/shelf/README.md ("PCP protocol of the
4DA authors"): the 12 limb joints map directly, the pelvis is the hip midpoint, the
bottom of the head is halfway between the shoulder centre and the ear centre, and the
top of the head is bottom + 0.125 m along the facing direction + 0.145 m along world +z.
"""

from __future__ import annotations

import numpy as np

from appliance.skeletons import body25 as B

JOINT_NAMES: tuple[str, ...] = (
    "r_ankle", "r_knee", "r_hip", "l_hip", "l_knee", "l_ankle",
    "r_wrist", "r_elbow", "r_shoulder", "l_shoulder", "l_elbow", "l_wrist",
    "head_bottom", "head_top", "pelvis",
)
NUM_JOINTS = 15

#: BODY25 joint for each of Shelf joints 0-11.
LIMB_FROM_BODY25: tuple[int, ...] = tuple(
    B.JOINT_INDEX[n] for n in JOINT_NAMES[:12]
)

#: The 10 PCP parts as (joint a, joint b) in Shelf order.
PCP_PARTS: tuple[tuple[int, int], ...] = (
    (8, 7), (7, 6),      # right upper arm, right lower arm
    (9, 10), (10, 11),   # left upper arm, left lower arm
    (2, 1), (1, 0),      # right upper leg, right lower leg
    (3, 4), (4, 5),      # left upper leg, left lower leg
    (12, 13),            # head
    (12, 14),            # torso
)
PCP_PART_NAMES: tuple[str, ...] = (
    "r_upper_arm", "r_lower_arm", "l_upper_arm", "l_lower_arm",
    "r_upper_leg", "r_lower_leg", "l_upper_leg", "l_lower_leg", "head", "torso",
)


def from_body25(joints: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Convert BODY25 3D joints (25, >=3) in metres to the Shelf 15-joint layout (15, 3).

    Missing joints may be NaN; NaN propagates to the joints that depend on them.
    ``up`` is the world up axis (Shelf: +z).
    """
    j = np.asarray(joints, dtype=np.float64)[:, :3]
    out = np.full((NUM_JOINTS, 3), np.nan)
    out[:12] = j[list(LIMB_FROM_BODY25)]
    pelvis = 0.5 * (j[B.JOINT_INDEX["r_hip"]] + j[B.JOINT_INDEX["l_hip"]])
    if np.isnan(pelvis).any():
        pelvis = j[B.JOINT_INDEX["mid_hip"]]
    out[14] = pelvis
    shoulder_c = 0.5 * (j[B.JOINT_INDEX["r_shoulder"]] + j[B.JOINT_INDEX["l_shoulder"]])
    ear_c = 0.5 * (j[B.JOINT_INDEX["r_ear"]] + j[B.JOINT_INDEX["l_ear"]])
    out[12] = 0.5 * (shoulder_c + ear_c)
    neck = j[B.JOINT_INDEX["neck"]]
    face = np.cross(neck - pelvis, j[B.JOINT_INDEX["r_shoulder"]] - j[B.JOINT_INDEX["l_shoulder"]])
    norm = np.linalg.norm(face)
    face = face / norm if norm > 1e-9 else np.full(3, np.nan)
    out[13] = out[12] + 0.125 * face + 0.145 * np.asarray(up, dtype=np.float64)
    return out
