"""Limb fit: the arms and legs of tracked persons get fixed bone lengths (world metres).

Triangulated elbows, wrists, knees and ankles scatter along and across their bones when few
views see them or the views disagree. Like the skeleton solver of the public 4D Association
release, which fits a body template whose proportions barely change, this stage holds each
limb to template proportions scaled to the person:

- **Scale** ``s`` of a track = median over the eight limb bones of (the track's running bone
  length / the template length, ``body25.TEMPLATE_LIMB_LENGTHS``, anny's default body).
  Tracks with fewer than ``MIN_SCALE_BONES`` known limb bones are left unchanged.
- **Fit** of each chain (root, middle, end) = (shoulder, elbow, wrist) or (hip, knee, ankle):
  the root stays where it was triangulated; the middle and end joints minimize
  ``w_m |M - M_t|^2 + w_e |E - E_t|^2`` subject to ``|M - root| = s L_m`` and ``|E - M| = s L_e``
  (``M_t, E_t``: triangulated positions, ``w``: their confidences), by block coordinate
  descent over the two bone directions (each step is exact; ``sweeps`` steps). A chain whose
  end is missing only gets its middle joint moved along the bone to the exact length.

The running bone lengths (and so the scale) are fed with the unfitted joints, so the shape
estimate keeps following the measurements.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from appliance.skeletons import body25

#: A track needs at least this many known limb bone lengths to get a scale.
MIN_SCALE_BONES = 4


def chains_array() -> np.ndarray:
    """(4, 3) int64 limb chains (root, middle, end) of :data:`body25.LIMB_CHAINS`."""
    return np.asarray(body25.LIMB_CHAINS, dtype=np.int64)


def template_array() -> np.ndarray:
    """(25,) float64 template limb bone lengths (metres; 0 where no limb bone)."""
    return np.asarray(body25.TEMPLATE_LIMB_LENGTHS, dtype=np.float64)


@njit(cache=True)
def track_scale(bone_row, template, chains, min_bones):
    """Median ratio of running to template bone length over the limb bones; NaN if too few."""
    ratios = np.empty(2 * chains.shape[0])
    n = 0
    for c in range(chains.shape[0]):
        for k in range(1, 3):
            j = chains[c, k]
            b = bone_row[j]
            if np.isfinite(b) and b > 0.0 and template[j] > 0.0:
                ratios[n] = b / template[j]
                n += 1
    if n < min_bones:
        return np.nan
    return np.median(ratios[:n])


@njit(cache=True)
def _unit(x, y, z):
    n = np.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return 0.0, 0.0, 0.0, False
    return x / n, y / n, z / n, True


@njit(cache=True)
def fit_chain(S, Mt, Et, wm, we, Lm, Le, sweeps, out_m, out_e):
    """Fit middle/end joints (3,) to targets Mt, Et with fixed lengths Lm, Le from root S."""
    mx, my, mz = Mt[0], Mt[1], Mt[2]
    ex, ey, ez = Et[0], Et[1], Et[2]
    for _ in range(sweeps):
        # middle bone: rotate the (middle, end) pair rigidly about the root
        ox, oy, oz = ex - mx, ey - my, ez - mz
        cx = wm * (Mt[0] - S[0]) + we * (Et[0] - S[0] - ox)
        cy = wm * (Mt[1] - S[1]) + we * (Et[1] - S[1] - oy)
        cz = wm * (Mt[2] - S[2]) + we * (Et[2] - S[2] - oz)
        ux, uy, uz, ok = _unit(cx, cy, cz)
        if ok:
            nx, ny, nz = S[0] + Lm * ux, S[1] + Lm * uy, S[2] + Lm * uz
            ex, ey, ez = ex + nx - mx, ey + ny - my, ez + nz - mz
            mx, my, mz = nx, ny, nz
        # end bone: point it at the end target
        ux, uy, uz, ok = _unit(Et[0] - mx, Et[1] - my, Et[2] - mz)
        if ok:
            ex, ey, ez = mx + Le * ux, my + Le * uy, mz + Le * uz
    out_m[0], out_m[1], out_m[2] = mx, my, mz
    out_e[0], out_e[1], out_e[2] = ex, ey, ez


@njit(cache=True)
def fit_limbs(X, conf, alive, ptrk, bone, template, chains, sweeps, min_bones):
    """Fit the limbs of every tracked person in place.

    Args:
        X: (P, 25, 3) joints (world metres, NaN = missing), changed in place.
        conf: (P, 25) confidences (the fit's weights, floored at 1e-3).
        alive, ptrk: (P,) person alive / track slot (-1 = untracked: unchanged).
        bone: (T, 25) running bone lengths of the tracks (metres, NaN = unknown).
        template, chains: :func:`template_array`, :func:`chains_array`.
        sweeps: coordinate-descent steps per chain; min_bones: see MIN_SCALE_BONES.
    """
    P = X.shape[0]
    out_m = np.empty(3)
    out_e = np.empty(3)
    for q in range(P):
        t = ptrk[q]
        if not alive[q] or t < 0:
            continue
        s = track_scale(bone[t], template, chains, min_bones)
        if not np.isfinite(s):
            continue
        for c in range(chains.shape[0]):
            r, m, e = chains[c, 0], chains[c, 1], chains[c, 2]
            if not (np.isfinite(X[q, r, 0]) and np.isfinite(X[q, m, 0])):
                continue
            Lm = s * template[m]
            if np.isfinite(X[q, e, 0]):
                fit_chain(X[q, r], X[q, m].copy(), X[q, e].copy(), max(conf[q, m], 1e-3), max(conf[q, e], 1e-3),
                          Lm, s * template[e], sweeps, out_m, out_e)
                X[q, m] = out_m
                X[q, e] = out_e
            else:
                ux, uy, uz, ok = _unit(X[q, m, 0] - X[q, r, 0], X[q, m, 1] - X[q, r, 1], X[q, m, 2] - X[q, r, 2])
                if ok:
                    X[q, m, 0] = X[q, r, 0] + Lm * ux
                    X[q, m, 1] = X[q, r, 1] + Lm * uy
                    X[q, m, 2] = X[q, r, 2] + Lm * uz
