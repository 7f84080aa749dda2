"""SMPL-X-layout poses -> VMC (Virtual Motion Capture protocol) bone poses for Unity avatars.

Arrays in, arrays out; :class:`VmcSender` packs them into one OSC 1.0 bundle per frame
(:func:`vmc_messages`, encoded here: python-osc's builder costs ~10 ms a frame) and sends it
over UDP (python-osc's client). What a VMC receiver (VSeeFace, Warudo, EVMC4U, VMC4B) gets:

- ``/VMC/Ext/Root/Pos name px py pz qx qy qz qw``: the avatar root (origin, identity by
  default: the person's place is on the Hips bone).
- ``/VMC/Ext/Bone/Pos name px py pz qx qy qz qw`` per bone, Unity ``HumanBodyBones`` names
  (:data:`UNITY_BONES`, fingers included): position = the bone's offset from its parent in a
  T-pose humanoid made from the person's fitted shape (metres), rotation = the bone's *local*
  rotation relative to that T-pose (a T-pose avatar with identity bone rotations, the VRM
  "normalized" convention). Hips: position = the pelvis in the world, rotation = the root's
  world rotation.
- ``/VMC/Ext/Blend/Val name value`` per expression weight (ARKit perfect-sync names) and one
  ``/VMC/Ext/Blend/Apply``; ``/VMC/Ext/OK 1`` (avatar loaded) and ``/VMC/Ext/T seconds``.

Coordinates: Unity is left-handed, y up, z forward, x the avatar's right. The appliance's
world and canonical person frames are right-handed, z up, x the person's left, -y forward
(docs/smplx_stream.md). A vector maps as ``v_unity = M v`` with :data:`APPLIANCE_TO_UNITY`
(x -> -x, z -> y, -y -> z; det -1, the handedness flip); a rotation as ``M R M^T``.

Rest poses: the stream's rotations are relative to anny's A-pose (arms about 47 degrees down),
Unity's to a T-pose. Each arm (shoulder and everything below it) of the T-pose skeleton is the
A-pose arm turned up about the shoulder by ``A_s``, the rotation taking the T-pose arm direction
(+-x, horizontal) to the rest upper-arm direction. With ``A_j`` = ``A_s`` on the arm chain and
identity elsewhere, the Unity local rotation of joint j (parent p) is ``L_j = A_p^T R_j A_j``:
then the T-pose FK world rotation is ``Q_j A_j`` and every joint lands where the A-pose FK puts
it (exactly, for a rigid skeleton; the fitted anny joints differ from the rigid chain by a few
millimetres where anny splits a joint over two bones: spine1, neck).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from appliance.skeletons.smplx_layout import JOINT_INDEX, JOINT_NAMES, PARENTS

_UNITY_FINGERS = {"index": "Index", "middle": "Middle", "pinky": "Little", "ring": "Ring", "thumb": "Thumb"}
_UNITY_SEGMENTS = {1: "Proximal", 2: "Intermediate", 3: "Distal"}
_UNITY_BODY = {
    "pelvis": "Hips", "left_hip": "LeftUpperLeg", "right_hip": "RightUpperLeg", "spine1": "Spine",
    "left_knee": "LeftLowerLeg", "right_knee": "RightLowerLeg", "spine2": "Chest",
    "left_ankle": "LeftFoot", "right_ankle": "RightFoot", "spine3": "UpperChest",
    "left_foot": "LeftToes", "right_foot": "RightToes", "neck": "Neck",
    "left_collar": "LeftShoulder", "right_collar": "RightShoulder", "head": "Head",
    "left_shoulder": "LeftUpperArm", "right_shoulder": "RightUpperArm",
    "left_elbow": "LeftLowerArm", "right_elbow": "RightLowerArm",
    "left_wrist": "LeftHand", "right_wrist": "RightHand", "jaw": "Jaw",
    "left_eye_smplhf": "LeftEye", "right_eye_smplhf": "RightEye",
}


def _unity_name(joint: str) -> str:
    if joint in _UNITY_BODY:
        return _UNITY_BODY[joint]
    side, rest = joint.split("_")
    return f"{side.capitalize()}{_UNITY_FINGERS[rest[:-1]]}{_UNITY_SEGMENTS[int(rest[-1])]}"


#: Unity HumanBodyBones name of each of the 55 SMPL-X-layout joints (same order)
UNITY_BONES: tuple[str, ...] = tuple(_unity_name(n) for n in JOINT_NAMES)

#: appliance (right-handed, z up, x = person's left, -y forward) -> Unity (left-handed, y up,
#: x = avatar's right, z forward): v_unity = M @ v
APPLIANCE_TO_UNITY = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

_ARM_ROOTS = {"left_shoulder": np.array([1.0, 0.0, 0.0]), "right_shoulder": np.array([-1.0, 0.0, 0.0])}


def _descendants(root: int) -> list[int]:
    out = [root]
    for j in range(len(PARENTS)):
        if PARENTS[j] in out and j not in out:
            out.append(j)
    return out


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


@dataclass(frozen=True)
class TPoseSkeleton:
    """A T-pose humanoid made from one person's rest (A-pose) joints (appliance axes, metres).

    ``joints`` (55, 3) T-pose joint positions relative to the pelvis; ``rest_offset`` (55, 3, 3)
    ``A_j`` (A-pose rest orientation of each bone relative to the T-pose, identity off the arms).
    """

    joints: np.ndarray
    rest_offset: np.ndarray

    @classmethod
    def from_rest_joints(cls, rest_joints: np.ndarray) -> "TPoseSkeleton":
        J = np.asarray(rest_joints, dtype=np.float64)
        J = J - J[0]
        A = np.tile(np.eye(3), (len(J), 1, 1))
        T = J.copy()
        for name, t_dir in _ARM_ROOTS.items():
            s = JOINT_INDEX[name]
            elbow = JOINT_INDEX[name.replace("shoulder", "elbow")]
            A_s = _align(t_dir, J[elbow] - J[s])
            for j in _descendants(s):
                A[j] = A_s
                T[j] = J[s] + A_s.T @ (J[j] - J[s])
        return cls(T, A)

    def offsets(self) -> np.ndarray:
        """(55, 3) each joint's offset from its parent (pelvis: zero), appliance axes."""
        parents = np.array(PARENTS)
        off = self.joints - self.joints[np.maximum(parents, 0)]
        off[0] = 0.0
        return off


