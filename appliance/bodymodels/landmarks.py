"""Sparse landmark regressors over a body model's skinnable points.

A landmark is a fixed convex combination of "points": mesh vertices (indices 0..V-1) and
bone heads (index V + bone). Because every point is skinned, a landmark follows the posed
mesh exactly: a vertex landmark stays on the surface, a bone-head landmark is the joint
centre. One :class:`LandmarkRegressor` holds K landmarks as padded (K, S) index/weight
arrays; :meth:`apply` maps (..., N_points, 3) posed points to (..., K, 3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class LandmarkRegressor:
    names: tuple[str, ...]
    #: (K, S) int64 point indices (vertices, then V + bone for bone heads), padded with 0.
    indices: np.ndarray
    #: (K, S) float32 weights, rows sum to 1, padding has weight 0.
    weights: np.ndarray

    @classmethod
    def from_terms(cls, names: Sequence[str], terms: Sequence[Sequence[tuple[int, float]]]) -> "LandmarkRegressor":
        """Build from, per landmark, a list of (point index, weight); weights are normalised."""
        if len(names) != len(terms):
            raise ValueError(f"{len(names)} names but {len(terms)} landmark definitions")
        width = max(len(t) for t in terms)
        idx = np.zeros((len(terms), width), dtype=np.int64)
        w = np.zeros((len(terms), width), dtype=np.float32)
        for k, t in enumerate(terms):
            if not t:
                raise ValueError(f"landmark {names[k]!r} has no points")
            ii = np.array([p for p, _ in t], dtype=np.int64)
            ww = np.array([x for _, x in t], dtype=np.float64)
            if ww.sum() <= 0:
                raise ValueError(f"landmark {names[k]!r} has non-positive total weight")
            idx[k, : len(t)] = ii
            w[k, : len(t)] = (ww / ww.sum()).astype(np.float32)
        return cls(tuple(names), idx, w)

    @property
    def point_indices(self) -> np.ndarray:
        """Sorted unique point indices this regressor reads."""
        return np.unique(self.indices[self.weights > 0])

    def apply(self, points: np.ndarray, point_ids: np.ndarray | None = None) -> np.ndarray:
        """(..., K, 3) landmarks from (..., N, 3) points. ``point_ids`` (N,) gives the global
        point index of each row of ``points`` when only a subset of the points was posed."""
        idx = self.indices
        if point_ids is not None:
            point_ids = np.asarray(point_ids, dtype=np.int64)
            lookup = np.full(int(max(point_ids.max(), idx.max())) + 1, -1, dtype=np.int64)
            lookup[point_ids] = np.arange(len(point_ids))
            idx = np.where(self.weights > 0, lookup[idx], 0)
            if (idx < 0).any():
                raise ValueError("a point needed by a landmark was not posed")
        gathered = points[..., idx, :]  # (..., K, S, 3)
        return np.einsum("...ksd,ks->...kd", gathered, self.weights).astype(np.float32)


def concat(regs: Sequence[LandmarkRegressor]) -> LandmarkRegressor:
    """One regressor with the landmarks of several, in order."""
    width = max(r.indices.shape[1] for r in regs)
    names: list[str] = []
    idx, w = [], []
    for r in regs:
        pad = width - r.indices.shape[1]
        idx.append(np.pad(r.indices, ((0, 0), (0, pad))))
        w.append(np.pad(r.weights, ((0, 0), (0, pad))))
        names.extend(r.names)
    return LandmarkRegressor(tuple(names), np.concatenate(idx), np.concatenate(w))
