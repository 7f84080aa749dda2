"""Graph construction for 4D association: joint rays, cross-view, temporal and limb edges.

Node layout (shared with :mod:`appliance.association.solver`): all 2D joint candidates of
one frame in one flat array, ordered view-major, then joint, then candidate:
``node = off[v, j] + c`` for candidate ``c`` of joint ``j`` in view ``v`` (``cnt[v, j]``
candidates). Rays are unit directions in the **world** frame (metres), starting at the
camera centre ``centers[v]``.

Edge weights (all in [0, 1], -1 = no edge):

- cross-view (epipolar) edge between candidates of the same joint in two views:
  ``1 - d / max_epi_dist`` with ``d`` the ray-to-ray distance in metres;
- temporal edge between a tracked 3D joint and a candidate: ``1 - d / max_temp_dist``
  with ``d`` the point-to-ray distance;
- parsing edge: the PAF score raised to ``paf_power`` (kept in the flat PAF buffer).

Cross-view and parsing edges share one dense (N, N) matrix ``E`` (see
:func:`edge_matrix`); 0 = no edge.
"""

from __future__ import annotations

import numpy as np
from numba import njit


#: Fixed-point iterations of the lens undistortion (as Camera.undistort_normalized).
UNDISTORT_ITERATIONS = 8


@njit(cache=True)
def prepare_nodes(uv, cnt, paf_raw, paf_sizes, paf_power, Kinv, R, distorted, dist):
    """Flat node layout, normalized coordinates, world rays and powered PAF scores.

    Args:
        uv: (N, 3) pixels + score of all candidates, view-major then joint.
        cnt: (V, J) candidate counts. paf_raw: all PAF matrices raveled back to back
        (view-major, pair order); paf_sizes: (V * P,) their sizes.
        Kinv: (V, 3, 3) inverse intrinsics; R: (V, 3, 3) rotations.
        distorted: (V,) bool; dist: (V, 5) OpenCV k1, k2, p1, p2, k3 of each camera, inverted
        for the distorted views by the fixed-point iteration of
        :meth:`appliance.geometry.Camera.undistort_normalized` (same formulas, compiled).

    Returns:
        off (V, J), node_view (N,), node_joint (N,), rays (N, 3) unit world directions,
        paf_flat (raw ** paf_power, negatives clipped to 0), paf_off (V, P).
    """
    V, J = cnt.shape
    N = uv.shape[0]
    off = np.empty((V, J), np.int64)
    node_view = np.empty(N, np.int64)
    node_joint = np.empty(N, np.int64)
    k = 0
    for v in range(V):
        for j in range(J):
            off[v, j] = k
            for c in range(cnt[v, j]):
                node_view[k] = v
                node_joint[k] = j
                k += 1
    rays = np.empty((N, 3))
    for i in range(N):
        v = node_view[i]
        x = Kinv[v, 0, 0] * uv[i, 0] + Kinv[v, 0, 1] * uv[i, 1] + Kinv[v, 0, 2]
        y = Kinv[v, 1, 0] * uv[i, 0] + Kinv[v, 1, 1] * uv[i, 1] + Kinv[v, 1, 2]
        if distorted[v]:
            k1, k2, p1, p2, k3 = dist[v, 0], dist[v, 1], dist[v, 2], dist[v, 3], dist[v, 4]
            xd, yd = x, y
            for _ in range(UNDISTORT_ITERATIONS):
                r2 = x * x + y * y
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
                dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
                x, y = (xd - dx) / radial, (yd - dy) / radial
        dx = R[v, 0, 0] * x + R[v, 1, 0] * y + R[v, 2, 0]
        dy = R[v, 0, 1] * x + R[v, 1, 1] * y + R[v, 2, 1]
        dz = R[v, 0, 2] * x + R[v, 1, 2] * y + R[v, 2, 2]
        sc = 1.0 / np.sqrt(dx * dx + dy * dy + dz * dz)
        rays[i, 0] = dx * sc
        rays[i, 1] = dy * sc
        rays[i, 2] = dz * sc
    P = paf_sizes.shape[0] // V
    paf_off = np.empty((V, P), np.int64)
    k = 0
    for v in range(V):
        for p in range(P):
            paf_off[v, p] = k
            k += paf_sizes[v * P + p]
    paf_flat = np.empty(paf_raw.shape[0])
    for i in range(paf_raw.shape[0]):
        x = paf_raw[i]
        paf_flat[i] = x ** paf_power if x > 0.0 else 0.0
    return off, node_view, node_joint, rays, paf_flat, paf_off


