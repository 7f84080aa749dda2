"""Identity across absences: tracks that died wait here, and a newcomer who matches one gets its id.

A reported track that has been unseen for more than ``death_frames`` frames leaves the live
tracks (:class:`appliance.association.tracking.Tracker`) and becomes *absent*: its id, its
bone lengths (joint to kinematic parent, metres: the running mean of the track, or the fitted
body model's where the fitting reported one, :meth:`AbsentTracks.set_fitted_bones`), where it
was last seen (mean of its joints, world metres, floor plane x, y) and how many frames ago.
It stays absent for up to ``reid_frames`` frames (90 = 3 s at 30 fps).

A newcomer (a person the solver attached to no live track) is compared with every absent
track:

- bones: the median, over the torso, shoulder, arm and leg bones both have
  (:data:`REID_BONES`, at least ``reid_min_bones``), of ``|l_new - l_absent| / l_absent``;
  above ``reid_bone_tolerance`` there is no match;
- place: the floor distance from where the track was last seen; no match beyond
  ``reid_distance_m + reid_speed_m_per_frame * frames absent``.

The cost ``bone / reid_bone_tolerance + distance / gate`` is assigned one-to-one (Hungarian)
over the pairs that pass both gates; a matched newcomer takes the absent track's id, bone
lengths and hit count, so it is reported from the frame it comes back in.

Arrays only (A = number of absent tracks); no bus, no fitting import.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.optimize import linear_sum_assignment

#: Cost given to a gated-out pair in the assignment (never chosen).
_NO_MATCH = 1e6
#: The bones compared (named by their child joint, BODY25): the torso, shoulders, arms and
#: legs, 0.15-0.5 m long; face and foot bones are too short to measure in one frame.
REID_BONES = ("neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
              "r_knee", "r_ankle", "l_knee", "l_ankle")


def bone_lengths(X: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(..., J) length (metres) of the bone joint -> parent of joints X (..., J, 3); NaN where
    either end is missing and at the root."""
    X = np.asarray(X, np.float64)
    par = np.maximum(parents, 0)
    d = np.linalg.norm(X - X[..., par, :], axis=-1)
    d[..., parents < 0] = np.nan
    return d


def floor_position(X: np.ndarray) -> np.ndarray:
    """(..., 2) mean x, y (metres, world floor plane) of the finite joints of X (..., J, 3)."""
    X = np.asarray(X, np.float64)
    ok = np.isfinite(X[..., 0])
    n = np.maximum(ok.sum(axis=-1), 1)
    xy = np.where(ok[..., None], X[..., :2], 0.0).sum(axis=-2) / n[..., None]
    return np.where((ok.sum(axis=-1) > 0)[..., None], xy, np.nan)


