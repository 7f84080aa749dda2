"""Tracks: stable person ids across frames (birth, continuation, death, joint hold).

A track stores the latest 3D estimate of a person (BODY25, world metres). It provides the
previous-frame skeletons for the temporal edges and takes the triangulated joints of the
person the solver attached to it. A new person becomes a track when it has at least
``birth_min_joints`` triangulated joints; a track is reported once it has been seen in
``birth_frames`` frames and dies after ``death_frames`` frames unseen. A joint that is not
triangulated in a frame is carried for up to ``hold_frames`` frames, moved with the mean
displacement of the person's triangulated joints, its confidence multiplied by
``hold_confidence`` per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from appliance.association.config import AssociationConfig

NUM_JOINTS = 25
_NEVER = 1 << 30


@dataclass
class Track:
    """One tracked person.

    Attributes:
        id: stable track id (never reused within one Associator).
        joints: (25, 3) latest estimate per joint, world metres (NaN = never seen).
        conf: (25,) confidence in [0, 1] of ``joints``.
        age: (25,) frames since the joint was last triangulated (0 = this frame).
        hits: frames in which the person was seen.
        missed: consecutive frames unseen.
    """

    id: int
    joints: np.ndarray
    conf: np.ndarray
    age: np.ndarray = field(default_factory=lambda: np.full(NUM_JOINTS, _NEVER, np.int64))
    hits: int = 0
    missed: int = 0


class Tracker:
    """Keeps the tracks of one Associator."""

    def __init__(self, config: AssociationConfig):
        self.config = config
        self.tracks: list[Track] = []
        self.next_id = 0

    def reset(self) -> None:
        self.tracks = []
        self.next_id = 0

    def previous(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, 25, 3) joints and (T, 25) validity for the temporal edges."""
        T = len(self.tracks)
        joints = np.zeros((T, NUM_JOINTS, 3))
        valid = np.zeros((T, NUM_JOINTS), np.bool_)
        for i, tr in enumerate(self.tracks):
            ok = (tr.age <= self.config.hold_frames) & np.isfinite(tr.joints[:, 0])
            joints[i] = np.where(ok[:, None], tr.joints, 0.0)
            valid[i] = ok
        return joints, valid

    def update(self, X: np.ndarray, conf: np.ndarray, person_track: np.ndarray, alive: np.ndarray
               ) -> tuple[list[Track], np.ndarray]:
        """Feed one frame's triangulated persons.

        Args:
            X: (P, 25, 3) joints (NaN = not triangulated); conf: (P, 25).
            person_track: (P,) track slot of each person (-1 = new); alive: (P,).

        Returns:
            (tracks to report this frame, person -> track id (P,), -1 where none).
        """
        cfg = self.config
        T = len(self.tracks)
        seen = np.zeros(T, np.bool_)
        person_id = np.full(len(X), -1, np.int64)
        born: list[Track] = []
        for q in range(len(X)):
            if not alive[q]:
                continue
            ok = np.isfinite(X[q, :, 0])
            n_ok = int(ok.sum())
            slot = int(person_track[q])
            if slot >= 0:
                if n_ok == 0:
                    continue
                tr = self.tracks[slot]
                self._absorb(tr, X[q], conf[q], ok)
                seen[slot] = True
                person_id[q] = tr.id
            elif n_ok >= cfg.birth_min_joints:
                tr = Track(id=self.next_id, joints=np.full((NUM_JOINTS, 3), np.nan), conf=np.zeros(NUM_JOINTS))
                self.next_id += 1
                self._absorb(tr, X[q], conf[q], ok)
                born.append(tr)
                person_id[q] = tr.id
        kept: list[Track] = []
        for slot, tr in enumerate(self.tracks):
            if not seen[slot]:
                tr.missed += 1
                tr.age += 1
                tr.conf = tr.conf * cfg.hold_confidence
                if tr.missed > cfg.death_frames:
                    continue
            kept.append(tr)
        self.tracks = kept + born
        report = [tr for tr in self.tracks if tr.missed == 0 and tr.hits >= cfg.birth_frames]
        return report, person_id

    def _absorb(self, tr: Track, X: np.ndarray, conf: np.ndarray, ok: np.ndarray) -> None:
        cfg = self.config
        held = ~ok & (tr.age < cfg.hold_frames) & np.isfinite(tr.joints[:, 0])
        if held.any():
            common = ok & (tr.age == 0)
            shift = (X[common] - tr.joints[common]).mean(axis=0) if common.any() else np.zeros(3)
            tr.joints[held] += shift
            tr.conf[held] *= cfg.hold_confidence
        drop = ~ok & ~held
        tr.joints[drop] = np.nan
        tr.conf[drop] = 0.0
        tr.joints[ok] = X[ok]
        tr.conf[ok] = conf[ok]
        tr.age[ok] = 0
        tr.age[~ok] += 1
        tr.hits += 1
        tr.missed = 0

    def output_joints(self, tr: Track) -> np.ndarray:
        """(25, 4) x, y, z, confidence for a reported track (NaN xyz + conf 0 = missing)."""
        out = np.empty((NUM_JOINTS, 4))
        out[:, :3] = tr.joints
        out[:, 3] = tr.conf
        missing = ~np.isfinite(tr.joints[:, 0])
        out[missing, :3] = np.nan
        out[missing, 3] = 0.0
        return out
