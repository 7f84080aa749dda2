"""The SMPL-X-layout parameters of one person and how they drive a body model's bones.

A fitted person is described by the parameters SMPL-X clients expect (names, shapes and joint
order of SMPL-X; no SMPL-X file or code is used):

====================  =========  ==========================================================
``transl``            (3,)       metres, world frame: the posed position of the root joint
                                 (anny: the ``root`` bone head, the pelvis)
``global_orient``     (3,)       axis-angle (radians) of the root, world frame
``body_pose``         (21, 3)    axis-angle per SMPL-X body joint 1..21 (left_hip ... right_wrist)
``jaw_pose``          (3,)       axis-angle of the jaw (see below for anny)
``leye_pose``,        (3,)       axis-angle of the eyes
``reye_pose``
``left_hand_pose``,   (15, 3)    axis-angle per finger joint, SMPL-X order: index, middle,
``right_hand_pose``              pinky, ring, thumb, each proximal to distal
``expression``        (E,)       the backend's expression coefficients (anny: 52 ARKit-style
                                 blendshape weights, 0 = neutral, 1 = full)
shape                 (S,)       the backend's shape (anny: 6 phenotype values in [0, 1])
====================  =========  ==========================================================

Rotation convention (both backends): each joint's rotation R_j is *local*: the world rotation
of a bone relative to its rest orientation is Q_j = Q_parent(j) R_j (Q_root = R_root), i.e.
R_j acts in axes that are the world axes when every ancestor is in the rest pose -- the
SMPL/SMPL-X convention. For anny the rest pose is anny's own A-pose (arms about 45 degrees
down, see docs/smplx_stream.md), for the SMPL-X backend the SMPL-X T-pose. Axes: world z up,
metres; the person's canonical frame is x = own left, -y = forward, z = up.

How joints map onto anny's 104 bones (:data:`ANNY_JOINT_BONES`): a SMPL-X joint drives one
anny bone with its whole rotation, or two consecutive bones with half the rotation vector
each (``spine1`` = ``spine04`` + ``spine03``; ``neck`` = ``neck01`` + ``neck02``), so that the
joint's total rotation is the SMPL-X one. Every other anny bone stays in its rest
orientation (``spine05``, ``neck03``, the twist bones ``upperleg02``/``lowerleg02``/
``upperarm02``/``lowerarm02``, ``shoulder01``, the metacarpals and toes). anny has no jaw
bone: the mouth opens with the ``jawOpen`` (and ``jawLeft``/``jawRight``/``jawForward``)
expression weights, which pose anny; ``jaw_pose`` is filled from them for SMPL-X clients
(:func:`jaw_pose_from_expression`) and is not used to pose anny. The feet joints of SMPL-X
(``left_foot``/``right_foot``, the toes) are not estimated and stay zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from appliance.skeletons.hand21 import HAND_POSE_BONES
from appliance.skeletons.smplx_layout import JOINT_NAMES as SMPLX_JOINTS

BODY_JOINTS: tuple[str, ...] = SMPLX_JOINTS[1:22]
HAND_JOINTS = {"left": SMPLX_JOINTS[25:40], "right": SMPLX_JOINTS[40:55]}

#: SMPL-X joint -> ((anny bone, share of the rotation vector), ...); () = not driven.
ANNY_JOINT_BONES: dict[str, tuple[tuple[str, float], ...]] = {
    "pelvis": (("root", 1.0),),
    "left_hip": (("upperleg01.L", 1.0),), "right_hip": (("upperleg01.R", 1.0),),
    "spine1": (("spine04", 0.5), ("spine03", 0.5)),
    "left_knee": (("lowerleg01.L", 1.0),), "right_knee": (("lowerleg01.R", 1.0),),
    "spine2": (("spine02", 1.0),),
    "left_ankle": (("foot.L", 1.0),), "right_ankle": (("foot.R", 1.0),),
    "spine3": (("spine01", 1.0),),
    "left_foot": (), "right_foot": (),
    "neck": (("neck01", 0.5), ("neck02", 0.5)),
    "left_collar": (("clavicle.L", 1.0),), "right_collar": (("clavicle.R", 1.0),),
    "head": (("head", 1.0),),
    "left_shoulder": (("upperarm01.L", 1.0),), "right_shoulder": (("upperarm01.R", 1.0),),
    "left_elbow": (("lowerarm01.L", 1.0),), "right_elbow": (("lowerarm01.R", 1.0),),
    "left_wrist": (("wrist.L", 1.0),), "right_wrist": (("wrist.R", 1.0),),
    "jaw": (),
    "left_eye_smplhf": (("eye.L", 1.0),), "right_eye_smplhf": (("eye.R", 1.0),),
}
for _side, _joints in HAND_JOINTS.items():
    for _name, _bone in zip(_joints, HAND_POSE_BONES[_side]):
        ANNY_JOINT_BONES[_name] = ((_bone, 1.0),)

#: Equivalent SMPL-X jaw rotation of anny's jaw expressions: radians per unit weight about
#: the head's x (opening), z (sideways) axes (rest frame), as the simulator's ground truth
#: measures them on anny's default face (appliance.sim.face_motion.jaw_rotvec: ~28 degrees
#: per unit jawOpen, ~3.4 degrees per unit jawLeft). Approximate, for SMPL-X clients.
JAW_OPEN_RAD = np.radians(28.0)
JAW_SIDE_RAD = np.radians(3.4)


@dataclass(frozen=True)
class ParamLayout:
    """Where each SMPL-X-layout parameter sits in one person's flat parameter vector.

    Vector: ``transl`` (3), ``global_orient`` (3), ``body_pose`` (63), ``leye_pose`` (3),
    ``reye_pose`` (3), ``left_hand_pose`` (45), ``right_hand_pose`` (45), ``expression`` (E),
    plus ``jaw_pose`` (3) last when the backend has a jaw bone. Rotation joints are the
    SMPL-X joints in order (pelvis = global_orient), each with its anny (or SMPL-X) bones.
    """

    num_expressions: int
    has_jaw: bool
    #: (name, first index) of every block.
    blocks: tuple[tuple[str, int, int], ...]
    #: per rotation joint: (joint index in SMPL-X order, first parameter index).
    joint_params: tuple[tuple[int, int], ...]

    @property
    def size(self) -> int:
        return self.blocks[-1][1] + self.blocks[-1][2]

    def slice(self, name: str) -> slice:
        for n, start, length in self.blocks:
            if n == name:
                return slice(start, start + length)
        raise KeyError(name)

    def unpack(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Flat (N,) vector -> dict of the named parameters (shaped as in the module doc)."""
        shapes = {"body_pose": (21, 3), "left_hand_pose": (15, 3), "right_hand_pose": (15, 3)}
        return {n: np.asarray(x[s:s + l]).reshape(shapes.get(n, (l,))) for n, s, l in self.blocks}

    def pack(self, params: dict[str, np.ndarray]) -> np.ndarray:
        x = np.zeros(self.size)
        for n, s, l in self.blocks:
            if n in params and params[n] is not None:
                x[s:s + l] = np.asarray(params[n], dtype=np.float64).reshape(-1)[:l]
        return x


