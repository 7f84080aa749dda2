"""Decoded ``smplx`` stream frames as dataclasses (what :class:`appliance.client.StudioClient` yields).

Units and frames as on the wire (docs/smplx_stream.md): metres, world frame of the rig
calibration (z up), axis-angle radians, local joint rotations in SMPL-X joint order relative
to the backend's rest pose (anny: its A-pose). Arrays are numpy, read-only.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from appliance.bus.codec import decode
from appliance.fitting.stream import LABELS, PART_ORDER


@dataclass(frozen=True)
class Person:
    """One tracked person of a frame (shapes: docs/smplx_stream.md)."""

    id: int
    transl: np.ndarray            # (3,) metres, world: the root joint (pelvis)
    global_orient: np.ndarray     # (3,) axis-angle of the root, world
    body_pose: np.ndarray         # (21, 3) SMPL-X body joints 1..21
    jaw_pose: np.ndarray          # (3,)
    leye_pose: np.ndarray         # (3,)
    reye_pose: np.ndarray         # (3,)
    left_hand_pose: np.ndarray    # (15, 3) index, middle, pinky, ring, thumb; proximal first
    right_hand_pose: np.ndarray   # (15, 3)
    shape: np.ndarray             # (S,) the backend's shape (anny: 6 phenotype values in [0, 1])
    expression: np.ndarray        # (E,) expression weights (anny: 52 ARKit blendshapes, 0..1)
    confidence: np.ndarray        # (4,) body, left hand, right hand, face in [0, 1]; 0 = not seen
    joints: np.ndarray | None = None  # (55, 3) metres, world, when the studio publishes them

    @classmethod
    def from_record(cls, rec: dict) -> "Person":
        return cls(**{f.name: (int(rec[f.name]) if f.name == "id" else rec.get(f.name)) for f in fields(cls)})

    def record(self) -> dict:
        """The person as the wire's dict (what appliance.fitting.posing.Poser takes)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        if out["joints"] is None:
            del out["joints"]
        return out

    def part_confidence(self) -> dict[str, float]:
        return dict(zip(PART_ORDER, map(float, self.confidence)))


@dataclass(frozen=True)
class Frame:
    """One fitted frame: every tracked person at one capture time."""

    frame: int               # the cameras' trigger sequence number
    timestamp_ns: int        # capture time (studio host clock, ns)
    publish_ns: int          # when the studio published it (same clock)
    receive_ns: int          # when this client decoded it (this host's clock)
    rig: str
    backend: str             # "anny" (default) or "smplx"
    shape_labels: tuple[str, ...]
    expression_labels: tuple[str, ...]
    people: list[Person] = field(default_factory=list)
    epoch: int | None = None  # the tracking session the ids belong to; a change: ids started again

    @property
    def latency_ms(self) -> float:
        """Capture to arrival here (ms); meaningful when both hosts' clocks are synchronized."""
        return (self.receive_ns - self.timestamp_ns) / 1e6

    def person(self, track_id: int) -> Person | None:
        return next((p for p in self.people if p.id == track_id), None)

    def expressions(self, person: Person) -> dict[str, float]:
        """Expression name -> weight of one person (anny: ARKit names)."""
        return dict(zip(self.expression_labels, map(float, person.expression)))


def frame_from_body(body: dict, receive_ns: int) -> Frame:
    """A :class:`Frame` from a decoded ``smplx`` body (appliance.bus.codec.decode)."""
    return Frame(
        frame=int(body["frame"]), timestamp_ns=int(body["timestamp_ns"]), publish_ns=int(body["publish_ns"]),
        receive_ns=int(receive_ns), rig=body["rig"], backend=body["backend"],
        shape_labels=LABELS.get(body["shape_labels"], ()), expression_labels=LABELS.get(body["expression_labels"], ()),
        people=[Person.from_record(p) for p in body["people"]],
        epoch=int(body["epoch"]) if "epoch" in body else None,
    )


def decode_frame(payload: bytes, receive_ns: int) -> Frame:
    """Decode one ``smplx`` message; raises appliance.bus.schemas.MessageError (naming the
    field) for a malformed message or another schema version than this client reads."""
    return frame_from_body(decode(payload, "smplx"), receive_ns)
