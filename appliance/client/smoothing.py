"""Client-side smoothing of the smplx stream for avatars: the One Euro filter.

The fitted stream follows the detections frame by frame, and so carries their noise: on the
synthetic studio the body's joints accelerate 4-5x as much as the true motion
(``accel_error_mm`` of ``appliance eval sim``), which an avatar seen close up shows as jitter.
A One Euro filter (Casiez, Roussel and Vogel, CHI 2012) is a low-pass filter whose cutoff
rises with the speed of the signal: strong smoothing when a joint is nearly still, little lag
when it moves fast. :class:`StreamSmoother` filters every person of an ``smplx`` body:

- ``transl`` (metres) and ``expression`` as vectors;
- ``global_orient``, ``body_pose``, ``jaw_pose``, eye and hand poses (axis-angle, radians) as
  unit quaternions per joint (kept in the hemisphere of the last output, filtered, normalized,
  back to axis-angle), so a rotation through pi never flips;
- ``shape`` and ``confidence`` pass through.

Each (epoch, id) has its own state; a person unseen for more than ``max_gap_s`` starts afresh,
and the time step is the messages' ``timestamp_ns`` (trigger time), so a dropped frame is a
longer step, not a jump. Settings: ``min_cutoff_hz`` (the cutoff of a still signal: lower is
smoother and lags more), ``beta`` (how fast the cutoff rises with speed, per metre / radian per
second), ``d_cutoff_hz`` (the cutoff of the speed estimate). Arrays in, arrays out: used by the
VMC bridge (``smoothing = true``) and by any client (``StreamSmoother().smooth(body)``).

A live filter lags; a recorded take can be smoothed without lag (:func:`smooth_take`: forward,
then backward over the output), which ``appliance export --smooth`` does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: the rotation fields of a person record (axis-angle, (..., 3))
ROTATIONS = ("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose",
             "right_hand_pose")
#: the fields filtered as plain vectors
VECTORS = ("transl", "expression")


def _alpha(cutoff_hz, dt: float):
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff_hz, dtype=np.float64))
    return 1.0 / (1.0 + tau / dt)


@dataclass
class OneEuroSettings:
    """See the module docstring. Defaults: a mild filter, chosen on the synthetic studio's
    recordings (docs/clients.md "Smoothing": what each setting costs and gains)."""

    min_cutoff_hz: float = 10.0
    beta: float = 1.0
    d_cutoff_hz: float = 1.0
    max_gap_s: float = 0.5


class OneEuro:
    """A One Euro filter of an (N, D) array: N signals of D components, one cutoff each (from
    the norm of its D-component speed)."""

    def __init__(self, settings: OneEuroSettings):
        self.s = settings
        self.x: np.ndarray | None = None
        self.dx: np.ndarray | None = None

    def __call__(self, x: np.ndarray, dt: float) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self.x is None or dt <= 0:
            self.x, self.dx = x.copy(), np.zeros_like(x)
            return self.x.copy()
        dx = (x - self.x) / dt
        self.dx = self.dx + _alpha(self.s.d_cutoff_hz, dt) * (dx - self.dx)
        speed = np.linalg.norm(self.dx, axis=-1, keepdims=True)
        a = _alpha(self.s.min_cutoff_hz + self.s.beta * speed, dt)
        self.x = self.x + a * (x - self.x)
        return self.x.copy()


def quats_of(rotvecs: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle (radians) -> (N, 4) unit quaternions (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_quat()


def rotvecs_of(quats: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (x, y, z, w) -> (N, 3) axis-angle (radians)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(quats).as_rotvec()


class PersonSmoother:
    """The filters of one tracked person (every field of :data:`ROTATIONS` and :data:`VECTORS`)."""

    def __init__(self, settings: OneEuroSettings):
        self.s = settings
        self.filters: dict[str, OneEuro] = {}
        self.last_q: dict[str, np.ndarray] = {}
        self.t_ns: int | None = None

    def smooth(self, person: dict, t_ns: int) -> dict:
        dt = 0.0 if self.t_ns is None else (t_ns - self.t_ns) * 1e-9
        if dt > self.s.max_gap_s or dt < 0:
            self.filters.clear()
            self.last_q.clear()
            dt = 0.0
        self.t_ns = t_ns
        out = dict(person)
        for name in VECTORS + ROTATIONS:
            if name not in person:
                continue
            value = np.asarray(person[name])
            f = self.filters.setdefault(name, OneEuro(self.s))
            if name in VECTORS:
                out[name] = f(value.reshape(1, -1), dt).reshape(value.shape).astype(value.dtype)
                continue
            q = quats_of(value.astype(np.float64))
            last = self.last_q.get(name)
            if last is not None:                       # the hemisphere of the last output
                q[np.sum(q * last, axis=1) < 0] *= -1.0
            fq = f(q, dt)
            fq /= np.maximum(np.linalg.norm(fq, axis=1, keepdims=True), 1e-12)
            self.last_q[name] = fq
            out[name] = rotvecs_of(fq).reshape(value.shape).astype(value.dtype)
        return out


class StreamSmoother:
    """One Euro smoothing of an ``smplx`` stream, person by person (module docstring)."""

    def __init__(self, settings: OneEuroSettings | None = None):
        self.s = settings or OneEuroSettings()
        self.people: dict[tuple, PersonSmoother] = {}

    def smooth(self, body: dict) -> dict:
        """A copy of ``body`` (an ``smplx`` message body) with every person smoothed."""
        t = int(body["timestamp_ns"])
        epoch = body.get("epoch")
        people = []
        for p in body["people"]:
            key = (epoch, int(p["id"]))
            people.append(self.people.setdefault(key, PersonSmoother(self.s)).smooth(p, t))
        # forget people gone for longer than the gap (their next frame starts afresh anyway)
        gone = [k for k, ps in self.people.items() if ps.t_ns is not None and (t - ps.t_ns) * 1e-9 > self.s.max_gap_s]
        for k in gone:
            del self.people[k]
        return dict(body, people=people)


#: the offline (zero-phase) smoothing's default cutoff (Hz): on the synthetic studio it takes the
#: jitter down by ~40 % at an unchanged MPJPE (docs/clients.md "Smoothing")
TAKE_CUTOFF_HZ = 20.0


def smooth_take(records: list, timestamps_ns: list[int], min_cutoff_hz: float = TAKE_CUTOFF_HZ) -> list:
    """One person's records of a recorded take (None where they were not tracked), smoothed with
    no lag: the One Euro filter (``beta`` 0) run forward, then backward over its output on a
    reversed clock, so the two lags cancel. Posed joints a record carries (``joints``) are
    dropped: they belong to the unsmoothed pose."""
    settings = OneEuroSettings(min_cutoff_hz=min_cutoff_hz, beta=0.0)
    out = list(records)
    forward = PersonSmoother(settings)
    for i, (r, t) in enumerate(zip(records, timestamps_ns)):
        if r is not None:
            out[i] = forward.smooth(r, int(t))
    backward = PersonSmoother(settings)
    end = max((int(t) for t in timestamps_ns), default=0)
    for i in reversed(range(len(out))):
        if out[i] is not None:
            rec = backward.smooth(out[i], end - int(timestamps_ns[i]))
            rec.pop("joints", None)
            out[i] = rec
    return out


def smooth_bodies(bodies: list[dict], min_cutoff_hz: float = TAKE_CUTOFF_HZ) -> list[dict]:
    """:func:`smooth_take` for every person of a recorded stream (``smplx`` bodies in capture
    order): each (epoch, id) smoothed over its own frames; the bodies come back in order."""
    tracks: dict[tuple, list[tuple[int, int]]] = {}     # person -> [(body index, person index)]
    for b, body in enumerate(bodies):
        for k, p in enumerate(body["people"]):
            tracks.setdefault((body.get("epoch"), int(p["id"])), []).append((b, k))
    people = [list(body["people"]) for body in bodies]
    for where in tracks.values():
        recs = smooth_take([bodies[b]["people"][k] for b, k in where],
                           [int(bodies[b]["timestamp_ns"]) for b, _ in where], min_cutoff_hz)
        for (b, k), rec in zip(where, recs):
            people[b][k] = rec
    return [dict(body, people=p) for body, p in zip(bodies, people)]
