"""SMPL-X joint layout (55 joints) and its realisation on the anny body model.

Only joint *names and order* follow SMPL-X (no SMPL-X file or code is used): the body
(22), jaw, eyes, then 15 joints per hand (index, middle, pinky, ring, thumb; 1 = proximal).
"Left" is the person's own left. On anny every joint is the centre of the anny joint
(a bone head), except: ``pelvis`` = anny root head; ``left/right_foot`` = the mean of the
five toe-base heads (ball of the foot); ``jaw`` = 0.6 x ear-centre + 0.4 x chin vertex (a
point inside the head behind the mouth, near where SMPL-X puts it).

Also here: :func:`body25_regressor`, OpenPose BODY25 on anny: limb joints are the same
joint centres (BODY25 ``neck`` = midpoint of the shoulder centres and the anny neck base),
nose/eyes/ears/toes/heels are anny's own surface keypoint regressors (COCO-WholeBody style).
"""

from __future__ import annotations

import functools

import numpy as np

from appliance.skeletons import body25 as B25
from appliance.bodymodels.landmarks import LandmarkRegressor

_FINGERS = ("index", "middle", "pinky", "ring", "thumb")

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "jaw",
    "left_eye_smplhf", "right_eye_smplhf",
) + tuple(f"left_{f}{i}" for f in _FINGERS for i in (1, 2, 3)) + tuple(
    f"right_{f}{i}" for f in _FINGERS for i in (1, 2, 3)
)
NUM_JOINTS = len(JOINT_NAMES)  # 55
JOINT_INDEX = {n: i for i, n in enumerate(JOINT_NAMES)}

#: SMPL-X kinematic tree parent of each joint (-1 for the pelvis).
PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
) + tuple(p for base in (20, 21) for p in (
    base, 25 + 15 * (base - 20), 26 + 15 * (base - 20),
    base, 28 + 15 * (base - 20), 29 + 15 * (base - 20),
    base, 31 + 15 * (base - 20), 32 + 15 * (base - 20),
    base, 34 + 15 * (base - 20), 35 + 15 * (base - 20),
    base, 37 + 15 * (base - 20), 38 + 15 * (base - 20),
))

#: Left/right mirror of each joint.
MIRROR: tuple[int, ...] = tuple(
    JOINT_INDEX[n.replace("left_", "@").replace("right_", "left_").replace("@", "right_")]
    if ("left_" in n or "right_" in n) else i
    for i, n in enumerate(JOINT_NAMES)
)

#: anny finger number of each SMPL-X finger name (anny finger1 = thumb ... finger5 = pinky).
ANNY_FINGER = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}

_BODY_BONES = {
    "pelvis": "root", "left_hip": "upperleg01.L", "right_hip": "upperleg01.R",
    "spine1": "spine04", "left_knee": "lowerleg01.L", "right_knee": "lowerleg01.R",
    "spine2": "spine02", "left_ankle": "foot.L", "right_ankle": "foot.R", "spine3": "spine01",
    "neck": "neck01", "left_collar": "clavicle.L", "right_collar": "clavicle.R", "head": "head",
    "left_shoulder": "upperarm01.L", "right_shoulder": "upperarm01.R",
    "left_elbow": "lowerarm01.L", "right_elbow": "lowerarm01.R",
    "left_wrist": "wrist.L", "right_wrist": "wrist.R",
    "left_eye_smplhf": "eye.L", "right_eye_smplhf": "eye.R",
}


def _head(model, bone: str, w: float = 1.0) -> tuple[int, float]:
    return (model.num_vertices + model.bone_index[bone], w)


def _vertex_terms(weights: np.ndarray, scale: float = 1.0, tol: float = 1e-6) -> list[tuple[int, float]]:
    nz = np.nonzero(np.abs(weights) > tol)[0]
    return [(int(i), float(weights[i]) * scale) for i in nz]


def smplx_bone_for_joint(name: str) -> str | None:
    """The anny bone whose head is SMPL-X joint ``name`` (None for the mixed joints)."""
    if name in _BODY_BONES:
        return _BODY_BONES[name]
    side, _, rest = name.partition("_")
    if side in ("left", "right") and rest[:-1] in ANNY_FINGER:
        return f"finger{ANNY_FINGER[rest[:-1]]}-{rest[-1]}.{'L' if side == 'left' else 'R'}"
    return None


@functools.lru_cache(maxsize=4)
def smplx_regressor(model) -> LandmarkRegressor:
    """The 55 SMPL-X-layout joints as a regressor over anny's points."""
    from appliance.bodymodels.anny_model import coco_keypoint_weights
    from appliance.skeletons.face68 import face68_vertex_ids

    coco = coco_keypoint_weights()
    chin = int(face68_vertex_ids(model)[8])
    terms = []
    for name in JOINT_NAMES:
        bone = smplx_bone_for_joint(name)
        if bone is not None:
            terms.append([_head(model, bone)])
        elif name.endswith("_foot"):
            s = "L" if name.startswith("left") else "R"
            terms.append([_head(model, f"toe{k}-1.{s}", 0.2) for k in range(1, 6)])
        elif name == "jaw":
            t = _vertex_terms(coco["left_ear"], 0.3) + _vertex_terms(coco["right_ear"], 0.3)
            terms.append(t + [(chin, 0.4)])
        else:  # pragma: no cover - all names handled above
            raise AssertionError(name)
    return LandmarkRegressor.from_terms(JOINT_NAMES, terms)


@functools.lru_cache(maxsize=4)
def body25_regressor(model) -> LandmarkRegressor:
    """OpenPose BODY25 (order of :mod:`appliance.skeletons.body25`) over anny's points."""
    from appliance.bodymodels.anny_model import coco_keypoint_weights

    coco = coco_keypoint_weights()
    surface = {
        "nose": "nose", "r_eye": "right_eye", "l_eye": "left_eye", "r_ear": "right_ear",
        "l_ear": "left_ear", "l_bigtoe": "left_big_toe", "l_smalltoe": "left_small_toe",
        "l_heel": "left_heel", "r_bigtoe": "right_big_toe", "r_smalltoe": "right_small_toe",
        "r_heel": "right_heel",
    }
    limbs = {
        "r_shoulder": "upperarm01.R", "r_elbow": "lowerarm01.R", "r_wrist": "wrist.R",
        "l_shoulder": "upperarm01.L", "l_elbow": "lowerarm01.L", "l_wrist": "wrist.L",
        "r_hip": "upperleg01.R", "r_knee": "lowerleg01.R", "r_ankle": "foot.R",
        "l_hip": "upperleg01.L", "l_knee": "lowerleg01.L", "l_ankle": "foot.L",
    }
    terms = []
    for name in B25.JOINT_NAMES:
        if name in surface:
            terms.append(_vertex_terms(coco[surface[name]]))
        elif name in limbs:
            terms.append([_head(model, limbs[name])])
        elif name == "neck":
            terms.append([_head(model, "upperarm01.L", 0.25), _head(model, "upperarm01.R", 0.25),
                          _head(model, "neck01", 0.5)])
        elif name == "mid_hip":
            terms.append([_head(model, "upperleg01.L", 0.5), _head(model, "upperleg01.R", 0.5)])
        else:  # pragma: no cover
            raise AssertionError(name)
    return LandmarkRegressor.from_terms(B25.JOINT_NAMES, terms)
