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
def tree_depths(parents):
    """Depth of each joint in the kinematic tree given by ``parents`` (root = 0), int64 (J,)."""
    J = parents.shape[0]
    depth = np.zeros(J, np.int64)
    for j in range(J):
        k = j
        while parents[k] >= 0:
            k = parents[k]
            depth[j] += 1
    return depth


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


@njit(cache=True)
def complete_single_view(pn, alive, ptrk, X, conf, node_view, rays, centers, scores, parents, bone_len,
                         prev_joints, prev_valid, conf_scale, bone_tolerance):
    """Place joints seen in exactly one view using the track's bone length (in place).

    Joints triangulated from exactly two views whose bone to the parent deviates from the
    track's bone length by more than ``bone_tolerance`` (relative) are treated the same
    way, from the view with the higher detection score (two nearly parallel rays give a
    poorly determined depth).

    For a tracked person, a joint ``j`` with one assigned candidate whose parent joint was
    triangulated is put on the candidate's ray at the track's bone length ``bone_len[t, j]``
    (metres) from the parent: of the two ray-sphere intersections the one nearer the
    joint's previous position (else nearer the camera) is taken; without intersection,
    the ray point closest to the parent. Parents are completed before children.
    Confidence = detection score * ``conf_scale``.
    """
    P, J, V = pn.shape
    # joints ordered so that parents come first
    order = np.empty(J, np.int64)
    depth = tree_depths(parents)
    m = 0
    for dd in range(J):
        for j in range(J):
            if depth[j] == dd:
                order[m] = j
                m += 1
    for q in range(P):
        t = ptrk[q]
        if not alive[q] or t < 0:
            continue
        for oi in range(J):
            j = order[oi]
            par = parents[j]
            if par < 0 or not np.isfinite(X[q, par, 0]):
                continue
            L = bone_len[t, j]
            if not (L > 0.0):
                continue
            n = -1
            cntv = 0
            for v in range(V):
                if pn[q, j, v] >= 0:
                    m2 = pn[q, j, v]
                    if n < 0 or scores[m2] > scores[n]:
                        n = m2
                    cntv += 1
            two_view = np.isfinite(X[q, j, 0])
            if two_view:
                if cntv != 2 or not prev_valid[t, j]:
                    continue
                bl = np.sqrt((X[q, j, 0] - X[q, par, 0]) ** 2 + (X[q, j, 1] - X[q, par, 1]) ** 2
                             + (X[q, j, 2] - X[q, par, 2]) ** 2)
                if abs(bl - L) <= max(bone_tolerance * L, 0.1):
                    continue
            elif cntv != 1:
                continue
            c = centers[node_view[n]]
            d = rays[n]
            wx = c[0] - X[q, par, 0]
            wy = c[1] - X[q, par, 1]
            wz = c[2] - X[q, par, 2]
            bq = d[0] * wx + d[1] * wy + d[2] * wz
            cq = wx * wx + wy * wy + wz * wz - L * L
            disc = bq * bq - cq
            if disc >= 0.0:
                r = np.sqrt(disc)
                s1 = -bq - r
                s2 = -bq + r
                s = s1
                if s1 <= 0.0:
                    s = s2
                elif prev_valid[t, j]:
                    e1 = 0.0
                    e2 = 0.0
                    for i in range(3):
                        e1 += (c[i] + s1 * d[i] - prev_joints[t, j, i]) ** 2
                        e2 += (c[i] + s2 * d[i] - prev_joints[t, j, i]) ** 2
                    if e2 < e1:
                        s = s2
            else:
                s = -bq
            if s <= 0.0:
                continue
            if two_view:
                # keep the two-view point unless the re-placed one is nearer the previous estimate
                e_new = 0.0
                e_old = 0.0
                for i in range(3):
                    e_new += (c[i] + s * d[i] - prev_joints[t, j, i]) ** 2
                    e_old += (X[q, j, i] - prev_joints[t, j, i]) ** 2
                if e_new >= e_old:
                    continue
            for i in range(3):
                X[q, j, i] = c[i] + s * d[i]
            conf[q, j] = min(1.0, scores[n] * conf_scale)


@njit(cache=True)
def clamp_bones(X, alive, ptrk, parents, bone_len, tolerance):
    """Limit each bone to ``(1 +- tolerance)`` x the track's bone length (in place).

    Joints are visited parents first; a child too far from (or too near to) its parent
    is moved along the bone. Only tracked persons with a known bone length are changed.
    """
    P, J, _ = X.shape
    depth = tree_depths(parents)
    for q in range(P):
        t = ptrk[q]
        if not alive[q] or t < 0:
            continue
        for dd in range(1, J):
            for j in range(J):
                if depth[j] != dd:
                    continue
                par = parents[j]
                L = bone_len[t, j]
                if not (L > 0.0) or not np.isfinite(X[q, j, 0]) or not np.isfinite(X[q, par, 0]):
                    continue
                dx = X[q, j, 0] - X[q, par, 0]
                dy = X[q, j, 1] - X[q, par, 1]
                dz = X[q, j, 2] - X[q, par, 2]
                length = np.sqrt(dx * dx + dy * dy + dz * dz)
                if length < 1e-9:
                    continue
                target = min(max(length, L * (1.0 - tolerance)), L * (1.0 + tolerance))
                if target != length:
                    sc = target / length
                    X[q, j, 0] = X[q, par, 0] + dx * sc
                    X[q, j, 1] = X[q, par, 1] + dy * sc
                    X[q, j, 2] = X[q, par, 2] + dz * sc
