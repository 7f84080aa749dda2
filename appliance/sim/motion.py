"""Human motion for the synthetic studio: controls -> anny bone rotations, within limits.

A motion is described per person and frame by :class:`Controls` (world frame: metres, z up,
yaw = facing direction in radians from +x towards +y): the pelvis path on the floor, the
facing direction, trunk and head angles, a wrist target per arm (relative to the shoulder,
in the chest frame: x = person's left, -y = forward, z = up) or a world-frame contact point,
finger curls per hand, 52 expression weights and the eye-in-head gaze (faces:
:mod:`appliance.sim.face_motion`). :func:`pose_controls` turns them into
anny local-ref bone rotations (see :mod:`appliance.bodymodels.anny_model`): procedural gait
for the legs (phase driven by the pelvis speed, so feet step while the pelvis moves),
analytic two-bone IK for the arms, finger flexion about each finger bone's hinge axis,
feet put on the floor (z = 0) every frame.

Joint limits (:data:`JOINT_LIMITS_DEG`) clamp every anatomical angle before it is turned
into a rotation; ``joint_angles`` in the output records them (degrees) for checking.

Collision avoidance between people is in :func:`plan_walks` (pelvis-to-pelvis clearance
kept >= ``clearance_m`` for people not interacting); contact poses are built so that hands
meet palm to palm at a few centimetres (see :mod:`appliance.sim.scenes`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from appliance.sim.face_motion import EYE_BONES, eye_rotations

# ----------------------------------------------------------------------------- rotations


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation of ``angle`` (radians) about unit ``axis`` (..., 3)."""
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    axis, angle = np.broadcast_arrays(axis, angle[..., None])
    angle = angle[..., 0]
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    c, s = np.cos(angle), np.sin(angle)
    C = 1 - c
    return np.stack([
        np.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s], -1),
        np.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s], -1),
        np.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C], -1),
    ], -2)


def rot_x(a):
    return _axis_angle(np.array([1.0, 0, 0]), a)


def rot_y(a):
    return _axis_angle(np.array([0, 1.0, 0]), a)