def local_rotations(rotvecs: np.ndarray) -> np.ndarray:
    """(55, 3) axis-angle (SMPL-X layout, pelvis first) -> (55, 3, 3) rotation matrices."""
    from appliance.fitting.kinematics import rotvec_to_matrix

    return rotvec_to_matrix(np.asarray(rotvecs, dtype=np.float64).reshape(-1, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions (x, y, z, w), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    # each component's magnitude from the diagonal, signs from the off-diagonal differences
    q = 0.5 * np.sqrt(np.maximum(0.0, np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                                                 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], axis=1)))
    q[:, 0] = np.copysign(q[:, 0], R[:, 2, 1] - R[:, 1, 2])
    q[:, 1] = np.copysign(q[:, 1], R[:, 0, 2] - R[:, 2, 0])
    q[:, 2] = np.copysign(q[:, 2], R[:, 1, 0] - R[:, 0, 1])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    near_half_turn = q[:, 3] < 0.1  # the difference signs are unreliable there
    if near_half_turn.any():
        exact = Rotation.from_matrix(R[near_half_turn]).as_quat()
        q[near_half_turn] = exact * np.where(exact[:, 3:] < 0, -1.0, 1.0)
    return q


def person_rotvecs(person: dict) -> np.ndarray:
    """(55, 3) axis-angle of one ``smplx`` stream person in SMPL-X joint order."""
    return np.concatenate([
        np.asarray(person["global_orient"], np.float64)[None],
        np.asarray(person["body_pose"], np.float64).reshape(21, 3),
        np.asarray(person["jaw_pose"], np.float64)[None],
        np.asarray(person["leye_pose"], np.float64)[None],
        np.asarray(person["reye_pose"], np.float64)[None],
        np.asarray(person["left_hand_pose"], np.float64).reshape(15, 3),
        np.asarray(person["right_hand_pose"], np.float64).reshape(15, 3),
    ])


@dataclass
class VmcPose:
    """One frame for a VMC receiver, Unity axes: ``bone_pos`` (55, 3) metres and ``bone_rot``
    (55, 4) quaternions (x, y, z, w), both local to the parent bone (Hips: world), in
    :data:`UNITY_BONES` order; ``root_pos`` (3,), ``root_rot`` (4,)."""

    bone_pos: np.ndarray
    bone_rot: np.ndarray
    root_pos: np.ndarray
    root_rot: np.ndarray


