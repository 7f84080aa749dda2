"""Limb-bundle (clique) proposals and their greedy assignment to persons (4D association).

A *bundle* (clique) of PAF pair ``p = (a, b)`` picks at most one limb candidate per view
(see :func:`appliance.association.edges.limb_nodes`) and optionally one tracked person;
every two picked limbs must be joined by cross-view edges of both joints, and a tracked
person must have temporal edges to both joints of every picked limb. Its score is the
weighted mean of

- cross-view term: mean limb cross-view weight over pairs of picked views (1 if one view),
- temporal term: mean limb temporal weight to the tracked person (0 without one),
- parsing term: mean PAF score of the picked limbs,
- view-count term: ``1 - exp(-0.5 (k / c)^2)`` for k picked views,
- hierarchy term: ``1 - (depth / max depth)^4`` of the limb in the kinematic tree.

Bundles are enumerated exhaustively (depth-first over views, pruned by the edge
constraints), sorted, and taken best first. A bundle joins the person that already owns
its nodes (merging persons when its nodes belong to two compatible persons); conflicting
views are split off and re-proposed as smaller bundles, as in Zhang et al. (CVPR 2020).
Persons ``0 .. T-1`` are the tracks of the previous frame, in order.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --------------------------------------------------------------------------------------
# small helpers on the graph
# --------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _epi(epi, eoff, jloc, jn, j, n1, n2):
    return epi[eoff[j] + jloc[n1] * jn[j] + jloc[n2]]


@njit(cache=True, inline="always")
def _bone_epi(epi, eoff, jloc, jn, a, b, bone_a, bone_b, k1, k2):
    ea = _epi(epi, eoff, jloc, jn, a, bone_a[k1], bone_a[k2])
    eb = _epi(epi, eoff, jloc, jn, b, bone_b[k1], bone_b[k2])
    if ea < 0.0 or eb < 0.0:
        return -1.0
    return 0.5 * (ea + eb)


@njit(cache=True, inline="always")
def _bone_temp(temp, t, bone_a, bone_b, k):
    ta = temp[t, bone_a[k]]
    tb = temp[t, bone_b[k]]
    if ta <= 0.0 or tb <= 0.0:
        return -1.0
    return 0.5 * (ta + tb)


@njit(cache=True, inline="always")
def _paf(paf_flat, paf_off, off, cnt, paf_a, paf_b, v, p, na, nb):
    """Parsing edge between node na (joint paf_a[p]) and nb (joint paf_b[p]) in view v."""
    ia = na - off[v, paf_a[p]]
    ib = nb - off[v, paf_b[p]]
    return paf_flat[paf_off[v, p] + ia * cnt[v, paf_b[p]] + ib]


@njit(cache=True)
def clique_score(p, t, picks, V, bone_a, bone_b, bone_paf, paf_a, paf_b, epi, eoff, jloc, jn, temp,
                 hier, w, view_welsch):
    """Score of one bundle (see module doc); ``w`` = (w_epi, w_temp, w_paf, w_view, w_hier)."""
    a = paf_a[p]
    b = paf_b[p]
    s_epi = 0.0
    n_epi = 0
    s_temp = 0.0
    s_paf = 0.0
    k = 0
    for v1 in range(V):
        k1 = picks[v1]
        if k1 < 0:
            continue
        k += 1
        s_paf += bone_paf[k1]
        if t >= 0:
            s_temp += _bone_temp(temp, t, bone_a, bone_b, k1)
        for v2 in range(v1 + 1, V):
            k2 = picks[v2]
            if k2 < 0:
                continue
            s_epi += _bone_epi(epi, eoff, jloc, jn, a, b, bone_a, bone_b, k1, k2)
            n_epi += 1
    if k == 0:
        return -1.0
    e_epi = s_epi / n_epi if n_epi > 0 else 1.0
    e_temp = s_temp / k if t >= 0 else 0.0
    e_paf = s_paf / k
    x = k / view_welsch
    e_view = 1.0 - np.exp(-0.5 * x * x)
    wsum = w[0] + w[1] + w[2] + w[3] + w[4]
    return (w[0] * e_epi + w[1] * e_temp + w[2] * e_paf + w[3] * e_view + w[4] * hier[p]) / wsum


@njit(cache=True)
def enumerate_cliques(V, T, boff, bone_a, bone_b, bone_paf, paf_a, paf_b, epi, eoff, jloc, jn, temp,
                      hier, w, view_welsch, maximal_only, min_bones=0):
    """Bundles of all PAF pairs: returns (paf, track, picks (K, V), score).

    With ``maximal_only`` only bundles to which no further view can be added are kept
    (their sub-bundles are re-proposed by the solver when a view conflicts). Pairs with
    fewer than ``min_bones`` limb candidates are skipped.
    """
    P = paf_a.shape[0]
    cap = 1024
    cq_p = np.empty(cap, np.int64)
    cq_t = np.empty(cap, np.int64)
    cq_pick = np.empty((cap, V), np.int64)
    cq_s = np.empty(cap)
    K = 0
    picks = np.full(V, -1, np.int64)
    it = np.empty(V, np.int64)
    for p in range(P):
        a = paf_a[p]
        b = paf_b[p]
        if boff[p, V] - boff[p, 0] == 0 or boff[p, V] - boff[p, 0] < min_bones:
            continue
        for t in range(-1, T):
            d = 0
            it[0] = -2
            while d >= 0:
                it[d] += 1
                nb_d = boff[p, d + 1] - boff[p, d]
                if it[d] >= nb_d:
                    picks[d] = -1
                    d -= 1
                    continue
                if it[d] >= 0:
                    kk = boff[p, d] + it[d]
                    ok = True
                    if t >= 0 and _bone_temp(temp, t, bone_a, bone_b, kk) < 0.0:
                        ok = False
                    if ok:
                        for u in range(d):
                            if picks[u] >= 0 and _bone_epi(epi, eoff, jloc, jn, a, b, bone_a, bone_b,
                                                           picks[u], kk) < 0.0:
                                ok = False
                                break
                    if not ok:
                        continue
                    picks[d] = kk
                else:
                    picks[d] = -1
                if d == V - 1:
                    anyp = False
                    for u in range(V):
                        if picks[u] >= 0:
                            anyp = True
                            break
                    if anyp and maximal_only:
                        # keep only maximal bundles: no unpicked view could join
                        for u in range(V):
                            if picks[u] >= 0 or not anyp:
                                continue
                            for ku in range(boff[p, u], boff[p, u + 1]):
                                okk = True
                                if t >= 0 and _bone_temp(temp, t, bone_a, bone_b, ku) < 0.0:
                                    okk = False
                                if okk:
                                    for u2 in range(V):
                                        if picks[u2] >= 0 and _bone_epi(epi, eoff, jloc, jn, a, b, bone_a, bone_b,
                                                                        picks[u2], ku) < 0.0:
                                            okk = False
                                            break
                                if okk:
                                    anyp = False
                                    break
                    if anyp:
                        if K == cap:
                            cap *= 2
                            n_p = np.empty(cap, np.int64)
                            n_t = np.empty(cap, np.int64)
                            n_pick = np.empty((cap, V), np.int64)
                            n_s = np.empty(cap)
                            n_p[:K] = cq_p[:K]
                            n_t[:K] = cq_t[:K]
                            n_pick[:K] = cq_pick[:K]
                            n_s[:K] = cq_s[:K]
                            cq_p, cq_t, cq_pick, cq_s = n_p, n_t, n_pick, n_s
                        cq_p[K] = p
                        cq_t[K] = t
                        cq_pick[K, :] = picks
                        cq_s[K] = clique_score(p, t, picks, V, bone_a, bone_b, bone_paf, paf_a, paf_b, epi,
                                               eoff, jloc, jn, temp, hier, w, view_welsch)
                        K += 1
                    continue
                d += 1
                it[d] = -2
    return cq_p[:K], cq_t[:K], cq_pick[:K], cq_s[:K]


@njit(cache=True, inline="always")
def _popcount(x):
    c = 0
    while x:
        x &= x - 1
        c += 1
    return c


@njit(cache=True)
def enumerate_maximal_cliques(V, T, boff, bone_a, bone_b, bone_paf, node_view, paf_a, paf_b, epi, eoff, jloc,
                              jn, temp, hier, w, view_welsch):
    """Maximal bundles of every PAF pair by Bron-Kerbosch with pivoting on bitsets.

    Limb candidates of one pair are the vertices (at most 63 per pair, else that pair is
    handled by the exhaustive depth-first enumeration); two candidates of different views
    are adjacent when both joints have cross-view edges. Returns the same arrays as
    :func:`enumerate_cliques` (with ``maximal_only``).
    """
    P = paf_a.shape[0]
    cap = 512
    cq_p = np.empty(cap, np.int64)
    cq_t = np.empty(cap, np.int64)
    cq_pick = np.empty((cap, V), np.int64)
    cq_s = np.empty(cap)
    K = 0
    adj = np.zeros(64, np.int64)
    picks = np.full(V, -1, np.int64)
    sR = np.zeros(V + 2, np.int64)
    sP = np.zeros(V + 2, np.int64)
    sX = np.zeros(V + 2, np.int64)
    sC = np.zeros(V + 2, np.int64)
    for p in range(P):
        b0 = boff[p, 0]
        nb = boff[p, V] - b0
        if nb == 0:
            continue
        if nb > 63:
            # rare crowded case: fall back to the exhaustive enumeration for this pair only
            continue
        a = paf_a[p]
        b = paf_b[p]
        for i in range(nb):
            m = 0
            vi = node_view[bone_a[b0 + i]]
            for k in range(nb):
                if k != i and node_view[bone_a[b0 + k]] != vi:
                    if _bone_epi(epi, eoff, jloc, jn, a, b, bone_a, bone_b, b0 + i, b0 + k) >= 0.0:
                        m |= 1 << k
            adj[i] = m
        for t in range(-1, T):
            allowed = 0
            for i in range(nb):
                if t < 0 or _bone_temp(temp, t, bone_a, bone_b, b0 + i) >= 0.0:
                    allowed |= 1 << i
            if allowed == 0:
                continue
            lvl = 0
            sR[0] = 0
            sP[0] = allowed
            sX[0] = 0
            # pivot: vertex of P | X with most neighbours in P
            ux = sP[0] | sX[0]
            best_u = -1
            best_c = -1
            for u in range(nb):
                if (ux >> u) & 1:
                    c = _popcount(sP[0] & adj[u])
                    if c > best_c:
                        best_c = c
                        best_u = u
            sC[0] = sP[0] & ~adj[best_u]
            while lvl >= 0:
                if sC[lvl] == 0:
                    lvl -= 1
                    continue
                low = sC[lvl] & -sC[lvl]
                sC[lvl] &= ~low
                vtx = 0
                while (low >> vtx) != 1:
                    vtx += 1
                nR = sR[lvl] | low
                nP = sP[lvl] & adj[vtx]
                nX = sX[lvl] & adj[vtx]
                sP[lvl] &= ~low
                sX[lvl] |= low
                if nP == 0:
                    if nX == 0:
                        for v in range(V):
                            picks[v] = -1
                        for u in range(nb):
                            if (nR >> u) & 1:
                                picks[node_view[bone_a[b0 + u]]] = b0 + u
                        if K == cap:
                            cap *= 2
                            n_p = np.empty(cap, np.int64)
                            n_t = np.empty(cap, np.int64)
                            n_pick = np.empty((cap, V), np.int64)
                            n_s = np.empty(cap)
                            n_p[:K] = cq_p[:K]
                            n_t[:K] = cq_t[:K]
                            n_pick[:K] = cq_pick[:K]
                            n_s[:K] = cq_s[:K]
                            cq_p, cq_t, cq_pick, cq_s = n_p, n_t, n_pick, n_s
                        cq_p[K] = p
                        cq_t[K] = t
                        cq_pick[K, :] = picks
                        cq_s[K] = clique_score(p, t, picks, V, bone_a, bone_b, bone_paf, paf_a, paf_b, epi, eoff,
                                               jloc, jn, temp, hier, w, view_welsch)
                        K += 1
                    continue
                lvl += 1
                sR[lvl] = nR
                sP[lvl] = nP
                sX[lvl] = nX
                ux = nP | nX
                best_u = -1
                best_c = -1
                for u in range(nb):
                    if (ux >> u) & 1:
                        c = _popcount(nP & adj[u])
                        if c > best_c:
                            best_c = c
                            best_u = u
                sC[lvl] = nP & ~adj[best_u]
    return cq_p[:K], cq_t[:K], cq_pick[:K], cq_s[:K]


# --------------------------------------------------------------------------------------
# compatibility checks between nodes and persons
# --------------------------------------------------------------------------------------


@njit(cache=True)
def _joint_compat(pn, P, v, j, n, V, j2p_off, j2p_idx, paf_a, paf_b, paf_flat, paf_off, off, cnt,
                  epi, eoff, jloc, jn):
    """-1 if node n (joint j, view v) conflicts with person P, else the number of supporting edges."""
    cur = pn[P, j, v]
    if cur != -1 and cur != n:
        return -1
    count = 0
    for q in range(j2p_off[j], j2p_off[j + 1]):
        p = j2p_idx[q]
        other = paf_a[p] + paf_b[p] - j
        m = pn[P, other, v]
        if m == -1:
            continue
        if j == paf_a[p]:
            s = _paf(paf_flat, paf_off, off, cnt, paf_a, paf_b, v, p, n, m)
        else:
            s = _paf(paf_flat, paf_off, off, cnt, paf_a, paf_b, v, p, m, n)
        if s > 0.0:
            count += 1
        else:
            return -1
    for u in range(V):
        if u == v:
            continue
        m = pn[P, j, u]
        if m == -1:
            continue
        if _epi(epi, eoff, jloc, jn, j, n, m) > 0.0:
            count += 1
        else:
            return -1
    return count


@njit(cache=True)
def _person_compat_view(pn, ptrk, M, S, v, T, J, paf_a, paf_b, paf_flat, paf_off, off, cnt, temp):
    """-1 if persons M < S cannot be merged in view v, else the number of supporting edges."""
    if S < T:  # two tracked persons never merge
        return -1
    count = 0
    for j in range(J):
        if pn[M, j, v] != -1 and pn[S, j, v] != -1 and pn[M, j, v] != pn[S, j, v]:
            return -1
    if ptrk[M] >= 0:
        for j in range(J):
            n = pn[S, j, v]
            if n != -1:
                if temp[ptrk[M], n] > 0.0:
                    count += 1
                else:
                    return -1
    for p in range(paf_a.shape[0]):
        a = paf_a[p]
        b = paf_b[p]
        for side in range(2):
            if side == 0:
                na = pn[M, a, v]
                nb = pn[S, b, v]
            else:
                na = pn[S, a, v]
                nb = pn[M, b, v]
            if na >= 0 and nb >= 0:
                if _paf(paf_flat, paf_off, off, cnt, paf_a, paf_b, v, p, na, nb) > 0.0:
                    count += 1
                else:
                    return -1
    return count


@njit(cache=True)
def _person_compat(pn, ptrk, M, S, V, T, J, paf_a, paf_b, paf_flat, paf_off, off, cnt, temp,
                   epi, eoff, jloc, jn):
    count = 0
    for v in range(V):
        c = _person_compat_view(pn, ptrk, M, S, v, T, J, paf_a, paf_b, paf_flat, paf_off, off, cnt, temp)
        if c < 0:
            return -1
        count += c
    for j in range(J):
        for v1 in range(V):
            n1 = pn[M, j, v1]
            if n1 == -1:
                continue
            for v2 in range(V):
                if v2 == v1:
                    continue
                n2 = pn[S, j, v2]
                if n2 == -1:
                    continue
                if _epi(epi, eoff, jloc, jn, j, n1, n2) > 0.0:
                    count += 1
                else:
                    return -1
    return count


@njit(cache=True)
def _merge(pn, owner, alive, M, S, V, J):
    for j in range(J):
        for v in range(V):
            n = pn[S, j, v]
            if n != -1:
                pn[M, j, v] = n
                owner[n] = M
                pn[S, j, v] = -1
    alive[S] = False


# --------------------------------------------------------------------------------------
# heap of re-proposed bundles
# --------------------------------------------------------------------------------------


@njit(cache=True)
def _heap_push(heap, keys, size, idx, key):
    i = size
    heap[i] = idx
    keys[i] = key
    while i > 0:
        parent = (i - 1) // 2
        if keys[parent] >= keys[i]:
            break
        heap[parent], heap[i] = heap[i], heap[parent]
        keys[parent], keys[i] = keys[i], keys[parent]
        i = parent
    return size + 1


@njit(cache=True)
def _heap_pop(heap, keys, size):
    top = heap[0]
    size -= 1
    heap[0] = heap[size]
    keys[0] = keys[size]
    i = 0
    while True:
        l = 2 * i + 1
        r = l + 1
        m = i
        if l < size and keys[l] > keys[m]:
            m = l
        if r < size and keys[r] > keys[m]:
            m = r
        if m == i:
            break
        heap[m], heap[i] = heap[i], heap[m]
        keys[m], keys[i] = keys[i], keys[m]
        i = m
    return top, size


@njit(cache=True, inline="always")
def _is_in(arr, n, x):
    for e in range(n):
        if arr[e] == x:
            return True
    return False


@njit(cache=True)
def _votes(picks, V, bone_a, bone_b, owner, exclude0, n_ex0, exclude1, n_ex1, out):
    """Owner votes of the bundle's joint-a and joint-b nodes.

    ``out`` (8,) receives fst_a, fst_b, fstcnt_a, fstcnt_b, sec_a, sec_b, seccnt_a, seccnt_b
    (-1 / 0 when none): the persons owning most and second-most of the bundle's nodes of
    each joint. Persons listed in ``exclude*`` are not counted as second.
    """
    for i in range(2):
        best = -1
        best_c = 0
        for v in range(V):
            k = picks[v]
            if k < 0:
                continue
            o = owner[bone_a[k]] if i == 0 else owner[bone_b[k]]
            if o < 0:
                continue
            c = 0
            for u in range(V):
                ku = picks[u]
                if ku >= 0 and (owner[bone_a[ku]] if i == 0 else owner[bone_b[ku]]) == o:
                    c += 1
            if c > best_c or (c == best_c and o < best):
                best, best_c = o, c
        sec = -1
        sec_c = 0
        for v in range(V):
            k = picks[v]
            if k < 0:
                continue
            o = owner[bone_a[k]] if i == 0 else owner[bone_b[k]]
            if o < 0 or o == best:
                continue
            if i == 0 and _is_in(exclude0, n_ex0, o):
                continue
            if i == 1 and _is_in(exclude1, n_ex1, o):
                continue
            c = 0
            for u in range(V):
                ku = picks[u]
                if ku >= 0 and (owner[bone_a[ku]] if i == 0 else owner[bone_b[ku]]) == o:
                    c += 1
            if c > sec_c or (c == sec_c and o < sec):
                sec, sec_c = o, c
        out[i] = best
        out[2 + i] = best_c
        out[4 + i] = sec
        out[6 + i] = sec_c


# --------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------


def solve_bundles(V, J, T, N, off, cnt, node_view, boff, bone_a, bone_b, bone_paf, paf_a, paf_b,
                  paf_flat, paf_off, j2p_off, j2p_idx, epi, eoff, jloc, jn, temp, hier, w, view_welsch,
                  min_check_count, min_assign_count, maximal_only):
    """Enumerate bundles and assign 2D nodes to persons (see :func:`assign_bundles`)."""
    if maximal_only:
        cq_p, cq_t, cq_pick, cq_s = enumerate_maximal_cliques(V, T, boff, bone_a, bone_b, bone_paf, node_view, paf_a,
                                                              paf_b, epi, eoff, jloc, jn, temp, hier, w, view_welsch)
        if len(boff) and (boff[:, V] - boff[:, 0]).max() > 63:
            extra = enumerate_cliques(V, T, boff, bone_a, bone_b, bone_paf, paf_a, paf_b, epi, eoff, jloc, jn, temp,
                                      hier, w, view_welsch, True, 64)
            cq_p, cq_t, cq_pick, cq_s = (np.concatenate([x, y]) for x, y in zip((cq_p, cq_t, cq_pick, cq_s), extra))
    else:
        cq_p, cq_t, cq_pick, cq_s = enumerate_cliques(V, T, boff, bone_a, bone_b, bone_paf, paf_a, paf_b,
                                                      epi, eoff, jloc, jn, temp, hier, w, view_welsch, False, 0)
    order = np.argsort(-cq_s, kind="stable")  # numpy's sort is much faster than numba's
    return assign_bundles(V, J, T, N, off, cnt, node_view, boff, bone_a, bone_b, bone_paf, paf_a, paf_b,
                          paf_flat, paf_off, j2p_off, j2p_idx, epi, eoff, jloc, jn, temp, hier, w, view_welsch,
                          min_check_count, min_assign_count, cq_p, cq_t, cq_pick, cq_s, order)


@njit(cache=True)
def assign_bundles(V, J, T, N, off, cnt, node_view, boff, bone_a, bone_b, bone_paf, paf_a, paf_b,
                   paf_flat, paf_off, j2p_off, j2p_idx, epi, eoff, jloc, jn, temp, hier, w, view_welsch,
                   min_check_count, min_assign_count, cq_p, cq_t, cq_pick, cq_s, order):
    """Assign 2D nodes to persons, taking bundles in ``order`` (best first).

    Returns (person_nodes (P, J, V) flat node or -1, person_track (P,) track slot or -1,
    alive (P,) bool, owner (N,) person or -1).
    """
    K = cq_p.shape[0]
    # storage for re-proposed bundles
    rcap = 4 * K + 64 * V + 64
    r_p = np.empty(rcap, np.int64)
    r_pick = np.empty((rcap, V), np.int64)
    r_s = np.empty(rcap)
    heap = np.empty(rcap, np.int64)
    hkeys = np.empty(rcap)
    hsize = 0
    R = 0

    Pcap = T + N + 1
    pn = np.full((Pcap, J, V), -1, np.int64)
    ptrk = np.full(Pcap, -1, np.int64)
    alive = np.zeros(Pcap, np.bool_)
    for t in range(T):
        ptrk[t] = t
        alive[t] = True
    n_persons = T
    owner = np.full(N, -1, np.int64)

    picks = np.empty(V, np.int64)
    reduced = np.empty(V, np.int64)
    votes = np.empty(8, np.int64)
    ex0 = np.empty(Pcap, np.int64)
    ex1 = np.empty(Pcap, np.int64)
    conflict = np.empty(V, np.bool_)
    mark = np.zeros(Pcap, np.int64)
    cand = np.empty(Pcap, np.int64)
    stamp = 0
    ptr = 0
    while ptr < K or hsize > 0:
        # pop the best of the sorted proposals and the re-proposed heap
        if hsize > 0 and (ptr >= K or hkeys[0] > cq_s[order[ptr]]):
            ridx, hsize = _heap_pop(heap, hkeys, hsize)
            p = r_p[ridx]
            t = -1
            for v in range(V):
                picks[v] = r_pick[ridx, v]
        else:
            ci = order[ptr]
            ptr += 1
            p = cq_p[ci]
            t = cq_t[ci]
            for v in range(V):
                picks[v] = cq_pick[ci, v]
        a = paf_a[p]
        b = paf_b[p]
        n_picked = 0
        for v in range(V):
            if picks[v] >= 0:
                n_picked += 1
        if n_picked == 0:
            continue
        # fast path: every node already belongs to one person (and to the bundle's track
        # person, if any) -> nothing to do
        first = owner[bone_a[picks[0]]] if picks[0] >= 0 else -2
        same_owner = True
        for v in range(V):
            k = picks[v]
            if k < 0:
                continue
            oa = owner[bone_a[k]]
            if first == -2:
                first = oa
            if oa < 0 or oa != first or owner[bone_b[k]] != first:
                same_owner = False
                break
        if same_owner and (t < 0 or first == t):
            continue
        for v in range(V):
            reduced[v] = -1
        push = False

        if t >= 0:
            P = t
            ok = True
            for v in range(V):
                k = picks[v]
                if k < 0:
                    continue
                if (_joint_compat(pn, P, v, a, bone_a[k], V, j2p_off, j2p_idx, paf_a, paf_b, paf_flat, paf_off,
                                  off, cnt, epi, eoff, jloc, jn) < 0
                        or _joint_compat(pn, P, v, b, bone_b[k], V, j2p_off, j2p_idx, paf_a, paf_b, paf_flat,
                                         paf_off, off, cnt, epi, eoff, jloc, jn) < 0):
                    ok = False
                    break
            if ok:
                for v in range(V):
                    k = picks[v]
                    if k < 0:
                        continue
                    oa = owner[bone_a[k]]
                    ob = owner[bone_b[k]]
                    if (oa == -1 or oa == P) and (ob == -1 or ob == P):
                        pn[P, a, v] = bone_a[k]
                        pn[P, b, v] = bone_b[k]
                        owner[bone_a[k]] = P
                        owner[bone_b[k]] = P
                    else:
                        reduced[v] = k
                        push = True
            else:
                for v in range(V):
                    reduced[v] = picks[v]
                push = True
        else:
            n_ex0 = 0
            n_ex1 = 0
            while True:
                _votes(picks, V, bone_a, bone_b, owner, ex0, n_ex0, ex1, n_ex1, votes)
                fst0, fst1, fc0, fc1 = votes[0], votes[1], votes[2], votes[3]
                sec0, sec1, sc0, sc1 = votes[4], votes[5], votes[6], votes[7]
                if fc0 == 0 and fc1 == 0:
                    # case 1: nothing assigned yet -> join a compatible person or start one
                    best_p = -1
                    best_c = -1
                    # only persons owning a neighbour node (same joint in another view, or a
                    # PAF-adjacent joint in the same view) can have a supporting edge
                    stamp += 1
                    n_cand = 0
                    for v in range(V):
                        k = picks[v]
                        if k < 0:
                            continue
                        for side in range(2):
                            jj = a if side == 0 else b
                            for u in range(V):
                                if u == v:
                                    continue
                                for c in range(cnt[u, jj]):
                                    o = owner[off[u, jj] + c]
                                    if o >= 0 and mark[o] != stamp:
                                        mark[o] = stamp
                                        cand[n_cand] = o
                                        n_cand += 1
                            for qq in range(j2p_off[jj], j2p_off[jj + 1]):
                                pq = j2p_idx[qq]
                                oj = paf_a[pq] + paf_b[pq] - jj
                                for c in range(cnt[v, oj]):
                                    o = owner[off[v, oj] + c]
                                    if o >= 0 and mark[o] != stamp:
                                        mark[o] = stamp
                                        cand[n_cand] = o
                                        n_cand += 1
                    for ci2 in range(n_cand):
                        P = cand[ci2]
                        if not alive[P]:
                            continue
                        c_tot = 0
                        for v in range(V):
                            k = picks[v]
                            if k < 0:
                                continue
                            c1 = _joint_compat(pn, P, v, a, bone_a[k], V, j2p_off, j2p_idx, paf_a, paf_b,
                                               paf_flat, paf_off, off, cnt, epi, eoff, jloc, jn)
                            if c1 < 0:
                                c_tot = -1
                                break
                            c2 = _joint_compat(pn, P, v, b, bone_b[k], V, j2p_off, j2p_idx, paf_a, paf_b,
                                               paf_flat, paf_off, off, cnt, epi, eoff, jloc, jn)
                            if c2 < 0:
                                c_tot = -1
                                break
                            c_tot += c1 + c2
                        if c_tot >= min_check_count and c_tot > best_c:
                            best_c = c_tot
                            best_p = P
                    if best_p < 0:
                        best_p = n_persons
                        n_persons += 1
                        alive[best_p] = True
                    for v in range(V):
                        k = picks[v]
                        if k < 0:
                            continue
                        pn[best_p, a, v] = bone_a[k]
                        pn[best_p, b, v] = bone_b[k]
                        owner[bone_a[k]] = best_p
                        owner[bone_b[k]] = best_p
                    break
                elif fc0 == 0 or fc1 == 0:
                    # case 2: one joint's nodes are assigned -> extend that person
                    valid = 0 if fc0 > 0 else 1
                    M = fst0 if valid == 0 else fst1
                    fcv = fc0 if valid == 0 else fc1
                    scv = sc0 if valid == 0 else sc1
                    jv = a if valid == 0 else b
                    ju = b if valid == 0 else a
                    for v in range(V):
                        k = picks[v]
                        if k < 0:
                            continue
                        nv = bone_a[k] if valid == 0 else bone_b[k]
                        nu = bone_b[k] if valid == 0 else bone_a[k]
                        assigned = owner[nv]
                        if assigned == M:
                            if pn[M, ju, v] == -1 and _joint_compat(pn, M, v, ju, nu, V, j2p_off, j2p_idx, paf_a,
                                                                    paf_b, paf_flat, paf_off, off, cnt, epi, eoff,
                                                                    jloc, jn) >= 0:
                                pn[M, ju, v] = nu
                                owner[nu] = M
                        elif (assigned == -1 and fcv >= 2 and scv == 0
                              and (pn[M, jv, v] == -1 or pn[M, jv, v] == nv)
                              and (pn[M, ju, v] == -1 or pn[M, ju, v] == nu)
                              and _joint_compat(pn, M, v, a, bone_a[k], V, j2p_off, j2p_idx, paf_a, paf_b,
                                                paf_flat, paf_off, off, cnt, epi, eoff, jloc, jn) >= 0
                              and _joint_compat(pn, M, v, b, bone_b[k], V, j2p_off, j2p_idx, paf_a, paf_b,
                                                paf_flat, paf_off, off, cnt, epi, eoff, jloc, jn) >= 0):
                            pn[M, a, v] = bone_a[k]
                            pn[M, b, v] = bone_b[k]
                            owner[bone_a[k]] = M
                            owner[bone_b[k]] = M
                        else:
                            reduced[v] = k
                            push = True
                    break
                elif fst0 == fst1:
                    # case 3: both joints already with the same person
                    M = fst0
                    for v in range(V):
                        k = picks[v]
                        if k < 0:
                            continue
                        na = bone_a[k]
                        nb = bone_b[k]
                        oa = owner[na]
                        ob = owner[nb]
                        if oa == M and ob == M:
                            continue
                        if (_joint_compat(pn, M, v, a, na, V, j2p_off, j2p_idx, paf_a, paf_b, paf_flat, paf_off,
                                          off, cnt, epi, eoff, jloc, jn) < 0
                                or _joint_compat(pn, M, v, b, nb, V, j2p_off, j2p_idx, paf_a, paf_b, paf_flat,
                                                 paf_off, off, cnt, epi, eoff, jloc, jn) < 0):
                            reduced[v] = k
                            push = True
                        elif (oa == M and ob == -1) or (oa == -1 and ob == M):
                            ju = b if ob == -1 else a
                            nu = nb if ob == -1 else na
                            if pn[M, ju, v] == -1 or pn[M, ju, v] == nu:
                                pn[M, ju, v] = nu
                                owner[nu] = M
                            else:
                                reduced[v] = k
                                push = True
                        elif (oa == -1 and ob == -1 and sc0 + sc1 == 0
                              and (pn[M, a, v] == -1 or pn[M, a, v] == na)
                              and (pn[M, b, v] == -1 or pn[M, b, v] == nb)):
                            pn[M, a, v] = na
                            pn[M, b, v] = nb
                            owner[na] = M
                            owner[nb] = M
                        else:
                            reduced[v] = k
                            push = True
                    break
                else:
                    # case 4: the two joints belong to different persons -> try merging
                    merged = False
                    for i in range(2):
                        fst_i = fst0 if i == 0 else fst1
                        sec_i = sec0 if i == 0 else sec1
                        if sec_i >= 0:
                            M = min(fst_i, sec_i)
                            S = max(fst_i, sec_i)
                            if _person_compat(pn, ptrk, M, S, V, T, J, paf_a, paf_b, paf_flat, paf_off, off, cnt,
                                              temp, epi, eoff, jloc, jn) >= 0:
                                _merge(pn, owner, alive, M, S, V, J)
                            else:
                                if i == 0:
                                    ex0[n_ex0] = sec_i
                                    n_ex0 += 1
                                else:
                                    ex1[n_ex1] = sec_i
                                    n_ex1 += 1
                            merged = True
                            break
                    if merged:
                        continue  # re-vote
                    # no second owner on either joint: fst0 != fst1 own a and b
                    M = min(fst0, fst1)
                    S = max(fst0, fst1)
                    n_conf = 0
                    for v in range(V):
                        conflict[v] = _person_compat_view(pn, ptrk, M, S, v, T, J, paf_a, paf_b, paf_flat, paf_off,
                                                          off, cnt, temp) < 0
                        if conflict[v]:
                            n_conf += 1
                    if n_conf == 0 and _person_compat(pn, ptrk, M, S, V, T, J, paf_a, paf_b, paf_flat, paf_off,
                                                      off, cnt, temp, epi, eoff, jloc, jn) >= 0:
                        _merge(pn, owner, alive, M, S, V, J)
                        continue  # now case 3 for the rest of the bundle
                    # split the bundle into conflicting / non-conflicting views
                    n_c = 0
                    n_nc = 0
                    for v in range(V):
                        if picks[v] >= 0:
                            if conflict[v]:
                                n_c += 1
                            else:
                                n_nc += 1
                    if n_c > 0 and n_nc > 0:
                        for v in range(V):
                            reduced[v] = picks[v] if (picks[v] >= 0 and conflict[v]) else -1
                        if R < rcap:
                            r_p[R] = p
                            r_pick[R, :] = reduced
                            r_s[R] = clique_score(p, -1, reduced, V, bone_a, bone_b, bone_paf, paf_a, paf_b, epi,
                                                  eoff, jloc, jn, temp, hier, w, view_welsch)
                            hsize = _heap_push(heap, hkeys, hsize, R, r_s[R])
                            R += 1
                        for v in range(V):
                            reduced[v] = picks[v] if (picks[v] >= 0 and not conflict[v]) else -1
                        push = True
                    elif n_picked > 1:
                        for v in range(V):
                            if picks[v] < 0:
                                continue
                            for u in range(V):
                                reduced[u] = -1
                            reduced[v] = picks[v]
                            if R < rcap:
                                r_p[R] = p
                                r_pick[R, :] = reduced
                                r_s[R] = clique_score(p, -1, reduced, V, bone_a, bone_b, bone_paf, paf_a, paf_b,
                                                      epi, eoff, jloc, jn, temp, hier, w, view_welsch)
                                hsize = _heap_push(heap, hkeys, hsize, R, r_s[R])
                                R += 1
                        push = False
                    break
        if push and R < rcap:
            same = t < 0
            if same:
                for v in range(V):
                    if reduced[v] != picks[v]:
                        same = False
                        break
            if not same:
                has = False
                for v in range(V):
                    if reduced[v] >= 0:
                        has = True
                        break
                if has:
                    r_p[R] = p
                    r_pick[R, :] = reduced
                    r_s[R] = clique_score(p, -1, reduced, V, bone_a, bone_b, bone_paf, paf_a, paf_b, epi, eoff,
                                          jloc, jn, temp, hier, w, view_welsch)
                    hsize = _heap_push(heap, hkeys, hsize, R, r_s[R])
                    R += 1

    # drop new persons with too few nodes
    for P in range(T, n_persons):
        if not alive[P]:
            continue
        c = 0
        for j in range(J):
            for v in range(V):
                if pn[P, j, v] != -1:
                    c += 1
        if c < min_assign_count:
            for j in range(J):
                for v in range(V):
                    n = pn[P, j, v]
                    if n != -1:
                        owner[n] = -1
                        pn[P, j, v] = -1
            alive[P] = False
    return pn[:n_persons], ptrk[:n_persons], alive[:n_persons], owner
