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

Maximal bundles are enumerated per pair and track (Bron-Kerbosch with pivoting on
multi-word bitsets), sorted, and taken best first. In crowds the enumeration stays bounded:
the untracked enumeration leaves out the limb candidates a track claims (temporal weight >=
``track_claim`` on both joints), and one that finds more than ``max_bundles`` bundles is
replaced by a greedy cover (see :func:`enumerate_cliques`). A bundle joins the person that already owns its
nodes (merging persons when its nodes belong to two compatible persons; a missing parsing
edge between them counts against the supporting edges, it does not veto); conflicting
views are split off and re-proposed as smaller bundles, in the spirit of Zhang et al.
(CVPR 2020). Persons ``0 .. T-1`` are the tracks of the previous frame, in order.

All node-to-node edges are read from one dense matrix ``E`` (N, N) (see
:func:`appliance.association.edges.edge_matrix`): cross-view weights between candidates
of the same joint, PAF scores between candidates of a PAF pair in the same view, 0 = none.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _bone_epi(E, bone_a, bone_b, k1, k2):
    ea = E[bone_a[k1], bone_a[k2]]
    eb = E[bone_b[k1], bone_b[k2]]
    if ea <= 0.0 or eb <= 0.0:
        return -1.0
    return 0.5 * (ea + eb)


@njit(cache=True, inline="always")
def _bone_temp(temp, t, bone_a, bone_b, k):
    ta = temp[t, bone_a[k]]
    tb = temp[t, bone_b[k]]
    if ta <= 0.0 or tb <= 0.0:
        return -1.0
    return 0.5 * (ta + tb)


@njit(cache=True)
def clique_score(p, t, picks, bone_a, bone_b, bone_paf, E, temp, params):
    """Score of one bundle; ``params`` = (w_epi, w_temp, w_paf, w_view, w_hier, welsch, hier[0..P-1])."""
    V = picks.shape[0]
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
            s_epi += _bone_epi(E, bone_a, bone_b, k1, k2)
            n_epi += 1
    if k == 0:
        return -1.0
    e_epi = s_epi / n_epi if n_epi > 0 else 1.0
    e_temp = s_temp / k if t >= 0 else 0.0
    e_paf = s_paf / k
    x = k / params[5]
    e_view = 1.0 - np.exp(-0.5 * x * x)
    wsum = params[0] + params[1] + params[2] + params[3] + params[4]
    return (params[0] * e_epi + params[1] * e_temp + params[2] * e_paf + params[3] * e_view
            + params[4] * params[6 + p]) / wsum


@njit(cache=True)
def _grow(cq, cap, V):
    new = np.empty((2 * cap, V + 2), np.int64)
    new[:cap] = cq
    return new


#: Bits used per int64 word of the candidate bitsets (63: the sign bit stays clear).
_WB = 63


@njit(cache=True, inline="always")
def _popcount(x):
    c = 0
    while x:
        x &= x - 1
        c += 1
    return c


@njit(cache=True, inline="always")
def _bit_index(low):
    """Index of the single set bit of ``low`` (0 < low < 2**63)."""
    i = 0
    while (low >> i) != 1:
        i += 1
    return i


@njit(cache=True)
def _emit(cq, cap, K, V, p, t, picks):
    """Append bundle row ``[p, t, picks...]``; returns (cq, cap, K)."""
    if K == cap:
        cq = _grow(cq, cap, V)
        cap *= 2
    cq[K, 0] = p
    cq[K, 1] = t
    cq[K, 2:] = picks
    return cq, cap, K + 1


@njit(cache=True)
def _emit_set(cq, cap, K, V, p, t, members, m, b0, bone_a, node_view, picks):
    """Append the bundle of limb candidates ``b0 + members[:m]`` (one per view)."""
    for v in range(V):
        picks[v] = -1
    for i in range(m):
        u = members[i]
        picks[node_view[bone_a[b0 + u]]] = b0 + u
    return _emit(cq, cap, K, V, p, t, picks)