@njit(cache=True, inline="always")
def _line_line_dist(c1, d1, c2, d2):
    """Distance (metres) between the lines c1 + s d1 and c2 + s d2 (unit directions)."""
    nx = d1[1] * d2[2] - d1[2] * d2[1]
    ny = d1[2] * d2[0] - d1[0] * d2[2]
    nz = d1[0] * d2[1] - d1[1] * d2[0]
    nn = np.sqrt(nx * nx + ny * ny + nz * nz)
    wx = c1[0] - c2[0]
    wy = c1[1] - c2[1]
    wz = c1[2] - c2[2]
    if nn < 1e-6:  # parallel rays: point-to-line distance
        px = wy * d1[2] - wz * d1[1]
        py = wz * d1[0] - wx * d1[2]
        pz = wx * d1[1] - wy * d1[0]
        return np.sqrt(px * px + py * py + pz * pz)
    return abs(wx * nx + wy * ny + wz * nz) / nn


@njit(cache=True)
def fill_edge_matrix(E, off, cnt, rays, centers, max_epi_dist, bone_a, bone_b, bone_paf):
    """Write the edges of :func:`edge_matrix` into ``E`` (N, N), which must be all zero."""
    V, J = cnt.shape
    for j in range(J):
        for v1 in range(V):
            for c1 in range(cnt[v1, j]):
                n1 = off[v1, j] + c1
                for v2 in range(v1 + 1, V):
                    for c2 in range(cnt[v2, j]):
                        n2 = off[v2, j] + c2
                        d = _line_line_dist(centers[v1], rays[n1], centers[v2], rays[n2])
                        if d < max_epi_dist:
                            w = 1.0 - d / max_epi_dist
                            E[n1, n2] = w
                            E[n2, n1] = w
    # parsing edges: only the kept limb candidates (see limb_nodes)
    for k in range(bone_a.shape[0]):
        E[bone_a[k], bone_b[k]] = bone_paf[k]
        E[bone_b[k], bone_a[k]] = bone_paf[k]


@njit(cache=True)
def clear_edge_matrix(E, off, cnt, bone_a, bone_b):
    """Zero every entry that :func:`fill_edge_matrix` may have written for this node layout
    (same-joint pairs of different views, limb candidates): O(edges), not O(N^2)."""
    V, J = cnt.shape
    for j in range(J):
        for v1 in range(V):
            for c1 in range(cnt[v1, j]):
                n1 = off[v1, j] + c1
                for v2 in range(v1 + 1, V):
                    for c2 in range(cnt[v2, j]):
                        n2 = off[v2, j] + c2
                        E[n1, n2] = 0.0
                        E[n2, n1] = 0.0
    for k in range(bone_a.shape[0]):
        E[bone_a[k], bone_b[k]] = 0.0
        E[bone_b[k], bone_a[k]] = 0.0


@njit(cache=True)
def edge_matrix(off, cnt, rays, centers, max_epi_dist, bone_a, bone_b, bone_paf):
    """Dense node-to-node edges (N, N).

    ``E[n1, n2]`` is the cross-view weight between candidates of the same joint in two
    views, the PAF score (already raised to ``paf_power``) between the two candidates of a
    kept limb candidate (see :func:`limb_nodes`), and 0 otherwise.
    """
    N = rays.shape[0]
    E = np.zeros((N, N), np.float32)
    fill_edge_matrix(E, off, cnt, rays, centers, max_epi_dist, bone_a, bone_b, bone_paf)
    return E


