"""Bundle adjustment of a camera rig and the board poses that calibrated it.

Unknowns: per camera its intrinsics ``fx fy cx cy k1 k2 p1 p2 k3`` (pixels; OpenCV
radial-tangential distortion of normalized coordinates) and its world-to-camera pose
``x_cam = R X + t`` (metres); per board pose its board-to-reference pose ``X = R_b X_board +
t_b``. Observations: chessboard corners in pixels (OpenCV convention). The reference frame is
the frame of camera ``fixed_camera`` (its pose is held, which removes the gauge freedom; the
metric scale comes from the board's known square size).

Solver: Levenberg-Marquardt on the robust (Huber, ``huber_px``) reprojection cost. The
Jacobian blocks are central finite differences computed for all cameras (or all poses) at
once -- a residual depends on one camera and one pose only, so perturbing parameter ``k`` of
every camera together gives column ``k`` of every camera block -- and the normal equations are
reduced onto the cameras with the Schur complement of the 6 x 6 pose blocks, so one step costs
a dense solve of size 15 x cameras whatever the number of board poses. That is the sparse
structure ``scipy.optimize.least_squares`` would exploit with ``jac_sparsity``, without its
generic sparse linear algebra (for 6 cameras and 300 poses a step is a 90 x 90 solve).
Rotations are updated multiplicatively (``R <- exp([d]x) R``), so no parametrization is
singular.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

#: Intrinsic parameters per camera, in order.
INTRINSICS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
#: Parameters per camera: 9 intrinsics, 3 rotation (radians, left increment), 3 translation (m).
NCAM = 15
#: Parameters per board pose: 3 rotation, 3 translation.
NPOSE = 6


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (Rodrigues, radians)."""
    w = np.asarray(w, dtype=np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3), accurate near 0 and pi."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def distort_project(intr: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points ``Xc`` (N, 3) with per-point intrinsics (N, 9)."""
    x = Xc[:, 0] / Xc[:, 2]
    y = Xc[:, 1] / Xc[:, 2]
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intr.T
    r2 = x * x + y * y
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([fx * xd + cx, fy * yd + cy], axis=1)


@dataclass
class Observations:
    """Corner observations, sorted by camera: ``cam`` (N,) camera index, ``pose`` (N,) pose
    index, ``Xb`` (N, 3) board-frame corner (m), ``uv`` (N, 2) detected pixels, ``weight`` (N,)
    relative weight (1 / variance of the corner, default 1)."""

    cam: np.ndarray
    pose: np.ndarray
    Xb: np.ndarray
    uv: np.ndarray
    weight: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.weight is None:
            self.weight = np.ones(len(self.cam))
        order = np.lexsort((self.pose, self.cam))
        self.weight = np.asarray(self.weight, dtype=np.float64)[order]
        self.cam = np.asarray(self.cam, dtype=np.int64)[order]
        self.pose = np.asarray(self.pose, dtype=np.int64)[order]
        self.Xb = np.asarray(self.Xb, dtype=np.float64)[order]
        self.uv = np.asarray(self.uv, dtype=np.float64)[order]

    def __len__(self) -> int:
        return len(self.cam)

    def subset(self, keep: np.ndarray) -> "Observations":
        return Observations(self.cam[keep], self.pose[keep], self.Xb[keep], self.uv[keep], self.weight[keep])


@dataclass
class RigState:
    """Cameras ``intr`` (C, 9), ``Rc`` (C, 3, 3), ``tc`` (C, 3) and board poses ``Rp`` (P, 3, 3),
    ``tp`` (P, 3) (board to reference frame)."""

    intr: np.ndarray
    Rc: np.ndarray
    tc: np.ndarray
    Rp: np.ndarray
    tp: np.ndarray

    def copy(self) -> "RigState":
        return RigState(self.intr.copy(), self.Rc.copy(), self.tc.copy(), self.Rp.copy(), self.tp.copy())


