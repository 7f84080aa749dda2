"""A small stand-in for appliance.sim.scenes sequences, used by the tests/test_sim_*.py files.

People are ellipsoid dolls (appliance.render.primitives) standing in a T-shape-ish A-pose,
moving on straight lines; hands are fans of five straight fingers, faces a ring of 68
points in front of the head. Same attributes as a scenes sequence (world metres, z up).
"""

from __future__ import annotations

import numpy as np

from appliance.render.primitives import uv_ellipsoid
from appliance.skeletons import body25 as B

_REST = {
    "nose": (0, 0.1, 1.65), "neck": (0, 0, 1.5), "r_shoulder": (-0.2, 0, 1.45), "r_elbow": (-0.25, 0, 1.2),
    "r_wrist": (-0.28, 0.05, 0.95), "l_shoulder": (0.2, 0, 1.45), "l_elbow": (0.25, 0, 1.2),
    "l_wrist": (0.28, 0.05, 0.95), "mid_hip": (0, 0, 0.95), "r_hip": (-0.1, 0, 0.95), "r_knee": (-0.1, 0, 0.5),
    "r_ankle": (-0.1, 0, 0.08), "l_hip": (0.1, 0, 0.95), "l_knee": (0.1, 0, 0.5), "l_ankle": (0.1, 0, 0.08),
    "r_eye": (-0.03, 0.08, 1.68), "l_eye": (0.03, 0.08, 1.68), "r_ear": (-0.07, 0, 1.66), "l_ear": (0.07, 0, 1.66),
    "l_bigtoe": (0.1, 0.15, 0.02), "l_smalltoe": (0.14, 0.13, 0.02), "l_heel": (0.1, -0.05, 0.02),
    "r_bigtoe": (-0.1, 0.15, 0.02), "r_smalltoe": (-0.14, 0.13, 0.02), "r_heel": (-0.1, -0.05, 0.02),
}
REST_BODY25 = np.zeros((25, 3))
for _name, _xyz in _REST.items():
    REST_BODY25[B.JOINT_INDEX[_name]] = _xyz


def _hand(wrist: np.ndarray, elbow: np.ndarray) -> np.ndarray:
    d = wrist - elbow
    d = d / np.linalg.norm(d)
    side = np.cross(d, [0.0, 1.0, 0.0])
    side = side / max(np.linalg.norm(side), 1e-9)
    pts = [wrist]
    for f in range(5):
        off = (f - 2) * 0.018 * side
        for k in range(1, 5):
            pts.append(wrist + d * (0.03 + 0.022 * k) + off)
    return np.array(pts)


class StandInSequence:
    """``P`` people, ``T`` frames; person p starts at ``starts[p]`` (x, y) and moves by ``step`` per frame."""

    def __init__(self, starts, T: int = 4, step=(0.0, 0.02), ids=None):
        starts = np.asarray(starts, dtype=float)
        P = len(starts)
        self.person_ids = np.asarray(ids if ids is not None else np.arange(P), dtype=np.int64)
        self.present = np.ones((T, P), bool)
        J = np.zeros((T, P, 25, 3))
        for t in range(T):
            for p in range(P):
                J[t, p] = REST_BODY25 + [starts[p, 0] + step[0] * t, starts[p, 1] + step[1] * t, 0.0]
        self.joints_body25 = J
        self.hands = np.zeros((T, P, 2, 21, 3))
        self.face68 = np.zeros((T, P, 68, 3))
        ang = np.linspace(0, 2 * np.pi, 68, endpoint=False)
        for t in range(T):
            for p in range(P):
                j = J[t, p]
                self.hands[t, p, 0] = _hand(j[7], j[6])
                self.hands[t, p, 1] = _hand(j[4], j[3])
                self.face68[t, p] = j[0] + np.stack([0.06 * np.cos(ang), np.zeros(68), 0.08 * np.sin(ang)], -1)
        self.hand_pose = np.zeros((T, P, 2, 45))
        self.hand_pose[..., 0] = 0.1 * np.arange(P)[None, :, None]
        v0, self.faces = self._mesh(J[0, 0])
        self.vertex_colors = np.full((P, len(v0), 3), 200, np.uint8)
        self._cache: dict[int, np.ndarray] = {}

    @staticmethod
    def _mesh(j: np.ndarray):
        vs, fs, n = [], [], 0
        parts = [(0.5 * (j[a] + j[b]), (0.05, 0.05, max(np.linalg.norm(j[b] - j[a]) / 2, 0.03)), j[b] - j[a])
                 for a, b in B.PAF_PAIRS]
        parts.append((0.5 * (j[1] + j[8]), (0.17, 0.1, 0.3), None))
        parts.append((j[0] + [0, -0.05, 0], (0.09, 0.1, 0.12), None))
        for c, r, axis in parts:
            v, f = uv_ellipsoid(c, r, 6, 8, axis=axis)
            vs.append(v)
            fs.append(f + n)
            n += len(v)
        return np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.int32)

    def vertices(self, t: int) -> np.ndarray:
        if t not in self._cache:
            self._cache[t] = np.stack([self._mesh(self.joints_body25[t, p])[0] for p in range(len(self.person_ids))])
        return self._cache[t]


def standin_gt_shelf(seq, t: int) -> dict:
    """gt.txt frame of a stand-in sequence (what scene_gt_shelf15 gives for a scenes sequence)."""
    from appliance.skeletons.shelf import from_body25

    out = {}
    for p in np.flatnonzero(seq.present[t]):
        m = np.ones((15, 4))
        m[:, :3] = from_body25(seq.joints_body25[t, p])
        out[int(seq.person_ids[p])] = m
    return out


def test_standin_joints_project_onto_their_own_silhouette():
    """The stand-in's trunk joints (neck, hips, shoulders) are covered by its own mesh."""
    from appliance.render import Renderer
    from appliance.render.mesh import Mesh
    from appliance.sim.rig import make_rig

    seq = StandInSequence([(0.0, 0.0)], T=1)
    cam = make_rig(num_cameras=4, width=256, height=256, seed=0, distortion=False)[0]
    res = Renderer(256, 256, room=False).render_instance_depth(
        cam, [Mesh(seq.vertices(0)[0], seq.faces, seq.vertex_colors[0], instance=0)])
    trunk = [1, 2, 5, 8, 9, 12]
    uv = np.rint(cam.project(seq.joints_body25[0, 0][trunk])).astype(int)
    assert np.all(res.instance[uv[:, 1], uv[:, 0]] == 0)
