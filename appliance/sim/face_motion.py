"""Faces that move: speech, smiles, blinks and gaze of the synthetic studio's people.

Per person and frame the face is driven by the 52 ARKit-style expression weights of anny
(``model.expression_labels``, in [0, 1]) and by the rotations of the two eye bones
(:data:`EYE_BONES`); anny has no jaw bone, so the jaw opens through its ``jawOpen`` /
``jawLeft`` / ``jawRight`` blendshapes. Time courses (all seeded, smooth within a frame's
resolution):

- **Blinks** every 2-5 s, 0.2 s each (``eyeBlinkLeft/Right``).
- **Smiles** and **brow raises**: slow envelopes (a few sines, random phases) on
  ``mouthSmileLeft/Right`` (with ``cheekSquintLeft/Right`` at 0.4 x the smile, the eyes
  narrowing as in a real smile) and ``browInnerUp``; gestures add smiles (a wave smiles).
- **Speech**: talking spans (a slow envelope above a threshold, a few seconds each) are
  filled with syllables at 3.5-5.5 per second, each a smooth raised-cosine pulse of a
  viseme (:data:`VISEMES`: open "a", spread "e"/"i", rounded "o"/"u", closed-lip "m/b/p",
  lip-bite "f/v") with a random loudness, plus short phrase pauses. Peak ``jawOpen`` is 0.55
  (about 21 mm of chin drop on anny), typical 0.1-0.4.
- **Gaze**: fixations of 0.3-2 s on random eye-in-head directions (yaw +-25 degrees,
  pitch -20..+15 degrees), joined by saccades of about 60 ms (smooth-step), with vergence
  for a random fixation distance of 0.8-3 m (eye centres 62 mm apart).

The eyes turn through the eye bones only; the ``eyeLook*`` weights stay 0 (anny's
``eyeLook*`` blendshapes move the eyeballs themselves, so using both would turn them
twice). Blink timing and the smile / brow / talking envelopes draw from the scene's
generator (as before this module existed, so the body motion of every scene is unchanged);
syllables and gaze draw from the per-person generator handed to :func:`animate_face`.

Angles: eye-in-head ``gaze`` (T, 2, 2) degrees per eye [left, right] x [yaw, pitch], yaw
towards the person's own left +, pitch up +. The eye bone rotation is
``rot_z(yaw) @ rot_x(-pitch)`` in anny's local-ref axes (canonical frame: x the person's
left, -y forward, z up, turned with the head), see :func:`eye_rotations`.
"""

from __future__ import annotations

import numpy as np

#: The anny bones that carry the gaze, in the order of ``gaze`` / ``eye_rotvec``.
EYE_BONES: tuple[str, str] = ("eye.L", "eye.R")
#: Eye-in-head limits (degrees) applied to the gaze: yaw (to own left +), pitch (up +).
EYE_LIMITS_DEG: dict[str, tuple[float, float]] = {"eye_yaw": (-30.0, 30.0), "eye_pitch": (-25.0, 20.0)}
#: Half the distance between the eye centres (metres), for vergence.
HALF_IPD_M = 0.031

#: Viseme -> (probability, jawOpen range at full loudness, other weights at full loudness).
VISEMES: dict[str, tuple[float, tuple[float, float], dict[str, float]]] = {
    "a": (0.25, (0.35, 0.55), {"mouthLowerDownLeft": 0.3, "mouthLowerDownRight": 0.3,
                               "mouthStretchLeft": 0.1, "mouthStretchRight": 0.1}),
    "e": (0.20, (0.20, 0.30), {"mouthStretchLeft": 0.35, "mouthStretchRight": 0.35,
                               "mouthUpperUpLeft": 0.15, "mouthUpperUpRight": 0.15}),
    "i": (0.13, (0.10, 0.18), {"mouthStretchLeft": 0.5, "mouthStretchRight": 0.5,
                               "mouthSmileLeft": 0.15, "mouthSmileRight": 0.15}),
    "o": (0.15, (0.25, 0.35), {"mouthFunnel": 0.5, "mouthPucker": 0.2}),
    "u": (0.08, (0.10, 0.18), {"mouthPucker": 0.6, "mouthFunnel": 0.3}),
    "m": (0.12, (0.04, 0.08), {"mouthPressLeft": 0.4, "mouthPressRight": 0.4, "mouthRollLower": 0.2,
                               "mouthClose": -1.0}),  # -1: mouthClose = the syllable's jawOpen (lips shut)
    "f": (0.07, (0.06, 0.10), {"mouthRollLower": 0.4, "mouthUpperUpLeft": 0.2, "mouthUpperUpRight": 0.2}),
}