@dataclass
class BundleResult:
    """Outcome of :func:`bundle_adjust`: the refined state, per-observation residual norms
    (pixels), iterations, seconds, initial and final RMS (pixels)."""

    state: RigState
    residuals: np.ndarray
    iterations: int
    seconds: float
    rms_initial: float
    rms: float
    history: list = field(default_factory=list)


def _world(state: RigState, obs: Observations) -> np.ndarray:
    return np.einsum("nij,nj->ni", state.Rp[obs.pose], obs.Xb) + state.tp[obs.pose]


def _to_camera(state: RigState, obs: Observations, Xw: np.ndarray, slices) -> np.ndarray:
    Xc = np.empty_like(Xw)
    for c, s in enumerate(slices):
        Xc[s] = Xw[s] @ state.Rc[c].T + state.tc[c]
    return Xc


def _slices(obs: Observations, C: int) -> list[slice]:
    bounds = np.searchsorted(obs.cam, np.arange(C + 1))
    return [slice(int(bounds[c]), int(bounds[c + 1])) for c in range(C)]


def predict(state: RigState, obs: Observations) -> np.ndarray:
    """Predicted pixels (N, 2) of every observation."""
    slices = _slices(obs, len(state.intr))
    Xc = _to_camera(state, obs, _world(state, obs), slices)
    return distort_project(state.intr[obs.cam], Xc)


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices of (N, 3) vectors."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def _jacobian(state: RigState, obs: Observations, slices):
    """Analytic Jacobian blocks: Jc (N, 2, 15) wrt the observation's camera (intrinsics, left
    rotation increment, translation), Jp (N, 2, 6) wrt its board pose; and the prediction (N, 2)."""
    N = len(obs)
    ci, pi = obs.cam, obs.pose
    Xw = _world(state, obs)
    Xc = _to_camera(state, obs, Xw, slices)
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = state.intr[ci].T
    iz = 1.0 / Xc[:, 2]
    x, y = Xc[:, 0] * iz, Xc[:, 1] * iz
    r2 = x * x + y * y
    r4 = r2 * r2
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    pred = np.stack([fx * xd + cx, fy * yd + cy], axis=1)
    Jc = np.zeros((N, 2, NCAM))
    Jc[:, 0, 0] = xd
    Jc[:, 1, 1] = yd
    Jc[:, 0, 2] = 1.0
    Jc[:, 1, 3] = 1.0
    Jc[:, 0, 4], Jc[:, 1, 4] = fx * x * r2, fy * y * r2
    Jc[:, 0, 5], Jc[:, 1, 5] = fx * x * r4, fy * y * r4
    Jc[:, 0, 6], Jc[:, 1, 6] = fx * 2 * x * y, fy * (r2 + 2 * y * y)
    Jc[:, 0, 7], Jc[:, 1, 7] = fx * (r2 + 2 * x * x), fy * 2 * x * y
    Jc[:, 0, 8], Jc[:, 1, 8] = fx * x * r4 * r2, fy * y * r4 * r2
    # d pixels / d camera point: diag(f) . d distortion / d (x, y) . d (x, y) / d Xc
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    a00 = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    a01 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
    a11 = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    D = np.empty((N, 2, 3))
    D[:, 0, 0] = fx * a00 * iz
    D[:, 0, 1] = fx * a01 * iz
    D[:, 0, 2] = -fx * (a00 * x + a01 * y) * iz
    D[:, 1, 0] = fy * a01 * iz
    D[:, 1, 1] = fy * a11 * iz
    D[:, 1, 2] = -fy * (a01 * x + a11 * y) * iz
    Jc[:, :, 12:15] = D
    Jc[:, :, 9:12] = -np.einsum("nij,njk->nik", D, _skew(Xc - state.tc[ci]))
    DR = np.einsum("nij,njk->nik", D, state.Rc[ci])
    Jp = np.empty((N, 2, NPOSE))
    Jp[:, :, 3:] = DR
    Jp[:, :, :3] = -np.einsum("nij,njk->nik", DR, _skew(Xw - state.tp[pi]))
    return Jc, Jp, pred


