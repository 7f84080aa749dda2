"""Scenes of the synthetic studio: people (anny), their motion, and per-frame ground truth.

>>> seq = build_scene("studio", num_frames=300, seed=0)

World frame: metres, z up, floor at z = 0, people inside a ~4 m x 4 m capture area centred
at the origin (pelvis paths stay within +-1.6 m). A ``crowd`` of more than
:data:`CROWD_PEOPLE_PER_ROOM` people gets a larger square room, of the same floor area per
person (:func:`room_half_extent`: +-1.85 m for 8 people, +-2.26 m for 12, +-2.61 m for 16);
``appliance sim`` moves the cameras out with it (:func:`rig_radius`). Same (name, num_frames, seed, num_people,
fps) -> the same arrays, byte for byte.

:class:`SceneSequence` fields (T frames, P people, V = 13718 vertices, F = 27420 faces):

- ``faces`` (F, 3) int32; ``vertex_colors`` (P, V, 3) uint8; ``vertex_part`` (V,) int8 with
  labels of :data:`appliance.sim.people.PART_NAMES` (0 skin, 1 upper cloth, 2 lower cloth,
  3 hair, 4 shoes, 5 eyes); ``person_ids`` (P,); ``present`` (T, P) bool.
- ``vertices(t)`` (P, V, 3) float32 world (skinned lazily, a few frames cached);
  ``vertices_range(t0, t1)`` (t1 - t0, P, V, 3) for batches.
- ``joints_smplx`` (T, P, 55, 3) (names: :mod:`appliance.skeletons.smplx_layout`),
  ``joints_body25`` (T, P, 25, 3), ``hands`` (T, P, 2, 21, 3) [left, right] in OpenPose hand
  order (:mod:`appliance.skeletons.hand21`), ``face68`` (T, P, 68, 3) (iBUG,
  :mod:`appliance.skeletons.face68`), ``head_top`` (T, P, 3) crown vertex; all float32
  metres world.
- ``hand_pose`` (T, P, 2, 45): per hand the local rotation vectors (radians) of the 15
  finger bones in SMPL-X finger order (see :mod:`appliance.skeletons.hand21`).
- ``params`` dict of generating parameters, each (T, P, ...): ``phenotype`` (6, anny
  values in [0, 1]: gender, age, muscle, weight, height, proportions), ``height_m`` (),
  ``bone_rotvec`` (104, 3) anny local-ref rotation vectors (radians) of every bone
  (``bone_labels`` in ``seq.bone_labels``), ``root_translation`` (3) metres world (the anny
  root head, near the pelvis), ``root_yaw`` () facing direction radians (from +x towards
  +y), ``finger_curl`` (2, 5) in [0, 1] (thumb..pinky), ``expression`` (52) weights in
  [0, 1] (names ``seq.expression_labels``, ARKit blendshapes), ``joint_angles`` (22) degrees
  (names :data:`appliance.sim.motion.ANGLE_NAMES`), ``gait_speed`` () m/s; the face
  (:mod:`appliance.sim.face_motion`): ``jaw_rotvec`` (3) radians, the jaw rotation equivalent
  to the jaw blendshapes (anny has no jaw bone), ``eye_rotvec`` (2, 3) radians, local-ref
  rotation vectors of the bones ``eye.L``, ``eye.R`` (also in ``bone_rotvec``), ``gaze``
  (2, 2) eye-in-head [yaw (own left +), pitch (up +)] degrees per eye [left, right],
  ``talking`` () bool (the person speaks: jaw and mouth visemes move).
- ``contact`` (T,) bool: frames where two people's hands are meant to touch (duo scenes).
"""

from __future__ import annotations

import contextlib
import functools
import zlib
from dataclasses import dataclass, field

import numpy as np
import torch

from appliance.errors import ConfigError
from appliance.sim import face_motion as F
from appliance.sim import motion as M
from appliance.sim.people import Person, make_people, vertex_colors, vertex_parts