def make_layout(num_expressions: int, has_jaw: bool = False) -> ParamLayout:
    blocks = [("transl", 3), ("global_orient", 3), ("body_pose", 63), ("leye_pose", 3), ("reye_pose", 3),
              ("left_hand_pose", 45), ("right_hand_pose", 45), ("expression", num_expressions)]
    if has_jaw:
        blocks.append(("jaw_pose", 3))
    out, start = [], 0
    for n, length in blocks:
        out.append((n, start, length))
        start += length
    starts = {n: s for n, s, _ in out}
    joints = [(0, starts["global_orient"])]
    joints += [(1 + i, starts["body_pose"] + 3 * i) for i in range(21)]
    if has_jaw:
        joints.append((22, starts["jaw_pose"]))
    joints += [(23, starts["leye_pose"]), (24, starts["reye_pose"])]
    joints += [(25 + i, starts["left_hand_pose"] + 3 * i) for i in range(15)]
    joints += [(40 + i, starts["right_hand_pose"] + 3 * i) for i in range(15)]
    return ParamLayout(num_expressions, has_jaw, tuple(out), tuple(joints))


def joint_bones(model) -> dict[str, tuple[tuple[str, float], ...]]:
    """SMPL-X joint -> driven (bone, share) of a backend: the anny table, or the identity
    for a backend whose bones are the 55 SMPL-X joints themselves."""
    if list(model.bone_labels) == list(SMPLX_JOINTS):
        return {n: ((n, 1.0),) for n in SMPLX_JOINTS}
    missing = sorted({b for v in ANNY_JOINT_BONES.values() for b, _ in v} - set(model.bone_labels))
    if missing:
        raise ValueError(f"body model {model.name!r} lacks the bones {missing[:5]} of the SMPL-X mapping")
    return ANNY_JOINT_BONES


@dataclass(frozen=True)
class BoneDrive:
    """Which bones the parameter vector rotates: ``bones[i]`` is driven by the rotation
    vector at ``params[i]:params[i]+3`` times ``share[i]``."""

    bones: np.ndarray
    params: np.ndarray
    share: np.ndarray


def bone_drive(model, layout: ParamLayout) -> BoneDrive:
    table = joint_bones(model)
    index = {n: i for i, n in enumerate(model.bone_labels)}
    bones, params, share = [], [], []
    for j, p in layout.joint_params:
        for bone, s in table[SMPLX_JOINTS[j]]:
            bones.append(index[bone])
            params.append(p)
            share.append(s)
    return BoneDrive(np.array(bones), np.array(params), np.array(share, dtype=np.float64))


def jaw_pose_from_expression(expression: np.ndarray, labels: Sequence[str]) -> np.ndarray:
    """(..., 3) equivalent SMPL-X jaw axis-angle of anny jaw expression weights (see module doc)."""
    e = np.asarray(expression, dtype=np.float64)
    idx = {n: i for i, n in enumerate(labels)}
    out = np.zeros(e.shape[:-1] + (3,))
    if "jawOpen" in idx:
        out[..., 0] = JAW_OPEN_RAD * e[..., idx["jawOpen"]]
    if "jawLeft" in idx and "jawRight" in idx:
        out[..., 2] = JAW_SIDE_RAD * (e[..., idx["jawLeft"]] - e[..., idx["jawRight"]])
    return out
