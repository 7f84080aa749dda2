"""Tracks: stable person ids across frames (birth, continuation, death, joint hold).

A track stores the latest 3D estimate of a person (BODY25, world metres). It provides the
previous-frame skeletons for the temporal edges and takes the triangulated joints of the
person the solver attached to it. A new person becomes a track when it has at least
``birth_min_joints`` triangulated joints; a track is reported once it has been seen in
``birth_frames`` frames and dies after ``death_frames`` frames unseen. A joint that is not
triangulated in a frame is carried for up to ``hold_frames`` frames, moved with the mean
displacement of the person's triangulated joints, its confidence multiplied by
``hold_confidence`` per frame. Each track also keeps its bone lengths (joint to kinematic
parent, metres), used to place joints seen in one view only and to clamp the others: a
slowly adapting mean (bounded steps) of the clamped bones, except that over its first
``bone_birth_frames`` frames a bone that the median of its bones triangulated in >= 3 views
(before the clamp) contradicts by more than ``bone_birth_tolerance`` becomes that median.

A reported track that dies waits ``reid_frames`` frames among the absent tracks
(:mod:`appliance.association.reid`); a newcomer matching one by bone lengths and by where it
was last seen gets its id back, and is reported from that first frame.

All tracks live in arrays (T = number of tracks) so that a frame costs a handful of numpy
calls plus one compiled kernel.
"""

from __future__ import annotations

import warnings

import numpy as np
from numba import njit

from appliance.association.config import AssociationConfig
from appliance.association.reid import AbsentTracks, bone_lengths, floor_position
from appliance.skeletons import body25

NUM_JOINTS = body25.NUM_JOINTS
_NEVER = 1 << 30
_PARENTS = np.asarray(body25.PARENTS, np.int64)


@njit(cache=True)
def _absorb(joints, conf, age, hits, missed, bone, slot, X, C, multi, Xb, parents, hold_frames, hold_conf,
            bone_rate):
    """Update track ``slot`` with one person's joints X (25, 3) / confidences C (25,)."""
    J = X.shape[0]
    sx = 0.0
    sy = 0.0
    sz = 0.0
    ns = 0
    for j in range(J):
        if np.isfinite(X[j, 0]) and age[slot, j] == 0 and np.isfinite(joints[slot, j, 0]):
            sx += X[j, 0] - joints[slot, j, 0]
            sy += X[j, 1] - joints[slot, j, 1]
            sz += X[j, 2] - joints[slot, j, 2]
            ns += 1
    if ns > 0:
        sx /= ns
        sy /= ns
        sz /= ns
    for j in range(J):
        if np.isfinite(X[j, 0]):
            joints[slot, j, 0] = X[j, 0]
            joints[slot, j, 1] = X[j, 1]
            joints[slot, j, 2] = X[j, 2]
            conf[slot, j] = C[j]
            age[slot, j] = 0
        else:
            age[slot, j] += 1
            if age[slot, j] <= hold_frames and np.isfinite(joints[slot, j, 0]):
                joints[slot, j, 0] += sx
                joints[slot, j, 1] += sy
                joints[slot, j, 2] += sz
                conf[slot, j] *= hold_conf
            else:
                joints[slot, j, :] = np.nan
                conf[slot, j] = 0.0
    for j in range(J):
        p = parents[j]
        if p < 0 or not (multi[j] and multi[p]):
            continue
        dx = Xb[j, 0] - Xb[p, 0]
        dy = Xb[j, 1] - Xb[p, 1]
        dz = Xb[j, 2] - Xb[p, 2]
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        if np.isfinite(bone[slot, j]):
            step = min(max(length - bone[slot, j], -0.05), 0.05)  # robust: bounded steps
            bone[slot, j] += bone_rate * step
        else:
            bone[slot, j] = length
    hits[slot] += 1
    missed[slot] = 0