#: Scene name -> description and defaults.
SCENES: dict[str, dict] = {
    "solo": {"description": "one person walking paths with turns, stopping to wave, point, "
                            "reach, count on fingers and make a fist", "num_people": 1, "num_cameras": 6},
    "duo_close": {"description": "two people within 0.5 m of each other: handshake, high five, "
                                 "passing an object, standing shoulder to shoulder (hand contact)",
                  "num_people": 2, "num_cameras": 6},
    "crowd": {"description": "five or more people walking and gesturing, keeping >= 1 m apart (more than six: "
                       "a larger room, the same floor area per person)",
              "num_people": 6, "num_cameras": 6},
    "exits": {"description": "three people walking and gesturing (>= 1 m apart) who each walk out of the capture "
                         "volume (beyond the cameras), stay away 1 to 3 s and walk back in through a door up to "
                         "30 degrees from the one they left by, again and again",
              "num_people": 3, "num_cameras": 6},
    "studio": {"description": "the default: two people walking with turns and gesturing (wave, point, reach, count, fist) >= 1 m apart, then walking up to each other for a handshake, then parting",
               "num_people": 2, "num_cameras": 6},
}

HALF_EXTENT_M = 1.6
#: People the default room (+-HALF_EXTENT_M) holds in the crowd scene; more get a larger room.
CROWD_PEOPLE_PER_ROOM = 6
#: Camera circle radius (metres) of the default room (appliance.sim.rig.RigConfig.radius).
ROOM_RIG_RADIUS_M = 3.0


def room_half_extent(name: str, num_people: int) -> float:
    """Half side (metres) of the square the scene's pelvis paths stay in: HALF_EXTENT_M, or
    for a crowd of more than CROWD_PEOPLE_PER_ROOM people a room of the same floor area per
    person (HALF_EXTENT_M * sqrt(people / CROWD_PEOPLE_PER_ROOM))."""
    if name == "crowd" and num_people > CROWD_PEOPLE_PER_ROOM:
        return HALF_EXTENT_M * float(np.sqrt(num_people / CROWD_PEOPLE_PER_ROOM))
    return HALF_EXTENT_M


def rig_radius(name: str, num_people: int) -> float:
    """Camera circle radius (metres) for the scene's room: ROOM_RIG_RADIUS_M scaled with the room."""
    return ROOM_RIG_RADIUS_M * room_half_extent(name, num_people) / HALF_EXTENT_M


@dataclass
class SceneSequence:
    name: str
    seed: int
    fps: float
    num_frames: int
    num_people: int
    faces: np.ndarray
    vertex_colors: np.ndarray
    vertex_part: np.ndarray
    person_ids: np.ndarray
    present: np.ndarray
    joints_smplx: np.ndarray
    joints_body25: np.ndarray
    hands: np.ndarray
    face68: np.ndarray
    head_top: np.ndarray
    hand_pose: np.ndarray
    params: dict
    contact: np.ndarray
    people: list
    bone_labels: tuple
    expression_labels: tuple
    _model: object = field(repr=False, default=None)
    _rest_vertices: torch.Tensor = field(repr=False, default=None)
    _transforms: torch.Tensor = field(repr=False, default=None)
    _expression: torch.Tensor = field(repr=False, default=None)
    _cache: dict = field(repr=False, default_factory=dict)

    def vertices(self, t: int) -> np.ndarray:
        """(P, V, 3) float32 posed vertices of frame ``t`` (world, metres)."""
        if not 0 <= t < self.num_frames:
            raise IndexError(f"frame {t} outside 0..{self.num_frames - 1}")
        hit = self._cache.get(t)
        if hit is None:
            hit = self._pose_frame(t)
            if len(self._cache) >= 8:
                self._cache.pop(next(iter(self._cache)))
            self._cache[t] = hit
        return hit

    def vertices_range(self, t0: int, t1: int) -> np.ndarray:
        """(t1 - t0, P, V, 3) float32 posed vertices of frames t0..t1-1."""
        if not (0 <= t0 < t1 <= self.num_frames):
            raise IndexError(f"frame range {t0}..{t1} outside 0..{self.num_frames}")
        return np.stack([self._pose_frame(t) for t in range(t0, t1)])

    def _pose_frame(self, t: int) -> np.ndarray:
        # one frame at a time, so a frame's vertices never depend on how it was requested
        with one_torch_thread():
            return self._pose_frame_1(t)

    def _pose_frame_1(self, t: int) -> np.ndarray:
        m = self._model
        P = self.num_people
        rest = self._rest_vertices.clone()
        fv = m.expression_vertex_ids
        expr = self._expression[t * P:(t + 1) * P]
        rest[:, fv] += torch.einsum("be,evd->bvd", expr, m._expression_bs)
        tr = self._transforms[t * P:(t + 1) * P]
        out = m.skin_all_vertices(rest, tr).numpy()
        return np.ascontiguousarray(out, dtype=np.float32)


