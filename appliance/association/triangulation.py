"""Per-person weighted triangulation of assigned 2D nodes (world frame, metres).

Each joint is the point closest, in the weighted least-squares sense, to the viewing rays
of its assigned candidates: ``argmin_X sum_v w_v |(I - d_v d_v^T)(X - c_v)|^2`` with ray
directions ``d_v`` (unit, world) from camera centres ``c_v`` and weights ``w_v`` = the
2D detection scores. Views whose ray passes farther than ``thresh`` metres from the
result are dropped, worst first, while more than ``min_views`` remain.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _solve_rays(ns, m, node_view, rays, centers, weights):
    """Weighted closest point to the rays of nodes ns[:m]; NaN if degenerate."""
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    b0 = b1 = b2 = 0.0
    for i in range(m):
        n = ns[i]
        wgt = weights[n]
        d = rays[n]
        c = centers[node_view[n]]
        m00 = 1.0 - d[0] * d[0]
        m01 = -d[0] * d[1]
        m02 = -d[0] * d[2]
        m11 = 1.0 - d[1] * d[1]
        m12 = -d[1] * d[2]
        m22 = 1.0 - d[2] * d[2]
        a00 += wgt * m00
        a01 += wgt * m01
        a02 += wgt * m02
        a11 += wgt * m11
        a12 += wgt * m12
        a22 += wgt * m22
        b0 += wgt * (m00 * c[0] + m01 * c[1] + m02 * c[2])
        b1 += wgt * (m01 * c[0] + m11 * c[1] + m12 * c[2])
        b2 += wgt * (m02 * c[0] + m12 * c[1] + m22 * c[2])
    # symmetric 3x3 solve by cofactors
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    out = np.empty(3)
    if abs(det) < 1e-12:
        out[:] = np.nan
        return out
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    inv = 1.0 / det
    out[0] = (c00 * b0 + c01 * b1 + c02 * b2) * inv
    out[1] = (c01 * b0 + c11 * b1 + c12 * b2) * inv
    out[2] = (c02 * b0 + c12 * b1 + c22 * b2) * inv
    return out


@njit(cache=True)
def _ray_dist(X, n, node_view, rays, centers):
    c = centers[node_view[n]]
    d = rays[n]
    wx = X[0] - c[0]
    wy = X[1] - c[1]
    wz = X[2] - c[2]
    px = wy * d[2] - wz * d[1]
    py = wz * d[0] - wx * d[2]
    pz = wx * d[1] - wy * d[0]
    return np.sqrt(px * px + py * py + pz * pz)


@njit(cache=True)
def triangulate_persons(pn, alive, node_view, rays, centers, scores, min_views, thresh):
    """Triangulate every alive person.

    Args:
        pn: (P, J, V) flat node per joint and view, -1 = none.
        alive: (P,) bool. node_view: (N,). rays: (N, 3) unit world directions.
        centers: (V, 3) camera centres. scores: (N,) detection scores (weights).

    Returns:
        joints (P, J, 3) metres (NaN = not triangulated), conf (P, J) in [0, 1] (mean
        detection score of the views used), used (P, J, V) bool (views kept).
    """
    P, J, V = pn.shape
    X = np.full((P, J, 3), np.nan)
    conf = np.zeros((P, J))
    used = np.zeros((P, J, V), np.bool_)
    ns = np.empty(V, np.int64)
    for q in range(P):
        if not alive[q]:
            continue
        for j in range(J):
            m = 0
            for v in range(V):
                if pn[q, j, v] >= 0:
                    ns[m] = pn[q, j, v]
                    m += 1
            if m < min_views:
                continue
            pt = _solve_rays(ns, m, node_view, rays, centers, scores)
            while m > min_views and np.isfinite(pt[0]):
                worst = -1
                worst_d = thresh
                for i in range(m):
                    d = _ray_dist(pt, ns[i], node_view, rays, centers)
                    if d > worst_d:
                        worst_d = d
                        worst = i
                if worst < 0:
                    break
                ns[worst] = ns[m - 1]
                m -= 1
                pt = _solve_rays(ns, m, node_view, rays, centers, scores)
            if not np.isfinite(pt[0]):
                continue
            X[q, j] = pt
            s = 0.0
            for i in range(m):
                s += scores[ns[i]]
                used[q, j, node_view[ns[i]]] = True
            c = s / m
            conf[q, j] = min(1.0, max(0.0, c))
    return X, conf, used