def _huber(e: np.ndarray, delta: float):
    """Robust cost per residual norm ``e`` and its IRLS weight."""
    cost = np.where(e <= delta, e * e, 2 * delta * e - delta * delta)
    w = np.where(e <= delta, 1.0, delta / np.maximum(e, 1e-12))
    return cost, w


def _apply(state: RigState, dc: np.ndarray, dp: np.ndarray) -> RigState:
    s = state.copy()
    s.intr = s.intr + dc[:, :9]
    s.Rc = rotation_exp(dc[:, 9:12]) @ s.Rc
    s.tc = s.tc + dc[:, 12:15]
    s.Rp = rotation_exp(dp[:, :3]) @ s.Rp
    s.tp = s.tp + dp[:, 3:]
    return s


def bundle_adjust(state: RigState, obs: Observations, fixed_camera: int = 0, fix_k3: bool = True,
                  huber_px: float = 1.0, max_iterations: int = 60, tol: float = 1e-10,
                  fixed_intrinsics: bool = False) -> BundleResult:
    """Refine cameras and board poses (see the module docstring).

    Args:
        state: initial cameras and poses (reference frame = ``fixed_camera``'s frame).
        obs: corner observations.
        fixed_camera: index of the camera whose pose is held.
        fix_k3: hold ``k3`` (at its initial value, normally 0).
        huber_px: Huber threshold of the residual norm, pixels.
        max_iterations: LM iterations at most; tol: stop when the cost falls by less than this
            fraction.
        fixed_intrinsics: hold all intrinsics.

    Returns:
        :class:`BundleResult` (residual norms in pixels, RMS over all observations).
    """
    t0 = time.perf_counter()
    C, P = len(state.intr), len(state.Rp)
    slices = _slices(obs, C)
    free = np.ones((C, NCAM), dtype=bool)
    free[fixed_camera, 9:] = False
    if fix_k3:
        free[:, 8] = False
    if fixed_intrinsics:
        free[:, :9] = False
    free_idx = np.nonzero(free.ravel())[0]

    # pairs (camera, pose) and the pairs of pairs that share a pose (for the Schur complement)
    pair_key = obs.cam * P + obs.pose
    pairs, pair_start = np.unique(pair_key, return_index=True)
    pair_start = np.r_[pair_start, len(obs)]
    if np.any(np.diff(pair_start) <= 0):
        raise ValueError("observations must be sorted by camera, then pose")
    pair_cam, pair_pose = pairs // P, pairs % P
    order = np.argsort(pair_pose, kind="stable")
    q1, q2 = [], []
    bounds = np.searchsorted(pair_pose[order], np.arange(P + 1))
    for p in range(P):
        members = order[bounds[p]:bounds[p + 1]]
        if len(members):
            a, b = np.meshgrid(members, members, indexing="ij")
            q1.append(a.ravel())
            q2.append(b.ravel())
    q1 = np.concatenate(q1) if q1 else np.zeros(0, int)
    q2 = np.concatenate(q2) if q2 else np.zeros(0, int)
    cc_index = pair_cam[q1] * C + pair_cam[q2]

    def cost_of(s: RigState):
        e = np.linalg.norm(predict(s, obs) - obs.uv, axis=1)
        return float((obs.weight * _huber(e, huber_px)[0]).sum()), e

    cost, e = cost_of(state)
    rms0 = float(np.sqrt(np.mean(e**2))) if len(e) else 0.0
    lam = 1e-3
    history = [cost]
    it = 0
    for it in range(1, max_iterations + 1):
        Jc, Jp, pred = _jacobian(state, obs, slices)
        r = pred - obs.uv
        _, w = _huber(np.linalg.norm(r, axis=1), huber_px)
        w = w * obs.weight
        # normal-equation blocks per (camera, pose) pair: observations are sorted by camera
        # then pose, so each pair is one contiguous run
        sw = np.sqrt(w)[:, None]
        Jcw = (Jc * sw[:, :, None]).reshape(-1, 2 * NCAM)
        Jpw = (Jp * sw[:, :, None]).reshape(-1, 2 * NPOSE)
        rw = r * sw
        Q = len(pairs)
        Uq = np.empty((Q, NCAM, NCAM))
        Vq = np.empty((Q, NPOSE, NPOSE))
        W = np.empty((Q, NCAM, NPOSE))
        gcq = np.empty((Q, NCAM))
        gpq = np.empty((Q, NPOSE))
        for q in range(Q):
            s0, s1 = pair_start[q], pair_start[q + 1]
            A = Jcw[s0:s1].reshape(-1, NCAM)
            B = Jpw[s0:s1].reshape(-1, NPOSE)
            rr = rw[s0:s1].ravel()
            Uq[q] = A.T @ A
            Vq[q] = B.T @ B
            W[q] = A.T @ B
            gcq[q] = A.T @ rr
            gpq[q] = B.T @ rr
        U = np.zeros((C, NCAM, NCAM))
        np.add.at(U, pair_cam, Uq)
        gc = np.zeros((C, NCAM))
        np.add.at(gc, pair_cam, gcq)
        V = np.zeros((P, NPOSE, NPOSE))
        np.add.at(V, pair_pose, Vq)
        gp = np.zeros((P, NPOSE))
        np.add.at(gp, pair_pose, gpq)
        accepted = False
        while not accepted:
            Ud = U + lam * np.einsum("cii->ci", U)[:, :, None] * np.eye(NCAM) + 1e-12 * np.eye(NCAM)
            Vd = V + lam * np.einsum("pii->pi", V)[:, :, None] * np.eye(NPOSE) + 1e-12 * np.eye(NPOSE)
            Vinv = np.linalg.inv(Vd)
            Y = np.einsum("qij,qjk->qik", W, Vinv[pair_pose])  # (Q, 15, 6)
            S = np.zeros((C * C, NCAM, NCAM))
            np.add.at(S, cc_index, -np.einsum("qij,qkj->qik", Y[q1], W[q2]))
            S = S.reshape(C, C, NCAM, NCAM).transpose(0, 2, 1, 3).reshape(C * NCAM, C * NCAM)
            for c in range(C):
                S[c * NCAM:(c + 1) * NCAM, c * NCAM:(c + 1) * NCAM] += Ud[c]
            Ygp = np.einsum("qij,qj->qi", Y, gp[pair_pose])
            rhs = gc.copy()
            for k in range(NCAM):
                rhs[:, k] -= np.bincount(pair_cam, Ygp[:, k], minlength=C)
            rhs = -rhs.ravel()
            Sf = S[np.ix_(free_idx, free_idx)]
            try:
                dfree = np.linalg.solve(Sf, rhs[free_idx])
            except np.linalg.LinAlgError:
                dfree = np.linalg.lstsq(Sf, rhs[free_idx], rcond=None)[0]
            dc = np.zeros(C * NCAM)
            dc[free_idx] = dfree
            dc = dc.reshape(C, NCAM)
            # back-substitution: dp = -Vinv (gp + sum_c W_cp^T dc)
            wt = np.einsum("qij,qi->qj", W, dc[pair_cam])
            acc = gp.copy()
            for k in range(NPOSE):
                acc[:, k] += np.bincount(pair_pose, wt[:, k], minlength=P)
            dp = -np.einsum("pij,pj->pi", Vinv, acc)
            trial = _apply(state, dc, dp)
            new_cost, new_e = cost_of(trial)
            if np.isfinite(new_cost) and new_cost < cost:
                accepted = True
                rel = (cost - new_cost) / max(cost, 1e-300)
                state, cost, e = trial, new_cost, new_e
                lam = max(lam / 3.0, 1e-9)
                history.append(cost)
            else:
                lam *= 8.0
                if lam > 1e8:
                    break
        if not accepted or rel < tol:
            break
    return BundleResult(state=state, residuals=e, iterations=it, seconds=time.perf_counter() - t0,
                        rms_initial=rms0, rms=float(np.sqrt(np.mean(e**2))) if len(e) else 0.0, history=history)