# ----------------------------------------------------------------------------- helpers


@contextlib.contextmanager
def one_torch_thread():
    """Run torch on one thread: parallel reductions would make the float32 results depend
    on the machine's thread count, and scenes must be byte-for-byte reproducible."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _rng(name: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


@functools.lru_cache(maxsize=2)
def _sole_ids(model) -> np.ndarray:
    """Vertices of both soles (lowest 1.2 cm of the feet at rest), subsampled."""
    from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE, dominant_bone

    v = model.rest(torch.tensor([DEFAULT_PHENOTYPE])).vertices[0].numpy()
    dom = dominant_bone(model)
    feet = np.array([model.bone_labels[b].startswith(("foot", "toe")) for b in dom])
    ids = np.nonzero(feet & (v[:, 2] < v[:, 2].min() + 0.012))[0]
    return ids[:: max(1, len(ids) // 80)]


@functools.lru_cache(maxsize=2)
def _regressors(model):
    from appliance.bodymodels.landmarks import LandmarkRegressor, concat
    from appliance.skeletons import face68, hand21, smplx_layout

    crown = LandmarkRegressor.from_terms(["head_top"], [[(face68.crown_vertex_id(model), 1.0)]])
    parts = [smplx_layout.smplx_regressor(model), smplx_layout.body25_regressor(model),
             hand21.hand21_regressor(model, "L"), hand21.hand21_regressor(model, "R"),
             face68.face68_regressor(model), crown]
    sizes = [len(r.names) for r in parts]
    return concat(parts), sizes


def _smooth_step(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _arm_length(model, person_rest_heads, bi) -> float:
    s = person_rest_heads[bi["upperarm01.L"]]
    e = person_rest_heads[bi["lowerarm01.L"]]
    w = person_rest_heads[bi["wrist.L"]]
    return float(np.linalg.norm(e - s) + np.linalg.norm(w - e))


# ----------------------------------------------------------------------------- scene motion


#: exits scene: radius (metres) beyond which a walker has left the volume (the cameras stand at
#: ROOM_RIG_RADIUS_M); absences last EXIT_AWAY_S seconds; after coming back a walker stays
#: EXIT_STAY_S seconds (walking in and out included) before leaving again.
EXIT_DOOR_RADIUS_M = 3.6
EXIT_AWAY_S = (1.0, 3.0)
EXIT_STAY_S = (7.0, 9.0)
EXIT_DOOR_TURN_RAD = 0.5


def exit_plan(rng, T: int, fps: float, P: int) -> M.ExitPlan:
    """When each of P walkers leaves (the first 0.3 + 1.3 p s in, staggered) and for how long."""
    leave, away, turn = [], [], []
    for p in range(P):
        t = int((0.3 + 1.3 * p + rng.uniform(0.0, 0.5)) * fps)
        lv, aw, tr = [], [], []
        while t < T:
            a = int(rng.uniform(*EXIT_AWAY_S) * fps)
            lv.append(t)
            aw.append(a)
            tr.append(float(rng.uniform(-EXIT_DOOR_TURN_RAD, EXIT_DOOR_TURN_RAD)))
            t += a + int(rng.uniform(*EXIT_STAY_S) * fps)
        leave.append(lv)
        away.append(aw)
        turn.append(tr)
    return M.ExitPlan(leave, away, EXIT_DOOR_RADIUS_M, turn)


def _walk_scene(rng, T, fps, people, heads, bi, labels, walk_prob, clearance, starts, half=HALF_EXTENT_M,
                exits=None):
    plan = M.plan_walks(rng, T, fps, starts, half_extent=half, clearance_m=clearance,
                        walk_prob=walk_prob, exits=exits)
    ctrls = []
    for p, person in enumerate(people):
        c = M.Controls(T, plan.position[:, p].copy(), plan.yaw[:, p].copy())
        c.expression, c.talking = F.expression_track(rng, T, fps, labels)
        l_arm = _arm_length(None, heads[p], bi)
        for (s, e, label, _yaw) in plan.activity[p]:
            if label != "walk" and e - s > 2:
                M.gesture_controls(c, s, e, label, fps, rng, l_arm)
        ctrls.append(c)
    if exits is not None:
        return ctrls, plan.present
    return ctrls


def _spread_starts(rng, count, min_dist, half=HALF_EXTENT_M * 0.85):
    """``count`` random points in the square +-half, at least ``min_dist`` apart; when random
    placement jams, it starts over (at most 20 times) before accepting a too-close point."""
    for attempt in range(20):
        pts = []
        tries = 0
        while len(pts) < count and tries <= 5000:
            q = rng.uniform(-half, half, 2)
            tries += 1
            if all(np.linalg.norm(q - r) >= min_dist for r in pts):
                pts.append(q)
        if len(pts) == count:
            return np.array(pts)
    while len(pts) < count:
        pts.append(rng.uniform(-half, half, 2))
    return np.array(pts)


def _duo_scene(rng, T, fps, people, heads, bi, labels):
    """Two people within arm's length: handshake, high five, pass an object, shoulder to shoulder."""
    ctrls = [M.Controls(T, np.zeros((T, 2)), np.zeros(T)) for _ in range(2)]
    for c in ctrls:
        c.expression, c.talking = F.expression_track(rng, T, fps, labels)
    contact = np.zeros(T, dtype=bool)
    H = np.array([pp.height_m for pp in people])
    half_w = np.array([abs(heads[p][bi["upperarm01.L"], 0]) + 0.075 for p in range(2)])
    d_face = 0.72
    side_gap = float(half_w.sum() + 0.06)
    face = (np.array([-d_face / 2, 0.0]), 0.0, np.array([d_face / 2, 0.0]), np.pi)
    side = (np.array([-d_face / 2, 0.0]), 0.0, np.array([-d_face / 2, -side_gap]), 0.0)
    actions = ["handshake", "high_five", "pass_object", "shoulder"]
    durations = {"handshake": rng.uniform(2.8, 3.4), "high_five": rng.uniform(2.2, 2.6),
                 "pass_object": rng.uniform(2.6, 3.0), "shoulder": rng.uniform(2.6, 3.2)}
    t = 0
    k = 0
    prev = face
    pos = np.zeros((T, 2, 2))
    yaw = np.zeros((T, 2))
    hand_world = np.full((T, 2, 2, 3), np.nan)  # (T, person, side, 3)
    normal_world = np.full((T, 2, 2, 3), np.nan)
    dir_world = np.full((T, 2, 2, 3), np.nan)
    curls = np.full((T, 2, 2, 5), 0.25)
    while t < T:
        act = actions[k % len(actions)]
        k += 1
        goal = side if act == "shoulder" else face
        n = int(durations[act] * fps)
        trans = int(1.2 * fps) if (goal is not prev) else 0
        seg = np.arange(min(n + trans, T - t))
        for i in seg:
            f = t + i
            if i < trans:  # move between configurations (B walks round A's front-right)
                s = _smooth_step((i + 1) / trans)
                pa = prev[0] + (goal[0] - prev[0]) * s
                ya = prev[1] + (goal[1] - prev[1]) * s
                via = np.array([d_face / 2 - 0.05, -side_gap - 0.05])
                pb = (prev[2] + (via - prev[2]) * _smooth_step(2 * s)) if s < 0.5 else (
                    via + (goal[2] - via) * _smooth_step(2 * s - 1))
                yb = prev[3] + np.pi * s  # B turns half round while walking round A
                pos[f] = [pa, pb]
                yaw[f] = [ya, yb]
                continue
            pos[f] = [goal[0], goal[2]]
            yaw[f] = [goal[1], goal[3]]
            tl = (i - trans) / fps
            dur = n / fps
            reach = _smooth_step(tl / 0.7) * _smooth_step((dur - tl) / 0.6)
            if act == "shoulder" or reach <= 0:
                continue
            for pp, sd, hw, nrm, fdir, cv in _contact_targets(act, tl, pos[f], yaw[f], H, heads, bi, reach):
                hand_world[f, pp, sd] = hw
                normal_world[f, pp, sd] = nrm
                dir_world[f, pp, sd] = fdir
                curls[f, pp, sd] = cv
            contact[f] = _is_contact(act, tl, reach)
        t += len(seg)
        prev = goal
    for p, c in enumerate(ctrls):
        c.position = pos[:, p]
        c.yaw = yaw[:, p]
        c.palm_world = hand_world[:, p]
        c.palm_normal = normal_world[:, p]
        c.palm_dir = dir_world[:, p]
        c.finger_curl = curls[:, p]
        c.gait_scale = np.full(T, 0.8)
    return ctrls, contact


