"""Point regressors: one network's keypoints -> another layout's joints (image pixels).

Joint k of the target layout is ``sum_s w_ks p_s + scale * offset_k`` (rotated into the image
by the crop's axes): a weighted mean (weights sum to 1, so it moves with the points) of a few
source points ``p_s`` (the mapped point and its skeleton neighbours), plus an offset in the
crop's axes in units of ``scale`` (the crop side for bodies, the hand's size for hands). The
default weights are a plain mapping table (a point, or the mean of two); fitted tables come
from :func:`fit_point_regressor` on rendered studio frames (``appliance eval inference
--fit-mapping``), so joint definitions that differ between the network's annotation and
the body model (shoulders and hips on the surface vs at the bone heads, the wrist at the
crease vs at the joint) are absorbed by a per-joint linear map instead of one fixed offset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PointRegressor:
    """sources[k]: source point indices of joint k; weights[k]: their weights (sum 1);
    offsets (K, 2): offset of joint k in crop axes, units of ``scale``."""

    sources: tuple[tuple[int, ...], ...]
    weights: tuple[tuple[float, ...], ...]
    offsets: np.ndarray

    def apply(self, pts: np.ndarray, axes: np.ndarray, scale: float) -> np.ndarray:
        """(K, 2) joints px from source points (N, 2) px; ``axes`` (2, 2) image -> crop rotation."""
        pts = np.asarray(pts, float)
        return self.dense(len(pts)) @ pts + (np.asarray(self.offsets, float) * scale) @ axes

    def exact(self) -> "PointRegressor":
        """The same table with each row's first weight set to 1 - the others, so that rows sum
        to 1 exactly (a table printed to 4 decimals is off by up to ~1e-4 a row: ~0.1 px at
        1000 px, since the weights multiply image positions)."""
        w = tuple((1.0 - float(sum(r[1:])),) + tuple(float(x) for x in r[1:]) for r in self.weights)
        return PointRegressor(self.sources, w, np.asarray(self.offsets, float))

    def dense(self, n: int) -> np.ndarray:
        """(K, n) weight matrix of the table over ``n`` source points (cached per n)."""
        cache = self.__dict__.setdefault("_dense", {})
        if n not in cache:
            W = np.zeros((len(self.sources), n))
            for k, (src, w) in enumerate(zip(self.sources, self.weights)):
                np.add.at(W[k], list(src), np.asarray(w, float))
            cache[n] = W
        return cache[n]

    def table(self, names) -> str:
        """Python source of this regressor's weights and offsets (for pasting as the default)."""
        rows = []
        for n, src, w, o in zip(names, self.sources, self.weights, self.offsets):
            ws = ", ".join(f"{x:+.4f}" for x in w)
            rows.append(f"    ({tuple(int(s) for s in src)!s:24s} ({ws},), ({o[0]:+.4f}, {o[1]:+.4f})),   # {n}")
        return "\n".join(rows)


def fit_point_regressor(samples, sources, fit_x_offset: bool = True, ridge: float = 1e-3,
                        defaults: PointRegressor | None = None) -> PointRegressor:
    """Least-squares weights (summing to 1) and offsets per joint.

    ``samples``: iterable of (points (N, 2) px, axes (2, 2), scale, targets (K, 2) px, valid (K,)
    bool). ``fit_x_offset`` False keeps the across-crop offset at 0 (hands: it changes sign
    between left and right). ``ridge`` pulls the weights towards ``defaults`` (when given,
    else towards the first source), in units of the squared scale. Joints without samples
    keep the default."""
    samples = list(samples)
    K = len(sources)
    weights, offsets = [], np.zeros((K, 2))
    for k in range(K):
        src = list(sources[k])
        w0 = np.asarray(defaults.weights[k], float) if defaults is not None else np.eye(len(src))[0]
        rows, rhs = [], []
        for pts, axes, scale, tgt, valid in samples:
            if not valid[k]:
                continue
            p = np.asarray(pts, float)[src]                  # (S, 2)
            base = p[0]
            d = (p[1:] - base) / scale                         # (S-1, 2), scale-free
            y = (np.asarray(tgt[k], float) - base) / scale     # (2,)
            # offsets in crop axes: image offset = axes^T o
            cols_o = axes.T if fit_x_offset else axes.T[:, 1:2]
            A = np.concatenate([d.T, cols_o], axis=1)          # (2, S-1 + n_o)
            rows.append(A)
            rhs.append(y)
        n_o = 2 if fit_x_offset else 1
        if len(rows) < 5:
            weights.append(tuple(w0))
            if defaults is not None:
                offsets[k] = defaults.offsets[k]
            continue
        A = np.concatenate(rows)
        b = np.concatenate(rhs)
        prior = np.concatenate([w0[1:], np.zeros(n_o)])
        reg = np.sqrt(ridge * len(rows)) * np.eye(A.shape[1])
        reg[-n_o:, -n_o:] = 0.0
        sol = np.linalg.lstsq(np.concatenate([A, reg]), np.concatenate([b, reg @ prior]), rcond=None)[0]
        # one robust pass: drop residuals beyond 3x the median and solve again
        res = np.linalg.norm((A @ sol - b).reshape(-1, 2), axis=1)
        keep = np.repeat(res <= 3.0 * np.median(res) + 1e-9, 2)
        sol = np.linalg.lstsq(np.concatenate([A[keep], reg]), np.concatenate([b[keep], reg @ prior]), rcond=None)[0]
        w_rest = sol[:len(src) - 1]
        weights.append(tuple(np.concatenate([[1.0 - w_rest.sum()], w_rest])))
        if fit_x_offset:
            offsets[k] = sol[-2:]
        else:
            offsets[k] = (0.0, sol[-1])
    return PointRegressor(tuple(tuple(int(s) for s in src) for src in sources), tuple(weights), offsets)