def expression_track(rng: np.random.Generator, num_frames: int, fps: float, labels) -> tuple[np.ndarray, np.ndarray]:
    """(T, 52) expression weights with blinks, smiles and brow raises, and (T,) bool talking
    spans (filled with syllables by :func:`animate_face`). Draws from the scene's ``rng``."""
    e = np.zeros((num_frames, len(labels)))
    idx = {n: i for i, n in enumerate(labels)}
    t = 0.0
    while True:
        t += rng.uniform(2.0, 5.0)
        f0 = int(t * fps)
        if f0 >= num_frames:
            break
        for k in range(int(0.2 * fps)):
            if f0 + k < num_frames:
                w = np.sin(np.pi * k / (0.2 * fps))
                e[f0 + k, idx["eyeBlinkLeft"]] = w
                e[f0 + k, idx["eyeBlinkRight"]] = w
    times = np.arange(num_frames) / fps

    def env(freq):  # slow random envelope: a sum of a few sines with random phases
        ph = rng.uniform(0, 2 * np.pi, 3)
        return np.clip(sum(np.sin(2 * np.pi * freq * (k + 1) * 0.7 * times + ph[k]) for k in range(3)) / 3 + 0.1, 0, 1)

    smile = 0.7 * env(0.07)
    e[:, idx["mouthSmileLeft"]] = smile
    e[:, idx["mouthSmileRight"]] = smile
    e[:, idx["browInnerUp"]] = 0.5 * env(0.11)
    talking = env(0.05) > 0.35
    return e, talking


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) runs of True in a (T,) bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def speech_weights(rng: np.random.Generator, talking: np.ndarray, fps: float, labels) -> np.ndarray:
    """(T, 52) mouth weights of the syllables spoken in the ``talking`` spans (see module doc)."""
    T = len(talking)
    idx = {n: i for i, n in enumerate(labels)}
    out = np.zeros((T, len(labels)))
    names = list(VISEMES)
    probs = np.array([VISEMES[n][0] for n in names])
    probs = probs / probs.sum()
    for s, e in _spans(np.asarray(talking, dtype=bool)):
        t = s / fps + rng.uniform(0.0, 0.15)
        while True:
            gap = 1.0 / rng.uniform(3.5, 5.5)  # syllable spacing (s)
            width = 1.4 * gap  # neighbouring syllables overlap: the jaw never snaps shut
            if (t + width) * fps >= e:
                break
            if rng.random() < 0.12:  # a phrase pause
                t += rng.uniform(0.15, 0.45)
                continue
            v = names[int(rng.choice(len(names), p=probs))]
            _, (lo, hi), extra = VISEMES[v]
            loud = rng.uniform(0.6, 1.0)
            jaw = loud * rng.uniform(lo, hi)
            f0, f1 = t * fps, (t + width) * fps
            frames = np.arange(int(np.ceil(f0)), int(np.floor(f1)) + 1)
            frames = frames[(frames >= 0) & (frames < T)]
            pulse = np.sin(np.pi * (frames - f0) / (f1 - f0)) ** 2
            out[frames, idx["jawOpen"]] += jaw * pulse
            for name, w in extra.items():
                out[frames, idx[name]] += (jaw if w < 0 else loud * w) * pulse
            t += gap
    return out


def gaze_track(rng: np.random.Generator, num_frames: int, fps: float) -> np.ndarray:
    """(T, 2, 2) eye-in-head gaze, degrees, [left, right eye] x [yaw, pitch] (module doc)."""
    T = num_frames
    yaw_lo, yaw_hi = EYE_LIMITS_DEG["eye_yaw"]
    pit_lo, pit_hi = EYE_LIMITS_DEG["eye_pitch"]
    # fixations: (start frame, yaw, pitch, vergence half-angle) with saccades between
    fix = []
    t = 0.0
    while t * fps < T:
        yaw = float(np.clip(rng.normal(0.0, 10.0), -25.0, 25.0))
        pitch = float(np.clip(rng.normal(-2.0, 6.0), -20.0, 15.0))
        verge = float(np.degrees(np.arctan(HALF_IPD_M / rng.uniform(0.8, 3.0))))
        fix.append((t * fps, yaw, pitch, verge))
        t += rng.uniform(0.3, 2.0)
    frames = np.arange(T, dtype=np.float64)
    sacc = max(0.06 * fps, 1.0)  # saccade duration, frames
    cur = np.array(fix[0][1:])
    track = np.tile(cur, (T, 1))
    for f0, *target in fix[1:]:
        target = np.array(target)
        s = np.clip((frames - f0) / sacc, 0.0, 1.0)
        s = s * s * (3 - 2 * s)
        track = track + (target - cur)[None] * s[:, None]
        cur = target
    out = np.zeros((T, 2, 2))
    out[:, 0, 0] = np.clip(track[:, 0] - track[:, 2], yaw_lo, yaw_hi)  # left eye turns towards the nose
    out[:, 1, 0] = np.clip(track[:, 0] + track[:, 2], yaw_lo, yaw_hi)
    out[:, :, 1] = np.clip(track[:, 1:2], pit_lo, pit_hi)
    return out


