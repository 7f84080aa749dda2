"""Shape of a tracked person from the bone lengths of its 3D skeleton.

The skeleton's limb lengths (BODY25 joint-centre pairs, :data:`BONE_PAIRS`: limbs, shoulder,
hip and ear width, feet; no trunk segment, whose length changes as the spine bends) do not
depend on the pose, so the shape is fitted to their medians over the track's first frames
and then held. For anny the shape is the 6-value phenotype in [0, 1]; the lengths of the model's rest
BODY25 landmarks are linearised around the default phenotype by finite differences (7
evaluations, once per process), then Gauss-Newton refinements at the solution; each
evaluation reads only the landmarks' points, affine in anny's blendshape coefficients
(``rest_points_affine``), not a whole rest body (3 against 10 ms);
E_beta = lambda_beta |phenotype - 0.5|^2 keeps unobserved directions at the default.
Lengths in metres.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from appliance.skeletons import body25 as B25

_J = B25.JOINT_INDEX
#: pose-independent BODY25 segments: limbs, shoulder and hip width, trunk, head, feet
BONE_PAIRS: tuple[tuple[int, int], ...] = tuple((_J[a], _J[b]) for a, b in (
    ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"), ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
    ("r_hip", "r_knee"), ("r_knee", "r_ankle"), ("l_hip", "l_knee"), ("l_knee", "l_ankle"),
    ("r_shoulder", "l_shoulder"), ("r_hip", "l_hip"), ("r_ear", "l_ear"), ("r_ankle", "r_bigtoe"),
    ("l_ankle", "l_bigtoe"), ("r_ankle", "r_heel"), ("l_ankle", "l_heel"),
))
#: weight of each segment's squared length error (limbs count most)
PAIR_WEIGHTS = np.array([1.0] * 8 + [1.0, 0.5, 0.3, 0.3, 0.3, 0.3, 0.3])
_FD_STEP = 0.1


class ShapeEstimator:
    """Phenotype (anny) or betas from skeleton bone lengths; see module docstring."""

    def __init__(self, model, kin, lambda_beta: float = 0.01, lambda_b3d: float = 10.0, iterations: int = 3):
        self.model = model
        self.kin = kin
        self.lambda_beta = float(lambda_beta)
        #: the length residuals are weighted like the 3D joint term (metres^2)
        self.lambda_b3d = float(lambda_b3d)
        self.iterations = int(iterations)
        self.dim = len(model.phenotype_labels)
        self.default = self._default()
        self._basis = None
        self._affine = None  # (point ids, template, offsets) of the BODY25 landmarks' points
        from appliance.fitting.fitter import model_regressors

        self._body25 = model_regressors(model)["body25"]

    def _default(self) -> np.ndarray:
        if self.model.name == "anny":
            from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE

            return np.array(DEFAULT_PHENOTYPE, dtype=np.float64)
        return np.zeros(self.dim)

    def warm_up(self) -> None:
        """Build the finite-difference basis now (about 7 rest bodies; anny is imported)."""
        if self._basis is None:
            self._basis = self._jacobian(self.default)

    def _bounds(self):
        return (0.0, 1.0) if self.model.name == "anny" else (-3.0, 3.0)

    def rest(self, shape: np.ndarray, keep: bool = True):
        """Rest body of ``shape``; ``keep=False`` for a one-off (not cached by the model)."""
        return self.model.rest(torch.tensor(np.asarray(shape, dtype=np.float32)[None]), keep=keep)

    def default_rest(self):
        return self.rest(self.default)

    def model_lengths(self, shape: np.ndarray, keep: bool = True) -> np.ndarray:
        """(pairs,) segment lengths of the rest body of ``shape`` (metres). For a model whose
        rest points are affine in its blendshape coefficients (anny: ``rest_points_affine``)
        only the BODY25 landmarks' points are evaluated, not a whole rest body."""
        if hasattr(self.model, "rest_points_affine"):
            if self._affine is None:
                ids = self._body25.point_indices
                self._affine = (ids, *self.model.rest_points_affine(ids))
            ids, template, offsets = self._affine
            coeffs = self.model.blendshape_coefficients(torch.tensor(np.asarray(shape, dtype=np.float32)[None]))
            points = template + np.tensordot(coeffs[0].double().numpy(), offsets, axes=1)
            pts = self._body25.apply(points, ids)
        else:
            pts = self._body25.apply(self.rest(shape, keep).points()[0].numpy().astype(np.float64))
        a, b = np.array(BONE_PAIRS).T
        return np.linalg.norm(pts[a] - pts[b], axis=1)

    @staticmethod
    def bone_lengths(joints: np.ndarray, min_confidence: float = 0.05) -> np.ndarray:
        """(pairs,) segment lengths of one (25, 4) skeleton; NaN where a joint is missing."""
        j = np.asarray(joints, dtype=np.float64)
        ok = np.isfinite(j[:, :3]).all(1) & (np.nan_to_num(j[:, 3]) > min_confidence)
        a, b = np.array(BONE_PAIRS).T
        d = np.linalg.norm(j[a, :3] - j[b, :3], axis=1)
        return np.where(ok[a] & ok[b], d, np.nan)

    def _jacobian(self, at: np.ndarray, keep: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Segment lengths at ``at`` and their finite-difference Jacobian; ``keep=False`` at
        the iterations' one-off shapes (only the basis at the default shape is cached)."""
        base = self.model_lengths(at, keep)
        lo, hi = self._bounds()
        cols = []
        for i in range(self.dim):
            step = _FD_STEP if at[i] + _FD_STEP <= hi else -_FD_STEP
            p = at.copy()
            p[i] += step
            cols.append((self.model_lengths(p, keep) - base) / step)
        return base, np.stack(cols, 1)

    def estimate(self, lengths: np.ndarray):
        """Rest body (P = 1) whose BODY25 segments best match ``lengths`` ((frames, pairs), NaN
        allowed: the median over frames of each observed segment is used)."""
        lengths = np.atleast_2d(np.asarray(lengths, dtype=np.float64))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)           # a segment never seen stays NaN
            target = np.nanmedian(lengths, axis=0) if np.isfinite(lengths).any() else np.full(lengths.shape[1], np.nan)
        ok = np.isfinite(target)
        if ok.sum() < 3:
            return self.default_rest()
        if self._basis is None:
            self._basis = self._jacobian(self.default)
        lo, hi = self._bounds()
        phen = self.default.copy()
        base, Jl = self._basis
        for it in range(self.iterations):
            w = self.lambda_b3d * PAIR_WEIGHTS[ok]
            A = Jl[ok] * w[:, None] ** 0.5
            r = (target[ok] - base[ok]) * w ** 0.5
            H = A.T @ A + self.lambda_beta * np.eye(self.dim)
            g = A.T @ r - self.lambda_beta * (phen - self.default)
            phen = np.clip(phen + np.linalg.solve(H, g), lo, hi)
            if it + 1 < self.iterations:
                base, Jl = self._jacobian(phen, keep=False)
        return self.rest(phen, keep=False)