def _high_five_gap(tl: float) -> float:
    return 0.036 + 0.12 * (1 - _smooth_step(np.clip((tl - 0.35) / 0.6, 0, 1))) \
        + 0.12 * _smooth_step(np.clip((tl - 1.25) / 0.5, 0, 1))


def _is_contact(act: str, tl: float, reach: float) -> bool:
    """Frames where the two hands touch (handshake hold, high five at its closest)."""
    if reach <= 0.99:
        return False
    return act == "handshake" or (act == "high_five" and _high_five_gap(tl) <= 0.036 + 1e-6)


def _contact_targets(act, tl, pos_f, yaw_f, H, heads, bi, reach):
    """Palm targets of a two-person action at time ``tl`` (s) into it: a list of
    (person, side, palm world position, palm normal, finger direction, finger curl).
    Offsets are in person 0's frame (forward, left, up); person 1 faces person 0."""
    fwd = np.array([np.cos(yaw_f[0]), np.sin(yaw_f[0]), 0.0])
    lft = np.array([-np.sin(yaw_f[0]), np.cos(yaw_f[0]), 0.0])
    up = np.array([0.0, 0.0, 1.0])

    def v(a, b, c):
        return a * fwd + b * lft + c * up

    mid = np.append(0.5 * (pos_f[0] + pos_f[1]), 0.0)
    hmean = float(np.mean(H))
    if act == "handshake":
        c = mid + v(0, -0.08, 0.56 * hmean + 0.02 * np.sin(2 * np.pi * 2.2 * tl))
        gap = 0.034
        targets = {(0, 1): (c + v(0, -gap, 0), v(0, 1.0, 0), v(1.0, 0, -0.25)),
                   (1, 1): (c + v(0, gap, 0), v(0, -1.0, 0), v(-1.0, 0, -0.25))}
        curl = 0.12
    elif act == "high_five":
        c = mid + v(0, -0.22, 0.98 * hmean)
        gap = _high_five_gap(tl)
        targets = {(0, 1): (c + v(-gap, 0, 0), v(1.0, 0, 0), v(0.2, 0, 1.0)),
                   (1, 0): (c + v(gap, 0, 0), v(-1.0, 0, 0), v(-0.2, 0, 1.0))}
        curl = 0.0
    else:  # pass_object: a box held between the two right palms
        c = mid + v(0, -0.08, 0.6 * hmean)
        gap = 0.05
        targets = {(0, 1): (c + v(0, -gap, 0), v(0, 1.0, 0), v(1.0, 0, 0)),
                   (1, 1): (c + v(0, gap, 0), v(0, -1.0, 0), v(-1.0, 0, 0))}
        curl = 0.3
    out = []
    for (pp, sd), (pt, nrm, fdir) in targets.items():
        rest_hand = _hang_world(pos_f[pp], yaw_f[pp], heads[pp], bi, sd)
        left = np.array([-np.sin(yaw_f[pp]), np.cos(yaw_f[pp]), 0.0])
        outward = (1.0 if sd == 0 else -1.0) * left
        # the hand travels on an arc out to its own side, not through the shoulder
        hw = rest_hand + (pt - rest_hand) * reach + 0.15 * np.sin(np.pi * reach) * outward
        out.append((pp, sd, hw, nrm, fdir, 0.25 + (curl - 0.25) * reach))
    return out


