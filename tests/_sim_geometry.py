"""Geometry helpers shared by the body-model / motion / scene tests (not a test module)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def vertex_normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.zeros_like(v, dtype=np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def penetration_depth(va: np.ndarray, vb: np.ndarray, faces: np.ndarray, radius: float = 0.02) -> float:
    """How deep (m) vertices of body A sit behind body B's surface (0 = outside): for each A
    vertex within ``radius`` of B, the signed distance along B's normal at the nearest B
    vertex (a local signed-distance estimate)."""
    nb = vertex_normals(vb, faces)
    d, j = cKDTree(vb).query(va, distance_upper_bound=radius)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0
    s = ((va[ok] - vb[j[ok]]) * nb[j[ok]]).sum(1)
    return float(max(0.0, -s.min()))


def min_distance(va: np.ndarray, vb: np.ndarray) -> float:
    return float(cKDTree(vb).query(va)[0].min())