def to_vmc(rotvecs: np.ndarray, transl: np.ndarray, skeleton: TPoseSkeleton,
           root_pos: np.ndarray | None = None) -> VmcPose:
    """SMPL-X-layout local rotations (55, 3 axis-angle, relative to the A-pose rest) and the
    pelvis position (3,) metres, world -> Unity bone local poses relative to ``skeleton``'s T-pose."""
    R = local_rotations(rotvecs)
    A = skeleton.rest_offset
    parents = np.array(PARENTS)
    Ap = A[np.maximum(parents, 0)]
    Ap[0] = np.eye(3)
    L = np.swapaxes(Ap, 1, 2) @ R @ A
    M = APPLIANCE_TO_UNITY
    Lu = M @ L @ M.T
    pos = skeleton.offsets() @ M.T
    pos[0] = M @ np.asarray(transl, dtype=np.float64)
    return VmcPose(
        bone_pos=pos,
        bone_rot=matrix_to_quat(Lu),
        root_pos=np.zeros(3) if root_pos is None else np.asarray(root_pos, dtype=np.float64),
        root_rot=np.array([0.0, 0.0, 0.0, 1.0]),
    )


def unity_forward_kinematics(pose: VmcPose) -> np.ndarray:
    """(55, 3) world joint positions (Unity axes) of a VMC pose: what a receiver's avatar
    does with it (world = parent world transform applied to the local position and rotation)."""
    root = Rotation.from_quat(pose.root_rot)
    world_rot = [None] * len(PARENTS)
    world_pos = np.zeros((len(PARENTS), 3))
    for j, p in enumerate(PARENTS):
        local = Rotation.from_quat(pose.bone_rot[j])
        if p < 0:
            world_pos[j] = pose.root_pos + root.apply(pose.bone_pos[j])
            world_rot[j] = root * local
        else:
            world_pos[j] = world_pos[p] + world_rot[p].apply(pose.bone_pos[j])
            world_rot[j] = world_rot[p] * local
    return world_pos


def unity_to_appliance(points: np.ndarray) -> np.ndarray:
    """Unity-axes points (..., 3) back to the appliance world axes."""
    return np.asarray(points) @ APPLIANCE_TO_UNITY


def blend_names(labels, capitalize: bool = False) -> list[str]:
    """Blendshape names sent for expression labels: the ARKit names as they are
    (``eyeBlinkLeft``), or with a capital first letter (``EyeBlinkLeft``, as some VRM
    perfect-sync avatars name their clips)."""
    return [n[:1].upper() + n[1:] if capitalize else n for n in labels]


class PersonSelector:
    """Which stream person a one-person bridge follows.

    ``track_id`` >= 0: that track, nobody while it is absent. ``track_id`` < 0: the person
    closest to ``centre`` (x, y metres, world floor plane) is taken and kept while tracked;
    when they leave, the closest remaining person is taken (``switched`` counts the changes).
    ``epoch``: the message's tracking epoch (the smplx stream's ``epoch``); when it changes the
    ids started again, so the followed id no longer means the followed person: the closest
    person is taken anew.
    """

    def __init__(self, track_id: int = -1, centre=(0.0, 0.0)):
        self.track_id = int(track_id)
        self.centre = np.asarray(centre, dtype=np.float64)
        self.current: int | None = None
        self.epoch: int | None = None
        self.switched = 0

    def state(self) -> dict:
        """Whom it follows: ``{"current", "epoch"}`` (JSON-able; :meth:`restore` takes it back)."""
        return {"current": self.current, "epoch": self.epoch}

    def restore(self, state: dict) -> None:
        """Follow the person of a saved :meth:`state` (a restarted bridge keeps its person
        instead of taking the one closest to ``centre``)."""
        cur, epoch = state.get("current"), state.get("epoch")
        self.current = None if cur is None else int(cur)
        self.epoch = None if epoch is None else int(epoch)

    def pick(self, people: list[dict], epoch: int | None = None) -> dict | None:
        if self.track_id >= 0:
            return next((p for p in people if int(p["id"]) == self.track_id), None)
        if epoch is not None:
            if self.epoch is not None and epoch != self.epoch and self.current is not None:
                self.current = None      # the ids started again: pick the person anew
                self.switched += 1
            self.epoch = epoch
        if self.current is not None:
            for p in people:
                if int(p["id"]) == self.current:
                    return p
        if not people:
            if self.current is not None:
                self.current = None
                self.switched += 1
            return None
        best = min(people, key=lambda p: float(np.linalg.norm(np.asarray(p["transl"][:2], np.float64) - self.centre)))
        if self.current is not None:
            self.switched += 1
        self.current = int(best["id"])
        return best


def _osc_string(text: str) -> bytes:
    """An OSC string: UTF-8, NUL-terminated, padded to a multiple of 4 bytes."""
    raw = text.encode("utf-8") + b"\0"
    return raw + b"\0" * (-len(raw) % 4)