def _studio_scene(rng, T, fps, people, heads, bi, labels):
    """Two people walk and gesture apart (>= 1 m), walk up to each other and shake hands,
    then walk and gesture again."""
    H = np.array([pp.height_m for pp in people])
    t_walk = min(T, int(4.0 * fps))
    starts = _spread_starts(rng, 2, 1.6)
    plan1 = M.plan_walks(rng, t_walk, fps, starts, half_extent=HALF_EXTENT_M, clearance_m=1.0, walk_prob=0.8)
    pos = np.zeros((T, 2, 2))
    yaw = np.zeros((T, 2))
    pos[:t_walk] = plan1.position
    yaw[:t_walk] = plan1.yaw
    activities = [[(s, e, lab) for s, e, lab, _ in plan1.activity[p]] for p in range(2)]
    hand_world = np.full((T, 2, 2, 3), np.nan)
    normal_world = np.full((T, 2, 2, 3), np.nan)
    dir_world = np.full((T, 2, 2, 3), np.nan)
    curls = np.full((T, 2, 2, 5), 0.25)
    contact = np.zeros(T, dtype=bool)
    t = t_walk
    if t < T:  # walk up to each other
        p0, y0 = pos[t - 1].copy(), yaw[t - 1].copy()
        d = p0[1] - p0[0]
        u = d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-6 else np.array([1.0, 0.0])
        m = np.clip(0.5 * (p0[0] + p0[1]), -1.1, 1.1)
        goal = np.stack([m - 0.36 * u, m + 0.36 * u])
        face = np.array([np.arctan2(u[1], u[0]), np.arctan2(-u[1], -u[0])])
        turn = (face - y0 + np.pi) % (2 * np.pi) - np.pi
        n = int(np.clip(np.linalg.norm(goal - p0, axis=1).max() / 0.9, 1.0, 3.0) * fps)
        for i in range(min(n, T - t)):
            s = _smooth_step((i + 1) / n)
            pos[t + i] = p0 + (goal - p0) * s
            yaw[t + i] = y0 + turn * s
        t += min(n, T - t)
        n = int(3.0 * fps)
        for i in range(min(n, T - t)):
            f = t + i
            pos[f], yaw[f] = goal, y0 + turn
            tl, dur = i / fps, n / fps
            reach = _smooth_step(tl / 0.7) * _smooth_step((dur - tl) / 0.6)
            if reach > 0:
                for pp, sd, hw, nrm, fdir, cv in _contact_targets("handshake", tl, pos[f], yaw[f], H, heads, bi, reach):
                    hand_world[f, pp, sd], normal_world[f, pp, sd], dir_world[f, pp, sd] = hw, nrm, fdir
                    curls[f, pp, sd] = cv
            contact[f] = _is_contact("handshake", tl, reach)
        t += min(n, T - t)
    if t < T:  # part and walk on
        plan2 = M.plan_walks(rng, T - t, fps, pos[t - 1], half_extent=HALF_EXTENT_M, clearance_m=1.0,
                             walk_prob=1.0, start_yaw=yaw[t - 1])
        pos[t:] = plan2.position
        yaw[t:] = plan2.yaw
        for p in range(2):
            activities[p] += [(s + t, e + t, lab) for s, e, lab, _ in plan2.activity[p]]
    ctrls = []
    for p in range(2):
        c = M.Controls(T, pos[:, p].copy(), yaw[:, p].copy())
        c.expression, c.talking = F.expression_track(rng, T, fps, labels)
        c.palm_world = hand_world[:, p]
        c.palm_normal = normal_world[:, p]
        c.palm_dir = dir_world[:, p]
        c.finger_curl = curls[:, p].copy()
        l_arm = _arm_length(None, heads[p], bi)
        for s_, e_, lab in activities[p]:
            if lab != "walk" and e_ - s_ > 2:
                M.gesture_controls(c, s_, e_, lab, fps, rng, l_arm)
        ctrls.append(c)
    return ctrls, contact