def rot_z(a):
    return _axis_angle(np.array([0, 0, 1.0]), a)


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _frame(a: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrix with columns a, n, a x n."""
    return np.stack([a, n, np.cross(a, n)], -1)


def rotmat_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) rotation vectors (radians)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    cos = np.clip((np.trace(flat, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack([flat[:, 2, 1] - flat[:, 1, 2], flat[:, 0, 2] - flat[:, 2, 0],
                     flat[:, 1, 0] - flat[:, 0, 1]], -1)
    sin = np.sin(angle)
    scale = np.where(angle < 1e-6, 0.5, angle / np.maximum(2.0 * sin, 1e-12))
    out = skew * scale[:, None]
    near_pi = angle > np.pi - 1e-3
    if near_pi.any():
        out[near_pi] = Rotation.from_matrix(flat[near_pi]).as_rotvec()
    return out.reshape(R.shape[:-1])


# ----------------------------------------------------------------------------- limits

#: Anatomical joint limits (degrees) applied to the generated angles.
JOINT_LIMITS_DEG: dict[str, tuple[float, float]] = {
    "hip_flex": (-25.0, 110.0), "hip_abd": (-20.0, 40.0), "hip_rot": (-35.0, 35.0),
    "knee_flex": (0.0, 140.0), "ankle_dorsi": (-40.0, 25.0),
    "spine_flex": (-20.0, 40.0), "spine_lat": (-25.0, 25.0), "spine_twist": (-35.0, 35.0),
    "neck_flex": (-40.0, 45.0), "neck_lat": (-30.0, 30.0), "neck_twist": (-60.0, 60.0),
    "elbow_flex": (0.0, 145.0), "forearm_twist": (-80.0, 80.0), "wrist_flex": (-60.0, 60.0),
    "shoulder_elev": (0.0, 165.0),
    "finger_curl": (0.0, 1.0),
}
#: Maximum flexion (degrees) of each finger segment at curl 1 (thumb, other fingers).
FINGER_MAX_FLEX_DEG = {"thumb": (30.0, 35.0, 50.0), "finger": (80.0, 95.0, 65.0)}

#: Names of the columns of ``joint_angles`` (degrees), per side where it says L/R.
ANGLE_NAMES: tuple[str, ...] = (
    "hip_flex_L", "hip_flex_R", "hip_abd_L", "hip_abd_R", "knee_flex_L", "knee_flex_R",
    "ankle_dorsi_L", "ankle_dorsi_R", "spine_flex", "spine_lat", "spine_twist",
    "neck_flex", "neck_lat", "neck_twist", "elbow_flex_L", "elbow_flex_R",
    "forearm_twist_L", "forearm_twist_R", "shoulder_elev_L", "shoulder_elev_R",
    "wrist_flex_L", "wrist_flex_R",
)


def limit_of(angle_name: str) -> tuple[float, float]:
    """Limits (degrees) of an :data:`ANGLE_NAMES` column."""
    base = angle_name[:-2] if angle_name.endswith(("_L", "_R")) else angle_name
    return JOINT_LIMITS_DEG[base]


def _clip(name: str, deg: np.ndarray) -> np.ndarray:
    lo, hi = JOINT_LIMITS_DEG[name]
    return np.clip(deg, lo, hi)


# ----------------------------------------------------------------------------- controls


@dataclass
class Controls:
    """Per-frame controls of one person over T frames (see module docstring)."""

    num_frames: int
    #: (T, 2) pelvis position on the floor, world metres.
    position: np.ndarray
    #: (T,) facing direction (radians, from +x towards +y).
    yaw: np.ndarray
    #: (T, 3) trunk flexion (forward +), lateral bend (to own left +), twist (to own left +), deg.
    spine: np.ndarray = None
    #: (T, 3) neck/head flexion (down +), lateral, twist (look left +), degrees.
    neck: np.ndarray = None
    #: (T, 2, 3) wrist target relative to the shoulder, chest frame (x left, -y fwd, z up), m.
    #: NaN rows mean "hang the arm and swing it with the gait".
    wrist_target: np.ndarray = None
    #: (T, 2, 3) optional world-frame palm-centre target (NaN = unused); overrides wrist_target.
    palm_world: np.ndarray = None
    #: (T, 2, 3) optional desired palm normal, world frame (NaN = keep the natural roll).
    palm_normal: np.ndarray = None
    #: (T, 2, 3) optional desired finger direction (wrist -> knuckles), world (NaN = free).
    palm_dir: np.ndarray = None
    #: (T, 2) wrist flexion, degrees (palm side +).
    wrist_flex: np.ndarray = None
    #: (T, 2, 5) finger curls in [0, 1]: thumb, index, middle, ring, pinky.
    finger_curl: np.ndarray = None
    #: (T, 52) expression weights in [0, 1].
    expression: np.ndarray = None
    #: (T,) bool: frames the person speaks in (syllables: :mod:`appliance.sim.face_motion`).
    talking: np.ndarray = None
    #: (T, 2, 2) eye-in-head gaze, degrees, [left, right eye] x [yaw (own left +), pitch (up +)].
    gaze: np.ndarray = None
    #: (T,) gait amplitude scale (0 = no stepping even if the pelvis moves).
    gait_scale: np.ndarray = None

    def __post_init__(self) -> None:
        t = self.num_frames
        if self.spine is None:
            self.spine = np.zeros((t, 3))
        if self.neck is None:
            self.neck = np.zeros((t, 3))
        if self.wrist_target is None:
            self.wrist_target = np.full((t, 2, 3), np.nan)
        if self.palm_world is None:
            self.palm_world = np.full((t, 2, 3), np.nan)
        if self.palm_normal is None:
            self.palm_normal = np.full((t, 2, 3), np.nan)
        if self.palm_dir is None:
            self.palm_dir = np.full((t, 2, 3), np.nan)
        if self.wrist_flex is None:
            self.wrist_flex = np.zeros((t, 2))
        if self.finger_curl is None:
            self.finger_curl = np.full((t, 2, 5), 0.25)
        if self.expression is None:
            self.expression = np.zeros((t, 52))
        if self.talking is None:
            self.talking = np.zeros(t, dtype=bool)
        if self.gaze is None:
            self.gaze = np.zeros((t, 2, 2))
        if self.gait_scale is None:
            self.gait_scale = np.ones(t)


# ----------------------------------------------------------------------------- gait


def _bump(phase: np.ndarray, centre: float, width: float) -> np.ndarray:
    d = (phase - centre + 0.5) % 1.0 - 0.5
    return np.exp(-0.5 * (d / width) ** 2)


def gait_phase(position: np.ndarray, fps: float, stride_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Gait phase in [0, 1) (left heel strike at 0) and speed (m/s) from the pelvis path."""
    step = np.zeros(len(position))
    step[1:] = np.linalg.norm(np.diff(position, axis=0), axis=1)
    speed = step * fps
    if len(speed) > 1:
        speed[0] = speed[1]
    # smooth the speed a little (a 5-frame box) so starts and stops ease in
    k = np.ones(5) / 5
    speed_s = np.convolve(np.pad(speed, 2, mode="edge"), k, mode="valid")
    phase = np.cumsum(step) / stride_m
    return phase % 1.0, speed_s


def gait_angles(phase: np.ndarray, speed: np.ndarray) -> dict[str, np.ndarray]:
    """Leg and arm-swing angles (degrees) of a walk at ``phase`` with amplitude from speed."""
    amp = np.clip(speed / 1.1, 0.0, 1.2)
    out = {}
    for side, off in (("L", 0.0), ("R", 0.5)):
        p = (phase + off) % 1.0
        out[f"hip_flex_{side}"] = amp * (8.0 + 20.0 * np.cos(2 * np.pi * p))
        out[f"knee_flex_{side}"] = amp * (4.0 + 12.0 * _bump(p, 0.12, 0.08) + 55.0 * _bump(p, 0.72, 0.11))
        out[f"ankle_dorsi_{side}"] = amp * (8.0 * _bump(p, 0.35, 0.12) - 15.0 * _bump(p, 0.6, 0.06)
                                            + 4.0 * _bump(p, 0.85, 0.1))
        # the arm swings with the opposite leg
        q = (phase + off + 0.5) % 1.0
        out[f"arm_swing_{side}"] = amp * 18.0 * np.cos(2 * np.pi * q)
    out["pelvis_yaw"] = amp * 4.0 * np.cos(2 * np.pi * phase)
    return out


# ----------------------------------------------------------------------------- rig facts


@dataclass
class ArmRig:
    """Reference-pose facts of one arm (canonical frame)."""

    upper_len: np.ndarray  # (P,)
    fore_len: np.ndarray  # (P,)
    ref_frame: np.ndarray  # (P, 3, 3) columns u_ref, n_ref, u x n
    ref_elbow: np.ndarray  # (P,) radians
    fore_dir: np.ndarray  # (P, 3)


def arm_rig(model, rest, side: str) -> ArmRig:
    heads = rest.bone_heads.numpy().astype(np.float64)
    s = heads[:, model.bone_index[f"upperarm01.{side}"]]
    e = heads[:, model.bone_index[f"lowerarm01.{side}"]]
    w = heads[:, model.bone_index[f"wrist.{side}"]]
    u = _normalize(e - s)
    f = _normalize(w - e)
    n = _normalize(np.cross(u, f))
    return ArmRig(
        upper_len=np.linalg.norm(e - s, axis=1),
        fore_len=np.linalg.norm(w - e, axis=1),
        ref_frame=_frame(u, n),
        ref_elbow=np.arccos(np.clip((u * f).sum(1), -1, 1)),
        fore_dir=f,
    )


def two_bone_ik(target: np.ndarray, pole: np.ndarray, l1: np.ndarray, l2: np.ndarray):
    """Analytic arm IK: upper-arm direction a, hinge n (a x f) and elbow flexion (radians)
    reaching ``target`` (..., 3) from the shoulder, the elbow bulging towards ``pole``."""
    d = np.linalg.norm(target, axis=-1)
    lo = np.abs(l1 - l2) + 1e-3
    hi = (l1 + l2) * 0.995
    d_c = np.clip(d, lo, hi)
    w_hat = _normalize(target)
    cos_e = np.clip((d_c ** 2 - l1 ** 2 - l2 ** 2) / (2 * l1 * l2), -1, 1)
    elbow = np.arccos(cos_e)
    x = (l1 ** 2 - l2 ** 2 + d_c ** 2) / (2 * d_c)
    r = np.sqrt(np.maximum(l1 ** 2 - x ** 2, 0))
    p = pole - (pole * w_hat).sum(-1, keepdims=True) * w_hat
    p = _normalize(p)
    E = x[..., None] * w_hat + r[..., None] * p
    a = _normalize(E)
    f = _normalize(d_c[..., None] * w_hat - E)
    n = np.cross(a, f)
    fallback = np.cross(a, -p)
    n = np.where(np.linalg.norm(n, axis=-1, keepdims=True) > 1e-4, n, fallback)
    return a, _normalize(n), elbow


def hanging_wrist(rig_l1, rig_l2, swing_deg, elbow_deg, side_sign, abduct_deg=8.0):
    """Wrist position (chest frame, relative to the shoulder) of a hanging, swinging arm."""
    s = np.radians(swing_deg)
    e = np.radians(elbow_deg)
    ab = np.radians(abduct_deg)
    upper = np.stack([side_sign * np.sin(ab) * np.ones_like(s), -np.sin(s) * np.cos(ab),
                      -np.cos(s) * np.cos(ab)], -1)
    fore = np.stack([side_sign * np.sin(ab) * np.ones_like(s), -np.sin(s + e) * np.cos(ab),
                     -np.cos(s + e) * np.cos(ab)], -1)
    return rig_l1[..., None] * upper + rig_l2[..., None] * fore


# ----------------------------------------------------------------------------- walking plans


@dataclass
class WalkPlan:
    """Pelvis path, facing and activity labels for several people (T frames)."""

    position: np.ndarray  # (T, P, 2)
    yaw: np.ndarray  # (T, P)
    activity: list = field(default_factory=list)  # per person: list of (start, end, label, yaw)
    present: np.ndarray | None = None  # (T, P) bool: in the capture volume (None: always)


@dataclass(frozen=True)
class ExitPlan:
    """When people leave the capture volume and come back (:func:`plan_walks` ``exits``).

    Attributes:
        leave: per person, the frames at which they start walking out (ascending); an exit
            that comes before the previous return is skipped.
        away_frames: per person, how long each absence lasts (frames), one per ``leave``.
        door_radius_m: distance from the centre (metres) at which a walker leaves the volume
            (is no longer present) and where a returning walker reappears.
        door_turn_rad: the return door is the exit door turned about the centre by this
            many radians (per exit; the walker goes round outside while away).
    """

    leave: list
    away_frames: list
    door_radius_m: float = 3.6
    door_turn_rad: list | None = None


def plan_walks(rng: np.random.Generator, num_frames: int, fps: float, starts: np.ndarray,
               half_extent: float = 1.6, clearance_m: float = 1.0, pause_s=(1.6, 3.0),
               speed_range=(0.8, 1.25), gestures=("wave", "point", "reach", "count", "fist", "idle"),
               walk_prob: float = 0.6, start_yaw: np.ndarray | None = None,
               exits: ExitPlan | None = None) -> WalkPlan:
    """Walk/pause plans for P people starting at ``starts`` (P, 2) inside a square of
    half-side ``half_extent`` (m). Walkers steer to random waypoints at a random speed and
    turn at a bounded rate; at each waypoint they stop and perform a gesture. A walker whose
    next step would bring it nearer than ``clearance_m`` to anyone waits, and after a
    second of waiting picks a new waypoint, so pelvis distances stay >= ``clearance_m``.

    With ``exits``, a walker walks radially out of the volume at each leave frame, is
    absent (``present`` False, walking round outside to the return door) for its away
    frames once beyond ``door_radius_m`` (longer while someone stands within ``clearance_m``
    of the return door), then walks back in to a random waypoint; absent walkers are
    nobody's obstacle."""
    p_count = len(starts)
    dt = 1.0 / fps
    pos = np.zeros((num_frames, p_count, 2))
    yaw = np.zeros((num_frames, p_count))
    present = np.ones((num_frames, p_count), dtype=bool)
    cur = np.asarray(starts, dtype=np.float64).copy()
    head = rng.uniform(-np.pi, np.pi, p_count)
    if start_yaw is not None:
        head = np.asarray(start_yaw, dtype=np.float64).copy()
    speed = rng.uniform(*speed_range, p_count)
    mode = np.array(["walk" if rng.random() < walk_prob else "pause" for _ in range(p_count)], dtype=object)
    timer = rng.uniform(*pause_s, p_count) * fps
    waypoint = np.array([_waypoint(rng, half_extent) for _ in range(p_count)])
    wait = np.zeros(p_count)
    labels = [[] for _ in range(p_count)]
    seg_start = np.zeros(p_count, dtype=int)
    seg_label = [("walk" if m == "walk" else gestures[rng.integers(len(gestures))]) for m in mode]
    max_turn = np.radians(120.0) * dt
    next_exit = [0] * p_count
    door_to = np.zeros((p_count, 2))
    door_from = np.zeros((p_count, 2))
    away_total = np.zeros(p_count)

    def start_exit(p, t):
        k = next_exit[p]
        next_exit[p] += 1
        if mode[p] == "pause":
            labels[p].append((int(seg_start[p]), t, seg_label[p], float(head[p])))
            seg_start[p] = t
        mode[p] = "exit"
        seg_label[p] = "walk"
        out = cur[p] / max(np.linalg.norm(cur[p]), 1e-6)
        waypoint[p] = out * exits.door_radius_m
        timer[p] = exits.away_frames[p][k]
        turn = exits.door_turn_rad[p][k] if exits.door_turn_rad is not None else 0.0
        c, s_ = np.cos(turn), np.sin(turn)
        door_to[p] = np.array([[c, -s_], [s_, c]]) @ waypoint[p]

    for t in range(num_frames):
        for p in range(p_count):
            if exits is not None and mode[p] in ("walk", "pause") and next_exit[p] < len(exits.leave[p]):
                while next_exit[p] < len(exits.leave[p]) and exits.leave[p][next_exit[p]] < t:
                    next_exit[p] += 1  # skipped: the walker was still away
                if next_exit[p] < len(exits.leave[p]) and exits.leave[p][next_exit[p]] == t:
                    start_exit(p, t)
            if mode[p] == "away":  # outside: round to the return door, then back in
                timer[p] -= 1
                a = 1.0 - max(timer[p], 0.0) / max(away_total[p], 1.0)
                ang0, ang1 = np.arctan2(door_from[p, 1], door_from[p, 0]), np.arctan2(door_to[p, 1], door_to[p, 0])
                dang = (ang1 - ang0 + np.pi) % (2 * np.pi) - np.pi
                ang = ang0 + dang * a
                r0 = float(np.linalg.norm(door_from[p]))
                cur[p] = (r0 + (exits.door_radius_m - r0) * a) * np.array([np.cos(ang), np.sin(ang)])
                head[p] = ang + np.pi / 2 * np.sign(dang if dang != 0 else 1.0)
                present[t, p] = False
                others = cur[np.array([m != "away" for m in mode]) & (np.arange(p_count) != p)]
                if timer[p] <= 0 and len(others) and np.min(np.linalg.norm(others - cur[p], axis=1)) < clearance_m:
                    continue  # somebody stands at the door: come in when they have gone
                if timer[p] <= 0:
                    mode[p] = "walk"
                    head[p] = ang + np.pi  # facing in
                    waypoint[p] = _waypoint(rng, half_extent)
                    speed[p] = rng.uniform(*speed_range)
                continue
            if mode[p] == "pause":
                timer[p] -= 1
                if timer[p] <= 0:
                    labels[p].append((int(seg_start[p]), t, seg_label[p], float(head[p])))
                    seg_start[p] = t
                    mode[p] = "walk"
                    seg_label[p] = "walk"
                    waypoint[p] = _waypoint(rng, half_extent)
                    speed[p] = rng.uniform(*speed_range)
                continue
            to = waypoint[p] - cur[p]
            dist = np.linalg.norm(to)
            if mode[p] == "exit" and dist < 0.15:
                mode[p] = "away"
                door_from[p] = cur[p]
                away_total[p] = timer[p]
                present[t, p] = False
                continue
            if dist < 0.15:
                labels[p].append((int(seg_start[p]), t, "walk", float(head[p])))
                seg_start[p] = t
                mode[p] = "pause"
                timer[p] = rng.uniform(*pause_s) * fps
                seg_label[p] = gestures[rng.integers(len(gestures))]
                head[p] = _face_away(cur[present[max(t - 1, 0)] | (np.arange(p_count) == p)]
                                     if exits is not None else cur, p if exits is None else
                                     int(np.sum(present[max(t - 1, 0)][:p])), head[p])
                continue
            want = np.arctan2(to[1], to[0])
            dh = (want - head[p] + np.pi) % (2 * np.pi) - np.pi
            head[p] += np.clip(dh, -max_turn, max_turn)
            v = speed[p] * (0.35 if abs(dh) > np.radians(60) else 1.0) * min(1.0, dist / 0.4 + 0.3)
            nxt = cur[p] + v * dt * np.array([np.cos(head[p]), np.sin(head[p])])
            here = np.ones(p_count, dtype=bool) if exits is None else present[max(t - 1, 0)].copy()
            here[p] = False
            others = cur[here]
            if len(others) and np.min(np.linalg.norm(others - nxt, axis=1)) < clearance_m:
                now = np.min(np.linalg.norm(others - cur[p], axis=1))
                new = np.min(np.linalg.norm(others - nxt, axis=1))
                if new < now:  # moving closer: wait, then re-plan
                    wait[p] += 1
                    if wait[p] > fps and mode[p] != "exit":
                        waypoint[p] = _waypoint(rng, half_extent)
                        wait[p] = 0
                    continue
            wait[p] = 0
            inside = mode[p] == "walk" and max(abs(cur[p][0]), abs(cur[p][1])) <= half_extent
            cur[p] = np.clip(nxt, -half_extent, half_extent) if inside or exits is None else nxt
        pos[t] = cur
        yaw[t] = head
    for p in range(p_count):
        labels[p].append((int(seg_start[p]), num_frames, seg_label[p], float(head[p])))
    return WalkPlan(pos, yaw, labels, present if exits is not None else None)


def _waypoint(rng, half_extent):
    return rng.uniform(-half_extent * 0.85, half_extent * 0.85, 2)


def _face_away(cur: np.ndarray, p: int, heading: float) -> float:
    """Facing for a gesture: away from the nearest other person (or the current heading)."""
    others = np.delete(cur, p, axis=0)
    if not len(others):
        return heading
    near = others[np.argmin(np.linalg.norm(others - cur[p], axis=1))]
    d = cur[p] - near
    return float(np.arctan2(d[1], d[0]))


# ----------------------------------------------------------------------------- gestures


def gesture_controls(ctrl: Controls, start: int, end: int, label: str, fps: float,
                     rng: np.random.Generator, l_arm: float) -> None:
    """Fill arm targets, finger curls and head angles of one standing gesture segment in
    place. ``l_arm`` is the arm length (m) used to scale the targets."""
    n = end - start
    if n <= 0:
        return
    t = np.arange(n) / fps
    ramp = np.clip(np.minimum(t, (n - 1) / fps - t) / 0.4, 0, 1)  # ease in/out over 0.4 s
    ramp = ramp * ramp * (3 - 2 * ramp)
    side = int(rng.integers(2))  # 0 left, 1 right arm does the gesture
    sgn = 1.0 if side == 0 else -1.0
    sl = slice(start, end)
    hang = np.array([sgn * 0.06, -0.05, -0.95 * l_arm])

    def blend(goal):
        return hang[None] * (1 - ramp[:, None]) + goal * ramp[:, None]

    curls = ctrl.finger_curl[sl, side]
    if label == "wave":
        goal = np.stack([sgn * (0.30 + 0.10 * np.sin(2 * np.pi * 1.6 * t)), -0.18 + 0 * t,
                         0.30 * l_arm / 0.6 + 0 * t], -1)
        ctrl.wrist_target[sl, side] = blend(goal)
        curls[:] = 0.05
        ctrl.expression[sl, 43:45] = 0.6 * ramp[:, None]  # smile
    elif label == "point":
        az = rng.uniform(-0.4, 0.4)
        el = rng.uniform(-0.1, 0.3)
        d = np.array([sgn * np.sin(az) * np.cos(el) + sgn * 0.1, -np.cos(az) * np.cos(el), np.sin(el)])
        goal = np.broadcast_to(0.92 * l_arm * _normalize(d), (n, 3))
        ctrl.wrist_target[sl, side] = blend(goal)
        curls[:] = np.array([0.7, 0.0, 1.0, 1.0, 1.0]) * ramp[:, None] + 0.25 * (1 - ramp[:, None])
        ctrl.neck[sl, 2] = np.degrees(az) * sgn * 0.5 * ramp
    elif label == "reach":
        goal_pt = np.array([sgn * rng.uniform(0.05, 0.25), -rng.uniform(0.45, 0.6) * l_arm / 0.6,
                            rng.uniform(-0.35, 0.1)])
        goal = np.broadcast_to(goal_pt, (n, 3))
        ctrl.wrist_target[sl, side] = blend(goal)
        grab = np.clip((t - 0.8) / 0.4, 0, 1)
        curls[:] = 0.1 + 0.5 * grab[:, None]
        ctrl.spine[sl, 0] = 12.0 * ramp * (goal_pt[2] < -0.2)
        ctrl.neck[sl, 0] = 15.0 * ramp
    elif label in ("count", "fist"):
        goal = np.broadcast_to(np.array([sgn * 0.12, -0.32, -0.12]) * l_arm / 0.6, (n, 3))
        ctrl.wrist_target[sl, side] = blend(goal)
        ctrl.wrist_flex[sl, side] = -20.0 * ramp
        if label == "fist":
            curls[:] = np.array([0.8, 1, 1, 1, 1]) * ramp[:, None] + 0.25 * (1 - ramp[:, None])
        else:
            shown = np.clip((t / max(n / fps, 1e-3) * 6).astype(int), 0, 5)  # 0..5 fingers up
            for k in range(n):
                c = np.array([0.8, 1.0, 1.0, 1.0, 1.0])
                order = [1, 2, 3, 4, 0]  # index, middle, ring, pinky, thumb
                for j in order[: shown[k]]:
                    c[j] = 0.0
                curls[k] = c * ramp[k] + 0.25 * (1 - ramp[k])
        ctrl.neck[sl, 0] = 20.0 * ramp
    else:  # idle: weight shift and a look around
        ctrl.neck[sl, 2] = 25.0 * np.sin(2 * np.pi * 0.25 * t) * ramp
        ctrl.spine[sl, 1] = 3.0 * np.sin(2 * np.pi * 0.2 * t) * ramp


# ----------------------------------------------------------------------------- posing


@dataclass
class PosedMotion:
    """Output of :func:`pose_controls` for P people and T frames (float32 unless noted)."""

    rotations: torch.Tensor  # (T*P, J, 3, 3) local-ref rotations
    root_translation: torch.Tensor  # (T*P, 3) world
    transforms: torch.Tensor  # (T*P, J, 4, 4) bone transforms rest -> world
    bone_poses: torch.Tensor  # (T*P, J, 4, 4)
    joint_angles: np.ndarray  # (T, P, len(ANGLE_NAMES)) degrees
    finger_curl: np.ndarray  # (T, P, 2, 5)


def _finger_bones(side: str):
    out = []
    for k in range(1, 6):
        for i in (1, 2, 3):
            out.append((k, i, f"finger{k}-{i}.{side}"))
    return out


def pose_controls(model, rest, controls: list[Controls], fps: float, sole_ids: np.ndarray) -> PosedMotion:
    """Turn per-person controls into posed bones for all frames at once (see module doc).

    ``rest``: RestBody of the P people; ``sole_ids``: vertex ids of sole points used to put
    the lower foot on the floor every frame.
    """
    P = len(controls)
    T = controls[0].num_frames
    J = model.num_bones
    bi = model.bone_index
    U = model.reference_orientations.numpy().astype(np.float64)
    heads = rest.bone_heads.numpy().astype(np.float64)  # (P, J, 3)
    R = np.broadcast_to(np.eye(3), (T, P, J, 3, 3)).copy()
    angles = np.zeros((T, P, len(ANGLE_NAMES)))
    A = {n: i for i, n in enumerate(ANGLE_NAMES)}
    curls_all = np.zeros((T, P, 2, 5))
    root_t = np.zeros((T, P, 3))
    leg_len = heads[:, bi["upperleg01.L"], 2] - heads[:, bi["foot.L"], 2]

    for p, c in enumerate(controls):
        stride = 1.6 * leg_len[p]
        phase, speed = gait_phase(c.position, fps, stride)
        g = gait_angles(phase, speed * c.gait_scale)
        yaw = c.yaw + np.radians(g["pelvis_yaw"])
        root_rot = rot_z(yaw + np.pi / 2)
        R[:, p, 0] = root_rot
        root_t[:, p, :2] = c.position
        root_t[:, p, 2] = heads[p, 0, 2] - heads[p, bi["foot.L"], 2] + 0.08  # refined below
        for side, sgn in (("L", 1.0), ("R", -1.0)):
            hf = _clip("hip_flex", g[f"hip_flex_{side}"])
            kf = _clip("knee_flex", g[f"knee_flex_{side}"])
            ad = _clip("ankle_dorsi", g[f"ankle_dorsi_{side}"])
            angles[:, p, A[f"hip_flex_{side}"]] = hf
            angles[:, p, A[f"knee_flex_{side}"]] = kf
            angles[:, p, A[f"ankle_dorsi_{side}"]] = ad
            R[:, p, bi[f"upperleg01.{side}"]] = rot_x(-np.radians(hf))
            R[:, p, bi[f"lowerleg01.{side}"]] = rot_x(np.radians(kf))
            R[:, p, bi[f"foot.{side}"]] = rot_x(-np.radians(ad))
        sp = np.stack([_clip("spine_flex", c.spine[:, 0]), _clip("spine_lat", c.spine[:, 1]),
                       _clip("spine_twist", c.spine[:, 2] - 0.5 * g["pelvis_yaw"])], -1)
        angles[:, p, A["spine_flex"]], angles[:, p, A["spine_lat"]], angles[:, p, A["spine_twist"]] = sp.T
        d_sp = rot_z(np.radians(sp[:, 2] / 4)) @ rot_y(np.radians(sp[:, 1] / 4)) @ rot_x(np.radians(sp[:, 0] / 4))
        for b in ("spine04", "spine03", "spine02", "spine01"):
            R[:, p, bi[b]] = d_sp
        nk = np.stack([_clip("neck_flex", c.neck[:, 0]), _clip("neck_lat", c.neck[:, 1]),
                       _clip("neck_twist", c.neck[:, 2])], -1)
        angles[:, p, A["neck_flex"]], angles[:, p, A["neck_lat"]], angles[:, p, A["neck_twist"]] = nk.T
        for b, share in (("neck01", 0.3), ("neck02", 0.3), ("head", 0.4)):
            R[:, p, bi[b]] = (rot_z(np.radians(nk[:, 2] * share)) @ rot_y(np.radians(nk[:, 1] * share))
                              @ rot_x(np.radians(nk[:, 0] * share)))
        # eyes (gaze, see appliance.sim.face_motion)
        for e_i, bone in enumerate(EYE_BONES):
            R[:, p, bi[bone]] = eye_rotations(c.gaze[:, e_i])
        # fingers
        curl = np.clip(c.finger_curl, 0.0, 1.0)
        curls_all[:, p] = curl
        for s_i, side in enumerate("LR"):
            for k, i, name in _finger_bones(side):
                mx = FINGER_MAX_FLEX_DEG["thumb" if k == 1 else "finger"][i - 1]
                axis = U[bi[name]][:, 0]
                R[:, p, bi[name]] = _axis_angle(axis, np.radians(mx) * curl[:, s_i, k - 1])
        # gait arm swing stored for the arm stage
        c._swing = {s: g[f"arm_swing_{s}"] for s in "LR"}  # type: ignore[attr-defined]

    rest_poses = rest.bone_poses  # (P, J, 4, 4)

    def run_fk(Rm, rt):
        rot = torch.as_tensor(Rm.reshape(T * P, J, 3, 3), dtype=torch.float32)
        trans = torch.as_tensor(rt.reshape(T * P, 3), dtype=torch.float32)
        rp = rest_poses[None].expand(T, P, J, 4, 4).reshape(T * P, J, 4, 4)
        tr, bp = model.forward_kinematics(rp, rot, trans)
        return rot, trans, tr, bp

    # pass 1: legs and trunk -> floor contact, shoulder positions, chest rotation
    _, _, tr, bp = run_fk(R, root_t)
    sole_rest = rest.vertices[:, torch.as_tensor(sole_ids)]  # (P, S, 3)
    sole_rest_b = sole_rest[None].expand(T, P, -1, -1).reshape(T * P, -1, 3)
    soles = model.skin(sole_rest_b, torch.as_tensor(sole_ids), tr).numpy().reshape(T, P, -1, 3)
    lift = -soles[..., 2].min(axis=2)  # (T, P): put the lower sole on the floor
    root_t[..., 2] += lift
    shift = torch.as_tensor(lift.reshape(T * P), dtype=torch.float32)
    tr[:, :, 2, 3] += shift[:, None]
    bp[:, :, 2, 3] += shift[:, None]
    bpn = bp.numpy().reshape(T, P, J, 4, 4).astype(np.float64)

    # arms: IK in the chest frame (chest rotation relative to reference = G_spine01 W U^T)
    for s_i, (side, sgn) in enumerate((("L", 1.0), ("R", -1.0))):
        rig = arm_rig(model, rest, side)
        sh = bpn[:, :, bi[f"upperarm01.{side}"], :3, 3]  # (T, P, 3)
        G = bpn[:, :, bi["spine01"], :3, :3] @ U[bi["spine01"]].T  # chest rotation (T, P, 3, 3)
        tgt = np.zeros((T, P, 3))
        for p, c in enumerate(controls):
            l1, l2 = rig.upper_len[p], rig.fore_len[p]
            hang = hanging_wrist(np.full(T, l1), np.full(T, l2), c._swing[side] + 4.0,
                                 18.0 + 0.5 * np.abs(c._swing[side]), sgn)  # type: ignore[attr-defined]
            wt = c.wrist_target[:, s_i]
            tgt[:, p] = np.where(np.isnan(wt).any(-1, keepdims=True), hang, wt)
            pw = c.palm_world[:, s_i]
            use = ~np.isnan(pw).any(-1)
            if use.any():
                local = np.einsum("tji,tj->ti", G[:, p], pw - sh[:, p])  # G^T (x - shoulder)
                tgt[use, p] = local[use]
        _arm_deltas(R, model, rig, tgt, s_i, side, sgn, controls, angles, A, T, P)

    rot, trans, tr, bp = run_fk(R, root_t)
    # contact refinement: put palm centres on their world targets and orient the hands
    need = any((~np.isnan(c.palm_world)).any() for c in controls)
    wrist_rot = {}
    for _ in range(4 if need else 0):
        bpn = bp.numpy().reshape(T, P, J, 4, 4).astype(np.float64)
        for s_i, (side, sgn) in enumerate((("L", 1.0), ("R", -1.0))):
            users = [p for p, c in enumerate(controls) if (~np.isnan(c.palm_world[:, s_i])).any()]
            if not users:
                continue
            rig = arm_rig(model, rest, side)
            sh = bpn[:, :, bi[f"upperarm01.{side}"], :3, 3]
            G = bpn[:, :, bi["spine01"], :3, :3] @ U[bi["spine01"]].T
            wrist = bpn[:, :, bi[f"wrist.{side}"], :3, 3]
            palm = 0.5 * (wrist + bpn[:, :, bi[f"finger3-1.{side}"], :3, 3])
            tgt = _current_targets(R, model, rig, s_i, side, bpn, U, T, P)
            for p in users:
                c = controls[p]
                pw = c.palm_world[:, s_i]
                use = ~np.isnan(pw).any(-1)
                want_wrist = wrist[:, p] + (pw - palm[:, p])
                local = np.einsum("tji,tj->ti", G[:, p], want_wrist - sh[:, p])
                # keep IK targets of the frames without a contact target as they were
                prev = c.wrist_target[:, s_i]
                base = np.where(np.isnan(prev).any(-1, keepdims=True), tgt[:, p], prev)
                c.wrist_target[:, s_i] = np.where(use[:, None], local, prev)
                tgt[:, p] = np.where(use[:, None], local, base)
                orient = use & ~np.isnan(c.palm_normal[:, s_i]).any(-1) & ~np.isnan(c.palm_dir[:, s_i]).any(-1)
                if orient.any():
                    wrist_rot[(p, s_i)] = (orient, _hand_orientation(model, rest, p, side, bpn[:, p], U, c, s_i))
            _arm_deltas(R, model, rig, tgt, s_i, side, sgn, controls, angles, A, T, P,
                        only=users, wrist_rot=wrist_rot)
        rot, trans, tr, bp = run_fk(R, root_t)
    return PosedMotion(rot, trans, tr, bp, angles.astype(np.float32), curls_all.astype(np.float32))


def _current_targets(R, model, rig, s_i, side, bpn, U, T, P):
    """Wrist positions (chest frame, shoulder-relative) of the current pose."""
    bi = model.bone_index
    sh = bpn[:, :, bi[f"upperarm01.{side}"], :3, 3]
    G = bpn[:, :, bi["spine01"], :3, :3] @ U[bi["spine01"]].T
    wrist = bpn[:, :, bi[f"wrist.{side}"], :3, 3]
    return np.einsum("tpji,tpj->tpi", G, wrist - sh)


def _arm_deltas(R, model, rig: ArmRig, tgt, s_i, side, sgn, controls, angles, A, T, P,
                only=None, wrist_rot=None):
    """Write the upper-arm, elbow, forearm-roll and wrist rotations of one side."""
    bi = model.bone_index
    for p, c in enumerate(controls):
        if only is not None and p not in only:
            continue
        # the elbow points down, out and slightly back
        pole = np.broadcast_to(np.array([sgn * 0.5, 0.35, -1.0]), (T, 3))
        a, n, e = two_bone_ik(tgt[:, p], pole, rig.upper_len[p], rig.fore_len[p])
        e_deg = _clip("elbow_flex", np.degrees(e))
        e = np.radians(e_deg)
        ref = rig.ref_frame[p]
        R[:, p, bi[f"upperarm01.{side}"]] = _frame(a, n) @ ref.T
        n_ref = ref[:, 1]
        R[:, p, bi[f"lowerarm01.{side}"]] = _axis_angle(n_ref, e - rig.ref_elbow[p])
        twist = np.zeros(T)
        R[:, p, bi[f"lowerarm02.{side}"]] = np.eye(3)
        wf = _clip("wrist_flex", c.wrist_flex[:, s_i])
        R[:, p, bi[f"wrist.{side}"]] = _axis_angle(n_ref, np.radians(wf))
        wrist_deg = wf.copy()
        if wrist_rot and (p, s_i) in wrist_rot:
            mask, (tw_deg, swing, swing_deg) = wrist_rot[(p, s_i)]
            twist = np.where(mask, tw_deg, 0.0)
            R[mask, p, bi[f"lowerarm02.{side}"]] = _axis_angle(rig.fore_dir[p], np.radians(twist[mask]))
            R[mask, p, bi[f"wrist.{side}"]] = swing[mask]
            wrist_deg[mask] = swing_deg[mask]
        angles[:, p, A[f"wrist_flex_{side}"]] = wrist_deg
        angles[:, p, A[f"elbow_flex_{side}"]] = e_deg
        angles[:, p, A[f"forearm_twist_{side}"]] = twist
        angles[:, p, A[f"shoulder_elev_{side}"]] = _clip(
            "shoulder_elev", np.degrees(np.arccos(np.clip(-a[:, 2], -1, 1))))


def _hand_orientation(model, rest, p, side, bpn_p, U, c: Controls, s_i):
    """Forearm twist (degrees) and wrist rotation giving the hand the world palm normal and
    finger direction of the controls, given the current forearm pose. The twist about the
    forearm goes to the forearm roll bone (clamped to the forearm-twist limit), the rest of
    the rotation to the wrist (its angle clamped to the wrist-flexion limit, 60 degrees)."""
    bi = model.bone_index
    heads = rest.bone_heads[p].numpy().astype(np.float64)
    w0 = heads[bi[f"wrist.{side}"]]
    f0 = _normalize(heads[bi[f"finger3-1.{side}"]] - w0)
    across = heads[bi[f"finger5-1.{side}"]] - heads[bi[f"finger2-1.{side}"]]
    n0 = _normalize(np.cross(across, f0) if side == "L" else np.cross(f0, across))
    n0 = _normalize(n0 - (n0 @ f0) * f0)
    F_ref = _frame(f0, n0)
    n_want = _normalize(c.palm_normal[:, s_i])
    f_want = c.palm_dir[:, s_i]
    f_want = _normalize(f_want - (f_want * n_want).sum(-1, keepdims=True) * n_want)
    F_want = _frame(np.nan_to_num(f_want), np.nan_to_num(n_want))
    la2 = bi[f"lowerarm02.{side}"]
    # the forearm's world rotation relative to reference, without its own roll
    G_la1 = bpn_p[:, bi[f"lowerarm01.{side}"], :3, :3] @ U[bi[f"lowerarm01.{side}"]].T
    D_total = np.swapaxes(G_la1, -1, -2) @ F_want @ F_ref.T  # = D_la2 @ D_wrist
    axis = _normalize(heads[bi[f"wrist.{side}"]] - heads[bi[f"lowerarm01.{side}"]])
    rv = rotmat_to_rotvec(D_total)
    ang = np.linalg.norm(rv, axis=-1)
    q_w = np.cos(ang / 2)
    q_v = rv / np.maximum(ang, 1e-12)[:, None] * np.sin(ang / 2)[:, None]
    tw = 2 * np.arctan2(q_v @ axis, q_w)
    tw = (tw + np.pi) % (2 * np.pi) - np.pi
    tw_deg = _clip("forearm_twist", np.degrees(tw))
    Tw = _axis_angle(axis, np.radians(tw_deg))
    swing = np.swapaxes(Tw, -1, -2) @ D_total
    srv = rotmat_to_rotvec(swing)
    sa = np.linalg.norm(srv, axis=-1)
    max_wrist = np.radians(JOINT_LIMITS_DEG["wrist_flex"][1])
    srv = srv * (np.minimum(sa, max_wrist) / np.maximum(sa, 1e-12))[:, None]
    sa = np.linalg.norm(srv, axis=-1)
    return tw_deg, _axis_angle(_normalize(srv + 1e-15), sa), np.degrees(sa)