class EdgeMatrixBuffer:
    """The (N, N) edge matrix of :func:`edge_matrix`, kept from frame to frame.

    A fresh N x N float32 matrix costs its page faults every frame (24 MB at 16 people and
    8 cameras); this one is allocated once (grown when a frame has more nodes) and only the
    entries written in the previous frame are cleared, so a frame costs O(edges).
    """

    def __init__(self):
        self._buf = np.zeros(0, np.float32)
        self._prev = None  # (N, off, cnt, bone_a, bone_b) of the matrix last handed out

    def compute(self, off, cnt, rays, centers, max_epi_dist, bone_a, bone_b, bone_paf) -> np.ndarray:
        """Edge matrix (N, N) float32 of this frame (a view into the buffer, valid until the next call)."""
        N = rays.shape[0]
        if N * N > self._buf.size:
            self._buf = np.zeros(max(N * N, int(1.5 * self._buf.size)), np.float32)
        elif self._prev is not None:
            n0, off0, cnt0, a0, b0 = self._prev
            clear_edge_matrix(self._buf[: n0 * n0].reshape(n0, n0), off0, cnt0, a0, b0)
        E = self._buf[: N * N].reshape(N, N)
        fill_edge_matrix(E, off, cnt, rays, centers, max_epi_dist, bone_a, bone_b, bone_paf)
        self._prev = (N, off, cnt, bone_a, bone_b)
        return E


@njit(cache=True)
def temporal_edges(node_view, node_joint, rays, centers, track_joints, track_valid, max_temp_dist):
    """Temporal edges (T, N): tracked 3D joint (metres, world) to candidate ray."""
    T = track_joints.shape[0]
    N = rays.shape[0]
    temp = np.full((T, N), -1.0)
    for t in range(T):
        for n in range(N):
            j = node_joint[n]
            if not track_valid[t, j]:
                continue
            c = centers[node_view[n]]
            wx = track_joints[t, j, 0] - c[0]
            wy = track_joints[t, j, 1] - c[1]
            wz = track_joints[t, j, 2] - c[2]
            d = rays[n]
            px = wy * d[2] - wz * d[1]
            py = wz * d[0] - wx * d[2]
            pz = wx * d[1] - wy * d[0]
            dist = np.sqrt(px * px + py * py + pz * pz)
            if dist < max_temp_dist:
                temp[t, n] = 1.0 - dist / max_temp_dist
    return temp


@njit(cache=True)
def limb_nodes(off, cnt, paf_flat, paf_off, paf_a, paf_b, min_paf, max_partners):
    """Limb candidates (bone nodes): per PAF pair and view, the candidate pairs with PAF > min_paf.

    ``paf_flat`` holds the PAF matrices already raised to ``paf_power``; ``min_paf`` is on
    the same scale. With ``max_partners`` > 0 a pair is kept only if it is among the
    ``max_partners`` best partners of its joint-a candidate or of its joint-b candidate
    (bounds the graph in crowded scenes with noisy PAFs). Returns ``(bone_a, bone_b,
    bone_paf, boff)``: flat node of joint a and of joint b, the PAF score, and
    ``boff[p, v]`` / ``boff[p, v + 1]`` bounds per (pair, view) (``boff`` is (P, V + 1)).
    """
    V = cnt.shape[0]
    P = paf_a.shape[0]
    total = 0
    for p in range(P):
        for v in range(V):
            total += cnt[v, paf_a[p]] * cnt[v, paf_b[p]]
    bone_a = np.empty(total, np.int64)
    bone_b = np.empty(total, np.int64)
    bone_paf = np.empty(total)
    boff = np.zeros((P, V + 1), np.int64)
    k = 0
    for p in range(P):
        a = paf_a[p]
        b = paf_b[p]
        for v in range(V):
            boff[p, v] = k
            na = cnt[v, a]
            nb = cnt[v, b]
            base = paf_off[v, p]
            for i in range(na):
                for jj in range(nb):
                    s = paf_flat[base + i * nb + jj]
                    if s <= min_paf:
                        continue
                    if max_partners > 0 and (na > max_partners or nb > max_partners):
                        # rank of jj among row i and of i among column jj
                        # rank of jj among row i and of i among column jj (ties by index)
                        rank_row = 0
                        for q in range(nb):
                            x = paf_flat[base + i * nb + q]
                            if x > s or (x == s and q < jj):
                                rank_row += 1
                        rank_col = 0
                        for q in range(na):
                            x = paf_flat[base + q * nb + jj]
                            if x > s or (x == s and q < i):
                                rank_col += 1
                        if rank_row >= max_partners and rank_col >= max_partners:
                            continue
                    bone_a[k] = off[v, a] + i
                    bone_b[k] = off[v, b] + jj
                    bone_paf[k] = s
                    k += 1
        boff[p, V] = k
    return bone_a[:k], bone_b[:k], bone_paf[:k], boff