@njit(cache=True)
def _greedy_bundles(cq, cap, K, V, p, t, nb, W, adj, allowed, b0, bone_a, bone_paf, node_view, picks,
                    members, pset, covered, deg):
    """Greedy fallback when a pair's maximal bundles exceed the cap: one maximal bundle per
    uncovered seed, seeds by decreasing degree (ties: PAF score), each grown by the
    candidate with most neighbours left (ties: PAF score). At most ``nb`` bundles."""
    for i in range(nb):
        if (allowed[i // _WB] >> (i % _WB)) & 1:
            c = 0
            for w in range(W):
                c += _popcount(adj[i, w] & allowed[w])
            deg[i] = c + bone_paf[b0 + i] * 1e-3
        else:
            deg[i] = -1.0
    order = np.argsort(-deg[:nb])
    for w in range(W):
        covered[w] = 0
    for oi in range(nb):
        s = order[oi]
        if deg[s] < 0.0:
            break
        if (covered[s // _WB] >> (s % _WB)) & 1:
            continue
        members[0] = s
        m = 1
        any_left = False
        for w in range(W):
            pset[w] = allowed[w] & adj[s, w]
            if pset[w]:
                any_left = True
        while any_left:
            best_u = -1
            best_c = -1.0
            for w in range(W):
                x = pset[w]
                while x:
                    low = x & -x
                    x &= ~low
                    u = w * _WB + _bit_index(low)
                    c = 0
                    for w2 in range(W):
                        c += _popcount(pset[w2] & adj[u, w2])
                    score = c + bone_paf[b0 + u] * 1e-3
                    if score > best_c:
                        best_c = score
                        best_u = u
            members[m] = best_u
            m += 1
            any_left = False
            for w in range(W):
                pset[w] &= adj[best_u, w]
                if pset[w]:
                    any_left = True
        for i in range(m):
            u = members[i]
            covered[u // _WB] |= 1 << (u % _WB)
        cq, cap, K = _emit_set(cq, cap, K, V, p, t, members, m, b0, bone_a, node_view, picks)
    return cq, cap, K


@njit(cache=True)
def enumerate_cliques(V, T, boff, bone_a, bone_b, bone_paf, node_view, E, temp, params, maximal_only,
                      max_bundles=0, claim=0.0):
    """Bundles of every PAF pair.

    Returns ``(cq, score, n_capped)``: ``cq`` (K, V + 2) int rows ``[pair, track, pick_0 ..
    pick_{V-1}]`` (pick = global limb-candidate index or -1), ``score`` (K,), and the number
    of (pair, track) enumerations that hit the cap.

    With ``maximal_only`` only maximal bundles are listed: Bron-Kerbosch with pivoting on
    bitsets over the pair's limb candidates (one bit each, any number of them), per track
    over the candidates with temporal edges to it and once untracked over all of them. When
    one such enumeration finds more than ``max_bundles`` (> 0) bundles it is dropped and
    replaced by a greedy cover of at most one bundle per limb candidate (see
    :func:`_greedy_bundles`), so no frame's cost explodes in a crowd. Otherwise every bundle
    is listed (exhaustive depth-first search), as the public C++ release does.
    """
    P = boff.shape[0]
    cap = 512
    cq = np.empty((cap, V + 2), np.int64)
    K = 0
    n_capped = 0
    picks = np.full(V, -1, np.int64)
    it = np.empty(V, np.int64)
    nb_max = 1
    for p in range(P):
        nb_max = max(nb_max, boff[p, V] - boff[p, 0])
    Wm = (nb_max + _WB - 1) // _WB
    adj = np.zeros((nb_max, Wm), np.int64)
    allowed = np.zeros(Wm, np.int64)
    sP = np.zeros((V + 2, Wm), np.int64)
    sX = np.zeros((V + 2, Wm), np.int64)
    sC = np.zeros((V + 2, Wm), np.int64)
    rv = np.zeros(V + 2, np.int64)
    members = np.zeros(V + 2, np.int64)
    pset = np.zeros(Wm, np.int64)
    covered = np.zeros(Wm, np.int64)
    deg = np.zeros(nb_max)
    members_all = np.zeros(nb_max, np.int64)
    for p in range(P):
        b0 = boff[p, 0]
        nb = boff[p, V] - b0
        if nb == 0:
            continue
        if maximal_only:
            W = (nb + _WB - 1) // _WB
            for t in range(-1, T):
                n_allowed = 0
                for w in range(W):
                    allowed[w] = 0
                for i in range(nb):
                    if t >= 0:
                        ok = _bone_temp(temp, t, bone_a, bone_b, b0 + i) >= 0.0
                    else:
                        # untracked: only the limb candidates that no track explains
                        ok = True
                        if claim > 0.0:
                            for t2 in range(T):
                                if _bone_temp(temp, t2, bone_a, bone_b, b0 + i) >= claim:
                                    ok = False
                                    break
                    if ok:
                        allowed[i // _WB] |= 1 << (i % _WB)
                        n_allowed += 1
                if n_allowed == 0:
                    continue
                # adjacency among the allowed candidates only: O(allowed^2), not O(nb^2)
                n_list = 0
                for i in range(nb):
                    if (allowed[i // _WB] >> (i % _WB)) & 1:
                        members_all[n_list] = i
                        n_list += 1
                for ii in range(n_list):
                    i = members_all[ii]
                    for w in range(W):
                        adj[i, w] = 0
                    vi = node_view[bone_a[b0 + i]]
                    for kk in range(ii):
                        k = members_all[kk]
                        if node_view[bone_a[b0 + k]] != vi and _bone_epi(E, bone_a, bone_b, b0 + i, b0 + k) >= 0.0:
                            adj[i, k // _WB] |= 1 << (k % _WB)
                            adj[k, i // _WB] |= 1 << (i % _WB)
                K0 = K
                found = 0
                capped = False
                lvl = 0
                for w in range(W):
                    sP[0, w] = allowed[w]
                    sX[0, w] = 0
                new_level = True
                while lvl >= 0:
                    if new_level:
                        # pivot: the vertex of P | X with most neighbours in P
                        best_u = -1
                        best_c = -1
                        for w in range(W):
                            x = sP[lvl, w] | sX[lvl, w]
                            while x:
                                low = x & -x
                                x &= ~low
                                u = w * _WB + _bit_index(low)
                                c = 0
                                for w2 in range(W):
                                    c += _popcount(sP[lvl, w2] & adj[u, w2])
                                if c > best_c:
                                    best_c = c
                                    best_u = u
                        for w in range(W):
                            sC[lvl, w] = sP[lvl, w] & ~adj[best_u, w]
                        new_level = False
                    ww = -1
                    for w in range(W):
                        if sC[lvl, w]:
                            ww = w
                            break
                    if ww < 0:
                        lvl -= 1
                        continue
                    low = sC[lvl, ww] & -sC[lvl, ww]
                    sC[lvl, ww] &= ~low
                    vtx = ww * _WB + _bit_index(low)
                    rv[lvl] = vtx
                    emptyP = True
                    emptyX = True
                    for w in range(W):
                        sP[lvl + 1, w] = sP[lvl, w] & adj[vtx, w]
                        sX[lvl + 1, w] = sX[lvl, w] & adj[vtx, w]
                        if sP[lvl + 1, w]:
                            emptyP = False
                        if sX[lvl + 1, w]:
                            emptyX = False
                    sP[lvl, ww] &= ~low
                    sX[lvl, ww] |= low
                    if emptyP:
                        if emptyX:
                            found += 1
                            if max_bundles > 0 and found > max_bundles:
                                capped = True
                                break
                            cq, cap, K = _emit_set(cq, cap, K, V, p, t, rv, lvl + 1, b0, bone_a, node_view,
                                                   picks)
                        continue
                    lvl += 1
                    new_level = True
                if capped:
                    n_capped += 1
                    K = K0
                    cq, cap, K = _greedy_bundles(cq, cap, K, V, p, t, nb, W, adj, allowed, b0, bone_a, bone_paf,
                                                 node_view, picks, members, pset, covered, deg)
            continue
        for t in range(-1, T):
            # every bundle: exhaustive depth-first search over views
            d = 0
            it[0] = -2
            while d >= 0:
                it[d] += 1
                if it[d] >= boff[p, d + 1] - boff[p, d]:
                    picks[d] = -1
                    d -= 1
                    continue
                if it[d] >= 0:
                    kk = boff[p, d] + it[d]
                    ok = t < 0 or _bone_temp(temp, t, bone_a, bone_b, kk) >= 0.0
                    if ok:
                        for u in range(d):
                            if picks[u] >= 0 and _bone_epi(E, bone_a, bone_b, picks[u], kk) < 0.0:
                                ok = False
                                break
                    if not ok:
                        continue
                    picks[d] = kk
                else:
                    picks[d] = -1
                if d < V - 1:
                    d += 1
                    it[d] = -2
                    continue
                anyp = False
                for u in range(V):
                    if picks[u] >= 0:
                        anyp = True
                        break
                if anyp:
                    cq, cap, K = _emit(cq, cap, K, V, p, t, picks)
    cq = cq[:K]
    score = np.empty(K)
    for i in range(K):
        score[i] = clique_score(cq[i, 0], cq[i, 1], cq[i, 2:], bone_a, bone_b, bone_paf, E, temp, params)
    return cq, score, n_capped


# --------------------------------------------------------------------------------------
# compatibility checks between nodes and persons
# --------------------------------------------------------------------------------------


@njit(cache=True)
def _joint_compat(pn, P, v, j, n, j2p_off, j2o, E):
    """-1 if node n (joint j, view v) conflicts with person P, else the number of supporting edges."""
    cur = pn[P, j, v]
    if cur != -1 and cur != n:
        return -1
    count = 0
    for q in range(j2p_off[j], j2p_off[j + 1]):
        m = pn[P, j2o[q], v]
        if m == -1:
            continue
        if E[n, m] > 0.0:
            count += 1
        else:
            return -1
    for u in range(pn.shape[2]):
        if u == v:
            continue
        m = pn[P, j, u]
        if m == -1:
            continue
        if E[n, m] > 0.0:
            count += 1
        else:
            return -1
    return count


@njit(cache=True)
def _person_compat_view_counts(pn, ptrk, M, S, v, T, pairs, E, temp, tvalid, tsize, fragment_max):
    """Evidence for merging persons M < S in view v: ``(supports, parsing_misses)``, or
    ``(-1, 0)`` on a hard conflict (two nodes of one joint, a broken temporal edge, a track
    pair neither of which is a fragment).

    Two tracked persons merge only when one of their tracks is a fragment (at most
    ``fragment_max`` valid joints); tracked joints must keep their temporal edges. A PAF pair
    whose two joints M and S hold in this view without a parsing edge between them is a
    *miss*, not a conflict: short limbs (mid-hip to hip spans 6-30 px at a few metres) often
    have no PAF score in some views.
    """
    if S < T and min(tsize[ptrk[M]] if ptrk[M] >= 0 else 0, tsize[ptrk[S]] if ptrk[S] >= 0 else 0) > fragment_max:
        return -1, 0
    J = pn.shape[1]
    count = 0
    misses = 0
    for j in range(J):
        if pn[M, j, v] != -1 and pn[S, j, v] != -1 and pn[M, j, v] != pn[S, j, v]:
            return -1, 0
    for side in range(2):
        tr = ptrk[M] if side == 0 else ptrk[S]
        other = S if side == 0 else M
        if tr < 0:
            continue
        for j in range(J):
            n = pn[other, j, v]
            if n != -1 and tvalid[tr, j]:
                if temp[tr, n] > 0.0:
                    count += 1
                else:
                    return -1, 0
    for p in range(pairs.shape[0]):
        a = pairs[p, 0]
        b = pairs[p, 1]
        for side in range(2):
            if side == 0:
                na = pn[M, a, v]
                nb = pn[S, b, v]
            else:
                na = pn[S, a, v]
                nb = pn[M, b, v]
            if na >= 0 and nb >= 0:
                if E[na, nb] > 0.0:
                    count += 1
                else:
                    misses += 1
    return count, misses


@njit(cache=True)
def _person_compat_view(pn, ptrk, M, S, v, T, pairs, E, temp, tvalid, tsize, fragment_max):
    """-1 if persons M < S cannot be merged in view v (a hard conflict), else the number of
    supporting edges (parsing misses are weighed over all views by :func:`_person_compat`)."""
    return _person_compat_view_counts(pn, ptrk, M, S, v, T, pairs, E, temp, tvalid, tsize, fragment_max)[0]


@njit(cache=True)
def _person_compat(pn, ptrk, M, S, T, pairs, E, temp, tvalid, tsize, fragment_max):
    """-1 if persons M < S cannot be merged, else the number of supporting edges: no hard
    conflict in any view (see :func:`_person_compat_view_counts`), every cross-view pair of
    their nodes of one joint joined by an edge, and fewer parsing misses than supports."""
    J = pn.shape[1]
    V = pn.shape[2]
    count = 0
    misses = 0
    for v in range(V):
        c, m = _person_compat_view_counts(pn, ptrk, M, S, v, T, pairs, E, temp, tvalid, tsize, fragment_max)
        if c < 0:
            return -1
        count += c
        misses += m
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
                if E[n1, n2] > 0.0:
                    count += 1
                else:
                    return -1
    if misses >= count:
        return -1
    return count


@njit(cache=True)
def _merge(pn, owner, alive, ptrk, tsize, tperson, M, S):
    """Move person S into M; M keeps the larger of the two tracks (the other goes unseen)."""
    for j in range(pn.shape[1]):
        for v in range(pn.shape[2]):
            n = pn[S, j, v]
            if n != -1:
                pn[M, j, v] = n
                owner[n] = M
                pn[S, j, v] = -1
    if ptrk[S] >= 0:
        if ptrk[M] < 0 or tsize[ptrk[S]] > tsize[ptrk[M]]:
            if ptrk[M] >= 0:
                tperson[ptrk[M]] = -1
            ptrk[M] = ptrk[S]
            tperson[ptrk[S]] = M
        else:
            tperson[ptrk[S]] = -1
    ptrk[S] = -1
    alive[S] = False


@njit(cache=True)
def _assign(pn, owner, P, v, a, b, na, nb):
    pn[P, a, v] = na
    pn[P, b, v] = nb
    owner[na] = P
    owner[nb] = P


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


@njit(cache=True)
def _is_in(arr, n, x):
    for e in range(n):
        if arr[e] == x:
            return True
    return False


@njit(cache=True)
def _votes(picks, bone_a, bone_b, owner, exclude0, n_ex0, exclude1, n_ex1, out):
    """Owner votes of the bundle's joint-a and joint-b nodes.

    ``out`` (8,) receives fst_a, fst_b, fstcnt_a, fstcnt_b, sec_a, sec_b, seccnt_a, seccnt_b
    (-1 / 0 when none): the persons owning most and second-most of the bundle's nodes of
    each joint. Persons listed in ``exclude*`` are not counted as second.
    """
    V = picks.shape[0]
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


@njit(cache=True)
def _grow_persons(pn, ptrk, alive, ex0, ex1, mark, cand):
    """The per-person arrays of :func:`assign_bundles` with twice the room."""
    P = pn.shape[0]
    P2 = 2 * P
    pn2 = np.full((P2, pn.shape[1], pn.shape[2]), -1, np.int64)
    pn2[:P] = pn
    ptrk2 = np.full(P2, -1, np.int64)
    ptrk2[:P] = ptrk
    alive2 = np.zeros(P2, np.bool_)
    alive2[:P] = alive
    ex02 = np.empty(P2, np.int64)
    ex02[:P] = ex0
    ex12 = np.empty(P2, np.int64)
    ex12[:P] = ex1
    mark2 = np.zeros(P2, np.int64)
    mark2[:P] = mark
    cand2 = np.empty(P2, np.int64)
    cand2[:P] = cand
    return pn2, ptrk2, alive2, ex02, ex12, mark2, cand2


# --------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------


def solve_bundles(T, off, cnt, boff, bone_a, bone_b, bone_paf, node_view, pairs, j2p_off, j2o, E, temp, params,
                  min_check_count, min_assign_count, maximal_only, tvalid, fragment_max, max_bundles=0,
                  claim=0.0, stats=None):
    """Enumerate bundles and assign 2D nodes to persons (see :func:`assign_bundles`).

    ``max_bundles``: cap of one (pair, track) enumeration (see :func:`enumerate_cliques`;
    0 = none). ``stats``: optional dict that receives ``bundles`` (how many were proposed)
    and ``capped`` (how many enumerations fell back to the greedy cover).
    """
    V = boff.shape[1] - 1
    cq, score, n_capped = enumerate_cliques(V, T, boff, bone_a, bone_b, bone_paf, node_view, E, temp, params,
                                            maximal_only, max_bundles, claim)
    if stats is not None:
        stats["bundles"] = int(len(score))
        stats["capped"] = int(n_capped)
    order = np.argsort(-score, kind="stable")  # numpy's sort is much faster than numba's
    tsize = tvalid.sum(axis=1).astype(np.int64) if T else np.zeros(0, np.int64)
    return assign_bundles(T, off, cnt, bone_a, bone_b, bone_paf, pairs, j2p_off, j2o, E, temp, params,
                          min_check_count, min_assign_count, cq, score, order, tvalid, tsize, fragment_max)


@njit(cache=True)
def assign_bundles(T, off, cnt, bone_a, bone_b, bone_paf, pairs, j2p_off, j2o, E, temp, params,
                   min_check_count, min_assign_count, cq, cq_s, order, tvalid, tsize, fragment_max):
    """Assign 2D nodes to persons, taking bundles in ``order`` (best first).

    Returns (person_nodes (P, J, V) flat node or -1, person_track (P,) track slot or -1,
    alive (P,) bool, owner (N,) person or -1).
    """
    V = cnt.shape[0]
    J = cnt.shape[1]
    N = E.shape[0]
    K = cq.shape[0]
    # storage for re-proposed bundles (bounded; extra proposals are dropped)
    rcap = 4 * K + 64 * V + 64
    r_cq = np.empty((rcap, V + 2), np.int64)
    heap = np.empty(rcap, np.int64)
    hkeys = np.empty(rcap)
    hsize = 0
    R = 0

    Pcap = T + 32  # grows with the persons started (see _grow_persons)
    pn = np.full((Pcap, J, V), -1, np.int64)
    ptrk = np.full(Pcap, -1, np.int64)
    alive = np.zeros(Pcap, np.bool_)
    tperson = np.arange(T)  # person holding each track (-1 once merged away)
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
            p = r_cq[ridx, 0]
            t = -1
            for v in range(V):
                picks[v] = r_cq[ridx, 2 + v]
        else:
            ci = order[ptr]
            ptr += 1
            p = cq[ci, 0]
            t = cq[ci, 1]
            for v in range(V):
                picks[v] = cq[ci, 2 + v]
        a = pairs[p, 0]
        b = pairs[p, 1]
        n_picked = 0
        for v in range(V):
            if picks[v] >= 0:
                n_picked += 1
        if n_picked == 0:
            continue
        # fast path: every node already belongs to one person (and to the bundle's track
        # person, if any) -> nothing to do
        first = -2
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
        if t >= 0 and tperson[t] < 0:
            t = -1  # that track was merged into another person: plain bundle
        if same_owner and (t < 0 or first == tperson[t]):
            continue
        for v in range(V):
            reduced[v] = -1
        push = False

        if t >= 0:
            P = tperson[t]
            ok = True
            for v in range(V):
                k = picks[v]
                if k < 0:
                    continue
                if (_joint_compat(pn, P, v, a, bone_a[k], j2p_off, j2o, E) < 0
                        or _joint_compat(pn, P, v, b, bone_b[k], j2p_off, j2o, E) < 0):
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
                        _assign(pn, owner, P, v, a, b, bone_a[k], bone_b[k])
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
                _votes(picks, bone_a, bone_b, owner, ex0, n_ex0, ex1, n_ex1, votes)
                fst0, fst1, fc0, fc1 = votes[0], votes[1], votes[2], votes[3]
                sec0, sec1, sc0, sc1 = votes[4], votes[5], votes[6], votes[7]
                if fc0 == 0 and fc1 == 0:
                    # case 1: nothing assigned yet -> join a compatible person or start one.
                    # Only persons owning a neighbour node (same joint in another view, or a
                    # PAF-adjacent joint in the same view) can have a supporting edge.
                    best_p = -1
                    best_c = -1
                    stamp += 1
                    n_cand = 0
                    for v in range(V):
                        k = picks[v]
                        if k < 0:
                            continue
                        for side in range(2):
                            jj = a if side == 0 else b
                            n0 = bone_a[k] if side == 0 else bone_b[k]
                            for u in range(V):  # same joint, other views
                                if u == v:
                                    continue
                                for c in range(cnt[u, jj]):
                                    m = off[u, jj] + c
                                    o = owner[m]
                                    if o >= 0 and mark[o] != stamp and E[n0, m] > 0.0:
                                        mark[o] = stamp
                                        cand[n_cand] = o
                                        n_cand += 1
                            for qq in range(j2p_off[jj], j2p_off[jj + 1]):  # PAF neighbours, same view
                                oj = j2o[qq]
                                for c in range(cnt[v, oj]):
                                    m = off[v, oj] + c
                                    o = owner[m]
                                    if o >= 0 and mark[o] != stamp and E[n0, m] > 0.0:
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
                            c1 = _joint_compat(pn, P, v, a, bone_a[k], j2p_off, j2o, E)
                            if c1 < 0:
                                c_tot = -1
                                break
                            c2 = _joint_compat(pn, P, v, b, bone_b[k], j2p_off, j2o, E)
                            if c2 < 0:
                                c_tot = -1
                                break
                            c_tot += c1 + c2
                        if c_tot >= min_check_count and c_tot > best_c:
                            best_c = c_tot
                            best_p = P
                    if best_p < 0:
                        if n_persons == Pcap:
                            pn, ptrk, alive, ex0, ex1, mark, cand = _grow_persons(pn, ptrk, alive, ex0, ex1, mark,
                                                                                   cand)
                            Pcap = pn.shape[0]
                        best_p = n_persons
                        n_persons += 1
                        alive[best_p] = True
                    for v in range(V):
                        k = picks[v]
                        if k >= 0:
                            _assign(pn, owner, best_p, v, a, b, bone_a[k], bone_b[k])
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
                            if pn[M, ju, v] == -1 and _joint_compat(pn, M, v, ju, nu, j2p_off, j2o, E) >= 0:
                                pn[M, ju, v] = nu
                                owner[nu] = M
                        elif (assigned == -1 and fcv >= 2 and scv == 0
                              and (pn[M, jv, v] == -1 or pn[M, jv, v] == nv)
                              and (pn[M, ju, v] == -1 or pn[M, ju, v] == nu)
                              and _joint_compat(pn, M, v, a, bone_a[k], j2p_off, j2o, E) >= 0
                              and _joint_compat(pn, M, v, b, bone_b[k], j2p_off, j2o, E) >= 0):
                            _assign(pn, owner, M, v, a, b, bone_a[k], bone_b[k])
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
                        if (_joint_compat(pn, M, v, a, na, j2p_off, j2o, E) < 0
                                or _joint_compat(pn, M, v, b, nb, j2p_off, j2o, E) < 0):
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
                            _assign(pn, owner, M, v, a, b, na, nb)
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
                            if _person_compat(pn, ptrk, M, S, T, pairs, E, temp, tvalid, tsize, fragment_max) >= 0:
                                _merge(pn, owner, alive, ptrk, tsize, tperson, M, S)
                            elif i == 0:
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
                        conflict[v] = _person_compat_view(pn, ptrk, M, S, v, T, pairs, E, temp, tvalid, tsize,
                                                          fragment_max) < 0
                        if conflict[v]:
                            n_conf += 1
                    if n_conf == 0 and _person_compat(pn, ptrk, M, S, T, pairs, E, temp, tvalid, tsize, fragment_max) >= 0:
                        _merge(pn, owner, alive, ptrk, tsize, tperson, M, S)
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
                        if R < rcap:
                            r_cq[R, 0] = p
                            r_cq[R, 1] = -1
                            for v in range(V):
                                r_cq[R, 2 + v] = picks[v] if (picks[v] >= 0 and conflict[v]) else -1
                            s = clique_score(p, -1, r_cq[R, 2:], bone_a, bone_b, bone_paf, E, temp, params)
                            hsize = _heap_push(heap, hkeys, hsize, R, s)
                            R += 1
                        for v in range(V):
                            reduced[v] = picks[v] if (picks[v] >= 0 and not conflict[v]) else -1
                        push = True
                    elif n_picked > 1:
                        for v in range(V):
                            if picks[v] < 0 or R >= rcap:
                                continue
                            r_cq[R, 0] = p
                            r_cq[R, 1] = -1
                            for u in range(V):
                                r_cq[R, 2 + u] = -1
                            r_cq[R, 2 + v] = picks[v]
                            s = clique_score(p, -1, r_cq[R, 2:], bone_a, bone_b, bone_paf, E, temp, params)
                            hsize = _heap_push(heap, hkeys, hsize, R, s)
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
                    r_cq[R, 0] = p
                    r_cq[R, 1] = -1
                    r_cq[R, 2:] = reduced
                    s = clique_score(p, -1, reduced, bone_a, bone_b, bone_paf, E, temp, params)
                    hsize = _heap_push(heap, hkeys, hsize, R, s)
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