class Tracker:
    """Keeps the tracks of one Associator (arrays indexed by track slot)."""

    def __init__(self, config: AssociationConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        J = NUM_JOINTS
        self.ids = np.zeros(0, np.int64)
        self.joints = np.zeros((0, J, 3))
        self.conf = np.zeros((0, J))
        self.age = np.zeros((0, J), np.int64)
        self.hits = np.zeros(0, np.int64)
        self.missed = np.zeros(0, np.int64)
        self.bone = np.zeros((0, J))
        #: track id -> its first frames' bone lengths (bone_birth_frames)
        self.bone_history: dict[int, list[np.ndarray]] = {}
        self.next_id = 0
        #: tracks that died less than ``reid_frames`` frames ago (identity across absences)
        self.absent = AbsentTracks(J)

    def __len__(self) -> int:
        return len(self.ids)

    def previous(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, 25, 3) joints (metres) and (T, 25) validity for the temporal edges."""
        valid = (self.age <= self.config.hold_frames) & np.isfinite(self.joints[..., 0])
        return np.ascontiguousarray(np.where(valid[..., None], self.joints, 0.0)), valid

    def update(self, X: np.ndarray, C: np.ndarray, multi: np.ndarray, person_track: np.ndarray,
               alive: np.ndarray, X_bones: np.ndarray | None = None, X_raw: np.ndarray | None = None) -> np.ndarray:
        """Feed one frame's persons; returns person -> track id (P,), -1 where none.

        Args:
            X: (P, 25, 3) joints (NaN = none); C: (P, 25) confidences;
            multi: (P, 25) joint trusted for bone-length statistics;
            person_track: (P,) track slot (-1 = new person); alive: (P,);
            X_bones: joints for the bone-length statistics (default X).
            X_raw: the joints before any bone clamp (default X_bones): a track's first
                ``bone_birth_frames`` frames set its bone lengths to the median of their bones.
        """
        cfg = self.config
        if X_bones is None:
            X_bones = X
        T = len(self.ids)
        person_id = np.full(len(X), -1, np.int64)
        seen = np.zeros(T, np.bool_)
        n_ok = np.isfinite(X[..., 0]).sum(axis=1) if len(X) else np.zeros(0, np.int64)
        new = [q for q in range(len(X)) if alive[q] and person_track[q] < 0 and n_ok[q] >= cfg.birth_min_joints]
        if new:
            k = len(new)
            J = NUM_JOINTS
            ids = np.arange(self.next_id, self.next_id + k)
            bone = np.full((k, J), np.nan)
            hits = np.zeros(k, np.int64)
            back = self.absent.match(X[new], _PARENTS, cfg) if cfg.reid_frames > 0 else np.full(k, -1)
            if (back >= 0).any():
                rows = self.absent.take(back[back >= 0])
                ids[back >= 0] = rows["ids"]
                bone[back >= 0] = rows["bone"]
                hits[back >= 0] = rows["hits"]
                fresh = back < 0
                ids[fresh] = np.arange(self.next_id, self.next_id + int(fresh.sum()))
            self.next_id += int((back < 0).sum())
            self.ids = np.concatenate([self.ids, ids])
            self.joints = np.concatenate([self.joints, np.full((k, J, 3), np.nan)])
            self.conf = np.concatenate([self.conf, np.zeros((k, J))])
            self.age = np.concatenate([self.age, np.full((k, J), _NEVER, np.int64)])
            self.hits = np.concatenate([self.hits, hits])
            self.missed = np.concatenate([self.missed, np.zeros(k, np.int64)])
            self.bone = np.concatenate([self.bone, bone])
            seen = np.concatenate([seen, np.zeros(k, np.bool_)])
        slots = np.asarray(person_track, np.int64).copy()
        for i, q in enumerate(new):
            slots[q] = T + i
        for q in range(len(X)):
            s = slots[q]
            if not alive[q] or s < 0 or n_ok[q] == 0:
                continue
            young = self.hits[s] < cfg.bone_birth_frames
            _absorb(self.joints, self.conf, self.age, self.hits, self.missed, self.bone, s, X[q], C[q],
                    multi[q], X_bones[q], _PARENTS, cfg.hold_frames, cfg.hold_confidence, 0.1)
            if young:
                self._birth_bones(s, (X_bones if X_raw is None else X_raw)[q], multi[q])
            seen[s] = True
            person_id[q] = self.ids[s]
        self.absent.tick(cfg.reid_frames)
        unseen = ~seen
        if unseen.any():
            self.missed[unseen] += 1
            self.age[unseen] += 1
            self.conf[unseen] *= cfg.hold_confidence
            keep = self.missed <= cfg.death_frames
            if not keep.all():
                gone = ~keep & (self.hits >= cfg.birth_frames)  # reported tracks may come back
                if cfg.reid_frames > 0 and gone.any():
                    self.absent.add(self.ids[gone], self.bone[gone], floor_position(self.joints[gone]),
                                    self.missed[gone], self.hits[gone])
                for tid in self.ids[~keep]:
                    self.bone_history.pop(int(tid), None)
                for name in ("ids", "joints", "conf", "age", "hits", "missed", "bone"):
                    setattr(self, name, getattr(self, name)[keep])
                self.absent.forget_live(np.concatenate([self.ids, self.absent.ids]))
        return person_id

    def _birth_bones(self, slot: int, X: np.ndarray, multi: np.ndarray) -> None:
        """A young track's bone lengths that the median over its frames so far of the bones
        whose two joints were triangulated in >= 3 views (``X`` (25, 3) before any clamp)
        contradicts by more than ``bone_birth_tolerance`` become that median."""
        tid = int(self.ids[slot])
        lengths = np.where(multi & multi[np.maximum(_PARENTS, 0)], bone_lengths(X, _PARENTS), np.nan)
        hist = self.bone_history.setdefault(tid, [])
        hist.append(lengths)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)           # all-NaN bones stay NaN
            med = np.nanmedian(np.stack(hist), axis=0)
        cur = self.bone[slot]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(med) & ~(np.abs(med - cur) <= self.config.bone_birth_tolerance * cur)
        self.bone[slot, ok] = med[ok]
        if self.hits[slot] >= self.config.bone_birth_frames:
            del self.bone_history[tid]

    def set_fitted_bones(self, track_id: int, joints: np.ndarray) -> None:
        """Give a track the bone lengths of its fitted body model, from the model's BODY25
        joints (25, >=3) metres; they identify the person if the track is lost and comes back."""
        self.absent.set_fitted_bones(track_id, bone_lengths(np.asarray(joints, np.float64)[:, :3], _PARENTS))

    def reported_slots(self) -> np.ndarray:
        """(R,) int64 slots of the tracks seen this frame and old enough to report."""
        return np.nonzero((self.missed == 0) & (self.hits >= self.config.birth_frames))[0].astype(np.int64)

    def joints_of(self, slots: np.ndarray) -> np.ndarray:
        """(len(slots), 25, 4) x, y, z (metres), confidence of the given tracks (a copy;
        missing joints: NaN xyz, confidence 0)."""
        j = np.empty((len(slots), NUM_JOINTS, 4))
        j[:, :, :3] = self.joints[slots]
        j[:, :, 3] = self.conf[slots]
        missing = ~np.isfinite(j[:, :, 0])
        j[missing, :3] = np.nan
        j[missing, 3] = 0.0
        return j