class AbsentTracks:
    """The absent tracks of one Tracker (arrays indexed by absent slot).

    Attributes:
        ids: (A,) int64 track ids; bone: (A, J) running bone lengths (metres, NaN unknown);
        fitted_bone: (A, J) bone lengths of the fitted body model (metres, NaN unknown);
        where: (A, 2) last seen floor position (metres, world); gap: (A,) frames since
        last seen; hits: (A,) frames the track had been seen in.
    """

    def __init__(self, num_joints: int):
        self.J = int(num_joints)
        self.ids = np.zeros(0, np.int64)
        self.bone = np.zeros((0, self.J))
        self.fitted_bone = np.zeros((0, self.J))
        self.where = np.zeros((0, 2))
        self.gap = np.zeros(0, np.int64)
        self.hits = np.zeros(0, np.int64)
        #: track id -> (J,) fitted bone lengths (metres) of tracks that are live now
        self._fitted_live: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.ids)

    def set_fitted_bones(self, track_id: int, bones: np.ndarray) -> None:
        """Record the fitted body model's bone lengths (J,) metres for a track (live or absent)."""
        bones = np.asarray(bones, np.float64).reshape(self.J)
        self._fitted_live[int(track_id)] = bones.copy()
        hit = np.nonzero(self.ids == int(track_id))[0]
        if len(hit):
            self.fitted_bone[hit[0]] = bones

    def add(self, ids, bone, where, missed, hits) -> None:
        """Tracks leaving the live set: ids (k,), bone (k, J), where (k, 2), missed (k,), hits (k,)."""
        ids = np.asarray(ids, np.int64)
        if not len(ids):
            return
        fitted = np.stack([self._fitted_live.pop(int(i), np.full(self.J, np.nan)) for i in ids])
        self.ids = np.concatenate([self.ids, ids])
        self.bone = np.concatenate([self.bone, np.asarray(bone, np.float64).reshape(-1, self.J)])
        self.fitted_bone = np.concatenate([self.fitted_bone, fitted])
        self.where = np.concatenate([self.where, np.asarray(where, np.float64).reshape(-1, 2)])
        self.gap = np.concatenate([self.gap, np.asarray(missed, np.int64)])
        self.hits = np.concatenate([self.hits, np.asarray(hits, np.int64)])

    def forget_live(self, keep_ids) -> None:
        """Drop fitted bones of tracks that are neither live (``keep_ids``) nor absent."""
        keep = set(int(i) for i in keep_ids)
        for i in [i for i in self._fitted_live if i not in keep]:
            del self._fitted_live[i]

    def tick(self, max_frames: int) -> None:
        """One frame passed: gaps grow; tracks absent longer than ``max_frames`` are forgotten."""
        self.gap += 1
        self._keep(self.gap <= max_frames)

    def _keep(self, keep: np.ndarray) -> None:
        for name in ("ids", "bone", "fitted_bone", "where", "gap", "hits"):
            setattr(self, name, getattr(self, name)[keep])

    def take(self, slots) -> dict:
        """Remove absent slots and return their rows ({name: array}); their fitted bones go
        back to the live record."""
        slots = np.asarray(slots, np.int64)
        rows = {name: getattr(self, name)[slots].copy() for name in ("ids", "bone", "fitted_bone", "hits")}
        for i, fb in zip(rows["ids"], rows["fitted_bone"]):
            if np.isfinite(fb).any():
                self._fitted_live[int(i)] = fb.copy()
        keep = np.ones(len(self.ids), np.bool_)
        keep[slots] = False
        self._keep(keep)
        return rows

    def reference_bones(self) -> np.ndarray:
        """(A, J) bone lengths to compare with: the fitted model's where known, else the running mean."""
        return np.where(np.isfinite(self.fitted_bone), self.fitted_bone, self.bone)

    def match(self, X: np.ndarray, parents: np.ndarray, cfg) -> np.ndarray:
        """Absent slot (or -1) for each newcomer.

        Args:
            X: (N, J, 3) newcomers' triangulated joints (metres, world; NaN = none).
            parents: (J,) kinematic parent of each joint (-1 at the root).
            cfg: :class:`~appliance.association.config.AssociationConfig` (``reid_*`` keys).
        """
        N = len(X)
        out = np.full(N, -1, np.int64)
        if N == 0 or len(self.ids) == 0:
            return out
        cost = self.costs(X, parents, cfg)
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] < _NO_MATCH
        out[rows[ok]] = cols[ok]
        return out

    def costs(self, X: np.ndarray, parents: np.ndarray, cfg) -> np.ndarray:
        """(N, A) matching costs (``_NO_MATCH`` where a gate fails); see the module docstring."""
        from appliance.skeletons.body25 import JOINT_INDEX

        keep = [JOINT_INDEX[n] for n in REID_BONES]
        new_bone = bone_lengths(X, parents)[:, keep]               # (N, B)
        ref = self.reference_bones()[:, keep]                      # (A, B)
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = np.abs(new_bone[:, None] - ref[None]) / ref[None]  # (N, A, J)
        common = np.isfinite(rel)
        n_common = common.sum(axis=2)
        with warnings.catch_warnings():  # all-NaN rows (no common bone) are gated out below
            warnings.simplefilter("ignore", RuntimeWarning)
            bone = np.nanmedian(np.where(common, rel, np.nan), axis=2)
        pos = floor_position(X)                                    # (N, 2)
        dist = np.linalg.norm(pos[:, None] - self.where[None], axis=2)
        gate = cfg.reid_distance_m + cfg.reid_speed_m_per_frame * self.gap[None].astype(np.float64)
        ok = (n_common >= cfg.reid_min_bones) & (bone <= cfg.reid_bone_tolerance) & (dist <= gate)
        cost = np.where(ok, np.nan_to_num(bone) / cfg.reid_bone_tolerance + np.nan_to_num(dist) / gate, _NO_MATCH)
        return cost
