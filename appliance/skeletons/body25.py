"""OpenPose BODY25 joints and PAF (limb) pairs.

"Right" is the person's own right, as in OpenPose and Shelf. The PAF pair order is
the one of the 4D Association detection files (see ../shared/datasets/shelf/README.md).
"""

from __future__ import annotations

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
    "mid_hip", "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle",
    "r_eye", "l_eye", "r_ear", "l_ear",
    "l_bigtoe", "l_smalltoe", "l_heel", "r_bigtoe", "r_smalltoe", "r_heel",
)
NUM_JOINTS = len(JOINT_NAMES)  # 25
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}

#: PAF pairs (joint a, joint b) in detection-file order; rows of a PAF matrix are
#: candidates of joint a, columns candidates of joint b.
PAF_PAIRS: tuple[tuple[int, int], ...] = (
    (1, 8), (9, 10), (10, 11), (8, 9), (8, 12), (12, 13), (13, 14), (1, 2), (2, 3), (3, 4),
    (2, 17), (1, 5), (5, 6), (6, 7), (5, 18), (1, 0), (0, 15), (0, 16), (15, 17), (16, 18),
    (14, 19), (19, 20), (14, 21), (11, 22), (22, 23), (11, 24),
)
NUM_PAFS = len(PAF_PAIRS)  # 26

#: Tree parent of each joint (-1 for the root, mid_hip), following the PAF tree.
PARENTS: tuple[int, ...] = (
    1, 8, 1, 2, 3, 1, 5, 6, -1, 8, 9, 10, 8, 12, 13, 0, 0, 15, 16, 14, 19, 14, 11, 22, 11,
)

#: Left/right mirror of each joint (for flips).
MIRROR: tuple[int, ...] = tuple(
    JOINT_INDEX[n.replace("r_", "@").replace("l_", "r_").replace("@", "l_")] for n in JOINT_NAMES
)


def paf_pairs_array() -> np.ndarray:
    """PAF pairs as an int array of shape (26, 2)."""
    return np.asarray(PAF_PAIRS, dtype=np.int64)


#: The four limb chains as (root, middle, end) joints: right arm, left arm (shoulder, elbow,
#: wrist), right leg, left leg (hip, knee, ankle). Each middle/end joint's parent is the
#: previous joint of its chain.
LIMB_CHAINS: tuple[tuple[int, int, int], ...] = ((2, 3, 4), (5, 6, 7), (9, 10, 11), (12, 13, 14))

#: Height (metres) of the template body below: anny's default body (every phenotype 0.5).
TEMPLATE_HEIGHT_M = 1.6262

#: Template bone length (metres) from each limb joint to its parent, on anny's default
#: body (rest pose; BODY25 landmarks of ``smplx_layout.body25_regressor``): upper arm
#: (shoulder-elbow), forearm (elbow-wrist), thigh (hip-knee), shin (knee-ankle); 0 for the
#: joints that end no limb bone. Only the proportions matter: the limb fit of the 4D
#: association scales them per person. Regenerated and checked by tests/test_limb_fit.py.
TEMPLATE_LIMB_LENGTHS: tuple[float, ...] = tuple(
    {3: 0.2525, 4: 0.2271, 6: 0.2525, 7: 0.2271, 10: 0.3917, 11: 0.4023, 13: 0.3917, 14: 0.4023}.get(j, 0.0)
    for j in range(NUM_JOINTS)
)