def osc_message(address: str, *args) -> bytes:
    """One OSC 1.0 message (int32 ``i``, float32 ``f``, string ``s`` arguments, big-endian)."""
    tags, data = ",", []
    for a in args:
        if isinstance(a, str):
            tags += "s"
            data.append(_osc_string(a))
        elif isinstance(a, (bool, int, np.integer)):
            tags += "i"
            data.append(struct.pack(">i", int(a)))
        else:
            tags += "f"
            data.append(struct.pack(">f", float(a)))
    return _osc_string(address) + _osc_string(tags) + b"".join(data)


def osc_bundle(messages: list[bytes]) -> bytes:
    """An OSC bundle with time tag "immediately" holding ``messages``."""
    return b"#bundle\0" + struct.pack(">Q", 1) + b"".join(struct.pack(">i", len(m)) + m for m in messages)


#: the constant head (address, type tags, bone name) of each bone's /VMC/Ext/Bone/Pos message
_BONE_HEADS = tuple(_osc_string("/VMC/Ext/Bone/Pos") + _osc_string(",sfffffff") + _osc_string(n) for n in UNITY_BONES)
_SEVEN_F = struct.Struct(">7f")


def vmc_messages(pose: VmcPose | None, blend: list[tuple[str, float]], t_s: float) -> list[bytes]:
    """The OSC messages of one VMC frame: OK (1: a person is driven, 0: nobody), T, and with a
    pose Root/Pos, Bone/Pos per bone, Blend/Val per weight and Blend/Apply."""
    out = [osc_message("/VMC/Ext/OK", 1 if pose is not None else 0), osc_message("/VMC/Ext/T", float(t_s))]
    if pose is None:
        return out
    out.append(osc_message("/VMC/Ext/Root/Pos", "root", *map(float, pose.root_pos), *map(float, pose.root_rot)))
    values = np.concatenate([pose.bone_pos, pose.bone_rot], axis=1).tolist()
    out.extend(head + _SEVEN_F.pack(*v) for head, v in zip(_BONE_HEADS, values))
    out.extend(osc_message("/VMC/Ext/Blend/Val", name, float(v)) for name, v in blend)
    out.append(osc_message("/VMC/Ext/Blend/Apply"))
    return out


@dataclass(frozen=True)
class _Datagram:
    """What python-osc's UDPClient.send takes: an object with the packet as ``dgram``."""

    dgram: bytes


class VmcSender:
    """Sends VMC frames over UDP, one OSC bundle per frame (python-osc's UDP client); the
    receiver's address must be loopback unless ``allow_non_loopback``."""

    def __init__(self, host: str = "127.0.0.1", port: int = 39539, allow_non_loopback: bool = False):
        from pythonosc.udp_client import UDPClient

        from appliance.bus.session import is_loopback

        if not is_loopback(host) and not allow_non_loopback:
            raise ValueError(f"VMC receiver {host!r} is not a loopback address (allow_non_loopback to send there)")
        self.client = UDPClient(host, port)

    def bundle(self, pose: VmcPose | None, blend: list[tuple[str, float]], t_s: float) -> bytes:
        return osc_bundle(vmc_messages(pose, blend, t_s))

    def send(self, pose: VmcPose | None, blend: list[tuple[str, float]], t_s: float) -> int:
        """Send one frame; returns its size in bytes."""
        data = self.bundle(pose, blend, t_s)
        self.client.send(_Datagram(data))
        return len(data)


def rest_person(person: dict) -> dict:
    """A copy of a stream person with every rotation, translation and expression at zero."""
    out = {k: (np.zeros_like(v) if isinstance(v, np.ndarray) else v) for k, v in person.items()}
    out["shape"] = np.asarray(person["shape"])
    return out


class PersonToVmc:
    """Stream person -> :class:`VmcPose` with the T-pose skeleton of the person's own shape
    (rest joints from ``poser``, an appliance.fitting.posing.Poser; cached per shape)."""

    def __init__(self, poser, max_shapes: int = 64):
        self.poser = poser
        self.max_shapes = max_shapes
        self._skeletons: dict[bytes, TPoseSkeleton] = {}

    def skeleton(self, person: dict) -> TPoseSkeleton:
        key = np.asarray(person["shape"], np.float32).tobytes()
        sk = self._skeletons.get(key)
        if sk is None:
            if len(self._skeletons) >= self.max_shapes:
                self._skeletons.pop(next(iter(self._skeletons)))
            sk = TPoseSkeleton.from_rest_joints(self.poser.joints(rest_person(person)))
            self._skeletons[key] = sk
        return sk

    def pose(self, person: dict) -> VmcPose:
        return to_vmc(person_rotvecs(person), np.asarray(person["transl"], np.float64), self.skeleton(person))
