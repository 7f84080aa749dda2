"""Poses between the stream's frames, for avatars drawn faster than the stream runs.

The ``smplx`` stream comes at the rate the studio fits (15-30 Hz live; a few Hz with the real
networks on a CPU); a VR avatar is drawn at 72-120 Hz and steps at each new frame unless the
poses in between are made. :func:`blend` makes a person record between two: translation and
expression linearly, every joint rotation by quaternion slerp (the shorter way), shape from the
later one. :class:`PoseTimeline` keeps each person's last two frames and answers, for a time
between them, the blended person -- a playback clock ``delay_s`` behind the newest frame's
capture time (its ``timestamp_ns`` plus the time since it arrived), so with a delay of about one
frame period the avatar moves smoothly at the cost of that much latency; past the newest frame
the pose holds (no extrapolation). Arrays in, arrays out: used by the VMC bridge
(``send_hz``) and by any client.
"""

from __future__ import annotations

import time

import numpy as np

from appliance.client.smoothing import ROTATIONS, VECTORS, quats_of, rotvecs_of


def _slerp(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
    """(N, 4) unit quaternions: the slerp at ``w`` of each row, the shorter way."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot).clip(-1.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    near = s < 1e-6
    a = np.where(near, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(near, 1.0, s))
    b = np.where(near, w, np.sin(w * theta) / np.where(near, 1.0, s))
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def blend(a: dict, b: dict, w: float) -> dict:
    """The person record ``w`` of the way from ``a`` to ``b`` (0: a, 1: b); fields not blended
    (id, shape, confidence, ...) come from ``b``."""
    w = float(np.clip(w, 0.0, 1.0))
    out = dict(b)
    for name in VECTORS:
        if name in a and name in b:
            va, vb = np.asarray(a[name], np.float64), np.asarray(b[name], np.float64)
            out[name] = ((1.0 - w) * va + w * vb).astype(np.asarray(b[name]).dtype)
    for name in ROTATIONS:
        if name in a and name in b:
            vb = np.asarray(b[name])
            q = _slerp(quats_of(np.asarray(a[name], np.float64)), quats_of(vb.astype(np.float64)), w)
            out[name] = rotvecs_of(q).reshape(vb.shape).astype(vb.dtype)
    return out


class PoseTimeline:
    """The last two frames of the stream and the people between them (module docstring).

    ``delay_s``: how far behind the newest frame's capture time the playback clock runs
    (seconds; about one frame period interpolates, 0 shows the newest pose as it comes)."""

    def __init__(self, delay_s: float = 0.07):
        self.delay_s = float(delay_s)
        self.frames: list[tuple[int, float, dict]] = []   # (capture ns, arrival monotonic s, body)

    def add(self, body: dict, arrival_s: float | None = None) -> None:
        """A received ``smplx`` body (arrival: time.monotonic() when it came, default now)."""
        t = int(body["timestamp_ns"])
        if self.frames and t <= self.frames[-1][0]:
            if body.get("epoch") == self.frames[-1][2].get("epoch"):
                return                     # late or repeated: the timeline only moves forward
            self.frames = []               # the ids (and the numbering) started again
        self.frames = (self.frames + [(t, time.monotonic() if arrival_s is None else arrival_s, body)])[-2:]

    def playback_ns(self, now_s: float | None = None) -> int | None:
        """The capture time (ns) shown now: the newest frame's, plus the time since it came,
        minus ``delay_s``; None before any frame."""
        if not self.frames:
            return None
        t, arrived, _ = self.frames[-1]
        now = time.monotonic() if now_s is None else now_s
        return t + int(1e9 * (now - arrived - self.delay_s))

    def people(self, now_s: float | None = None) -> tuple[list[dict], dict | None]:
        """(the people at the playback time, the newest body or None): each person of the newest
        frame, blended with the same id of the frame before while the playback time is between
        the two; people only in the newest frame as they are."""
        t = self.playback_ns(now_s)
        if t is None:
            return [], None
        t1, _, newest = self.frames[-1]
        if len(self.frames) < 2 or t >= t1:
            return list(newest["people"]), newest
        t0, _, before = self.frames[0]
        w = (t - t0) / max(t1 - t0, 1)
        old = {int(p["id"]): p for p in before["people"]}
        return [blend(old[int(p["id"])], p, w) if int(p["id"]) in old else p for p in newest["people"]], newest