def animate_face(ctrl, rng: np.random.Generator, fps: float, labels) -> None:
    """Add speech (in ``ctrl.talking``), smile-driven cheek squint and gaze to one person's
    controls in place, drawing from ``rng`` (that person's own generator). Weights end in
    [0, 1]."""
    idx = {n: i for i, n in enumerate(labels)}
    e = ctrl.expression
    talking = getattr(ctrl, "talking", None)
    if talking is not None:
        e += speech_weights(rng, talking, fps, labels)
    for side in ("Left", "Right"):
        e[:, idx[f"cheekSquint{side}"]] = np.maximum(e[:, idx[f"cheekSquint{side}"]],
                                                     0.4 * e[:, idx[f"mouthSmile{side}"]])
    np.clip(e, 0.0, 1.0, out=e)
    ctrl.gaze = gaze_track(rng, ctrl.num_frames, fps)


def eye_rotations(gaze_deg: np.ndarray) -> np.ndarray:
    """(..., 3, 3) local-ref rotations of the eye bones for (..., 2) [yaw, pitch] degrees
    (clamped to :data:`EYE_LIMITS_DEG`): ``rot_z(yaw) @ rot_x(-pitch)``, so the eye's forward
    axis (-y) turns to the person's left for yaw > 0 and up for pitch > 0."""
    from appliance.sim.motion import rot_x, rot_z

    g = np.asarray(gaze_deg, dtype=np.float64)
    yaw = np.radians(np.clip(g[..., 0], *EYE_LIMITS_DEG["eye_yaw"]))
    pitch = np.radians(np.clip(g[..., 1], *EYE_LIMITS_DEG["eye_pitch"]))
    return rot_z(yaw) @ rot_x(-pitch)


#: Expression weights that make up the jaw's rotation (:func:`jaw_rotvec`).
JAW_BLENDSHAPES = ("jawOpen", "jawLeft", "jawRight")


def jaw_rotvec(model, rest, expression: np.ndarray) -> np.ndarray:
    """(T, P, 3) jaw rotation equivalent to the jaw blendshapes, radians, anny local-ref axes
    of the head (canonical: x the person's left, y backward, z up; + about x opens the mouth).

    anny has no jaw bone: its jaw opens through blendshapes. This is the rotation about the
    SMPL-X-layout ``jaw`` joint (:mod:`appliance.skeletons.smplx_layout`, rest pose) that
    takes the direction to the neutral chin (face68 point 8) to the direction to the chin
    moved by ``jawOpen``, ``jawLeft`` and ``jawRight`` (``jawForward`` is a translation and
    is left out). ``expression``: (T, P, 52) weights; ``rest``: the P people's RestBody.
    """
    import torch

    from appliance.skeletons.face68 import face68_vertex_ids
    from appliance.skeletons.smplx_layout import JOINT_INDEX, smplx_regressor

    chin_id = int(face68_vertex_ids(model)[8])
    labels = list(model.expression_labels)
    k = [labels.index(n) for n in JAW_BLENDSHAPES]
    onehot = torch.zeros((len(k), len(labels)))
    onehot[torch.arange(len(k)), torch.as_tensor(k)] = 1.0
    d_chin = model.expression_offsets(onehot, torch.as_tensor([chin_id]))[:, 0].numpy().astype(np.float64)  # (3k, 3)
    reg = smplx_regressor(model)
    row = JOINT_INDEX["jaw"]
    pts = rest.points().numpy().astype(np.float64)  # (P, N, 3)
    w = reg.weights[row]
    pivot = (pts[:, reg.indices[row]] * w[None, :, None]).sum(1)  # (P, 3)
    r0 = pts[:, chin_id] - pivot  # (P, 3)
    ex = np.asarray(expression, dtype=np.float64)[..., k]  # (T, P, 3)
    r1 = r0[None] + ex @ d_chin  # (T, P, 3)
    r0b = np.broadcast_to(r0[None], r1.shape)
    cross = np.cross(r0b, r1)
    sin = np.linalg.norm(cross, axis=-1)
    cos = (r0b * r1).sum(-1)
    angle = np.arctan2(sin, cos)
    axis = cross / np.maximum(sin, 1e-12)[..., None]
    return (axis * angle[..., None]).astype(np.float32)