def _hang_world(pos2, yaw, heads_p, bi, side_index):
    """Rough world position of a hanging hand (start/end of a reach)."""
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    left = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    sgn = 1.0 if side_index == 0 else -1.0
    hip = heads_p[bi["upperleg01.L"]]
    foot = heads_p[bi["foot.L"]]
    z = (hip[2] - foot[2]) + 0.05
    return np.array([pos2[0], pos2[1], 0.0]) + sgn * 0.24 * left + 0.08 * fwd + np.array([0, 0, z])


# ----------------------------------------------------------------------------- entry point


def build_scene(name: str, num_frames: int, seed: int, num_people: int | None = None,
                fps: float = 30.0) -> SceneSequence:
    """Build scene ``name`` (see :data:`SCENES`) with ``num_frames`` frames at ``fps``."""
    with one_torch_thread():
        return _build_scene(name, num_frames, seed, num_people, fps)


def _build_scene(name, num_frames, seed, num_people, fps) -> SceneSequence:
    from appliance.bodymodels.anny_model import load_anny_model

    if name not in SCENES:
        raise ConfigError(f"unknown scene {name!r}; available: {', '.join(SCENES)}")
    if int(num_frames) < 1:
        raise ConfigError(f"num_frames must be >= 1, got {num_frames}")
    if fps <= 0:
        raise ConfigError(f"fps must be > 0, got {fps}")
    P = int(num_people if num_people is not None else SCENES[name]["num_people"])
    if name == "solo" and P != 1:
        raise ConfigError(f"scene 'solo' has exactly 1 person, got num_people={P}")
    if name in ("duo_close", "studio") and P != 2:
        raise ConfigError(f"scene {name!r} has exactly 2 people, got num_people={P}")
    if name == "exits" and P < 1:
        raise ConfigError(f"scene 'exits' needs >= 1 person, got num_people={P}")
    if name == "crowd" and P < 5:
        raise ConfigError(f"scene 'crowd' needs >= 5 people, got num_people={P}")
    T = int(num_frames)
    model = load_anny_model()
    rng = _rng(name, seed)
    people: list[Person] = make_people(model, P, rng)
    phen = torch.tensor(np.stack([p.phenotype for p in people]))
    rest = model.rest(phen)
    heads = rest.bone_heads.numpy().astype(np.float64)
    bi = model.bone_index
    labels = model.expression_labels
    contact = np.zeros(T, dtype=bool)
    present = np.ones((T, P), dtype=bool)

    if name == "duo_close":
        ctrls, contact = _duo_scene(rng, T, fps, people, heads, bi, labels)
    elif name == "solo":
        ctrls = _walk_scene(rng, T, fps, people, heads, bi, labels, 1.0, 1.0,
                            rng.uniform(-1.0, 1.0, (1, 2)))
    elif name == "crowd":
        half = room_half_extent(name, P)
        ctrls = _walk_scene(rng, T, fps, people, heads, bi, labels, 0.5, 1.0,
                            _spread_starts(rng, P, 1.2, half * 0.85), half)
    elif name == "exits":
        ctrls, present = _walk_scene(rng, T, fps, people, heads, bi, labels, 0.8, 1.0,
                                     _spread_starts(rng, P, 1.2), exits=exit_plan(rng, T, fps, P))
    else:  # studio
        ctrls, contact = _studio_scene(rng, T, fps, people, heads, bi, labels)

    for p, c in enumerate(ctrls):  # speech and gaze: each person's own generator
        F.animate_face(c, _rng(f"{name}/face/{p}", seed), fps, labels)
    posed = M.pose_controls(model, rest, ctrls, fps, _sole_ids(model))

    # landmarks: skin only the points they read, with expressions
    reg, sizes = _regressors(model)
    from appliance.bodymodels.anny_model import landmark_basis, pose_landmarks

    expr = np.stack([c.expression for c in ctrls], 1).astype(np.float32)  # (T, P, 52)
    expr_t = torch.as_tensor(expr.reshape(T * P, -1))
    basis = landmark_basis(model, rest, reg.indices, reg.weights)
    lm = pose_landmarks(basis, posed.transforms, expr_t).numpy()
    o = np.cumsum([0] + sizes)
    smplx = lm[:, :, o[0]:o[1]]
    body25 = lm[:, :, o[1]:o[2]]
    hands = np.stack([lm[:, :, o[2]:o[3]], lm[:, :, o[3]:o[4]]], axis=2)
    face = lm[:, :, o[4]:o[5]]
    head_top = lm[:, :, o[5]]

    rotvec = M.rotmat_to_rotvec(posed.rotations.numpy()).astype(np.float32)
    rotvec = rotvec.reshape(T, P, model.num_bones, 3)
    from appliance.skeletons.hand21 import HAND_POSE_BONES

    hand_pose = np.stack([
        rotvec[:, :, [bi[b] for b in HAND_POSE_BONES[s]]].reshape(T, P, -1) for s in ("left", "right")
    ], axis=2)
    speed = np.stack([M.gait_phase(c.position, fps, 1.0)[1] for c in ctrls], 1)
    params = {
        "phenotype": np.broadcast_to(phen.numpy()[None], (T, P, 6)).copy(),
        "height_m": np.broadcast_to(np.array([p.height_m for p in people], np.float32)[None], (T, P)).copy(),
        "bone_rotvec": rotvec,
        "root_translation": posed.root_translation.numpy().reshape(T, P, 3).copy(),
        "root_yaw": np.stack([c.yaw for c in ctrls], 1).astype(np.float32),
        "finger_curl": posed.finger_curl,
        "expression": expr,
        "joint_angles": posed.joint_angles,
        "gait_speed": speed.astype(np.float32),
        "jaw_rotvec": F.jaw_rotvec(model, rest, expr),
        "eye_rotvec": rotvec[:, :, [bi[b] for b in F.EYE_BONES]].copy(),
        "gaze": np.stack([c.gaze for c in ctrls], 1).astype(np.float32),
        "talking": np.stack([c.talking for c in ctrls], 1),
    }
    return SceneSequence(
        name=name, seed=int(seed), fps=float(fps), num_frames=T, num_people=P,
        faces=model.faces.numpy().astype(np.int32),
        vertex_colors=vertex_colors(model, people),
        vertex_part=vertex_parts(model),
        person_ids=np.array([p.person_id for p in people], dtype=np.int64),
        present=present,
        joints_smplx=smplx, joints_body25=body25, hands=hands.astype(np.float32), face68=face,
        head_top=head_top.astype(np.float32), hand_pose=hand_pose.astype(np.float32),
        params=params, contact=contact, people=people,
        bone_labels=tuple(model.bone_labels), expression_labels=tuple(labels),
        _model=model, _rest_vertices=rest.vertices, _transforms=posed.transforms,
        _expression=expr_t,
    )


def scene_gt_shelf15(seq: SceneSequence, t: int) -> dict[int, np.ndarray]:
    """Person id -> (15, 3) float64 Shelf-layout joints of frame ``t`` (order of
    :data:`appliance.skeletons.shelf.JOINT_NAMES`): limbs from BODY25, head bottom = top
    of the neck (the anny head joint, SMPL-X ``head``), head top = the crown vertex,
    pelvis = hip midpoint. Only people present at ``t``."""
    from appliance.skeletons import shelf
    from appliance.skeletons.smplx_layout import JOINT_INDEX

    out = {}
    for p in range(seq.num_people):
        if not seq.present[t, p]:
            continue
        b = seq.joints_body25[t, p].astype(np.float64)
        j = np.zeros((15, 3))
        j[:12] = b[list(shelf.LIMB_FROM_BODY25)]
        j[12] = seq.joints_smplx[t, p, JOINT_INDEX["head"]]
        j[13] = seq.head_top[t, p]
        from appliance.skeletons import body25 as B

        j[14] = 0.5 * (b[B.JOINT_INDEX["r_hip"]] + b[B.JOINT_INDEX["l_hip"]])
        out[int(seq.person_ids[p])] = j
    return out
