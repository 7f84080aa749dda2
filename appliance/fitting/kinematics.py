"""Joint-space kinematics for fitting: forward kinematics, landmarks and their analytic
Jacobians with respect to the SMPL-X-layout parameters (numpy, float64, batched over people).

The maths is the body model's own forward kinematics (anny's ``local-ref`` parameterization,
see :func:`appliance.bodymodels.anny_model.local_ref_fk`; the SMPL-X backend is the same with
identity reference orientations): for bone c with parent p, posed global rotation
G_c = G_p U_p^T D_c U_c and head t_c = t_p + G_p U_p^T q_c, root G_0 = U_0^T D_0 U_0,
t_0 = U_0^T transl; skinning transforms T_c = [G_c R_c^T | t_c - G_c R_c^T h_c] (R, h the rest
bone orientation and head). A landmark is a fixed combination of skinned points collapsed
onto the bones (:class:`appliance.bodymodels.anny_model.LandmarkBasis`):
L_l = sum_k T_k (a_lk + w_lk [e_l; 0]), e_l the rest-frame expression offset.

Jacobians. Rotating bone f's subtree by a small world rotation w about its head c_f moves a
landmark by w x V_lf with V_lf = sum_{k in subtree(f)} T_k a~_lk - c_f sum_{k in subtree(f)} w_lk.
The bone's local rotation D_f = exp(s theta) (s = the joint's share, see
:mod:`appliance.fitting.layout`) changes with the parameter theta as
exp(theta + d) ~ exp(J_l(theta) d) exp(theta), which is the world rotation
w = Q_p J_l(s theta) s d, Q_p = G_p U_p^T (U_0^T for the root). The translation moves every
landmark by U_0^T d; expression weight e moves landmark l by (sum_k w_lk G_k R_k^T) e_le.

Units: metres, radians, world frame (the frame the root translation and orientation are in).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from appliance.fitting.layout import BoneDrive, ParamLayout, bone_drive


@njit(cache=True)
def _chain_transforms(Krot, k_t, parents, order, G, t):
    """Posed global rotations G (B, J, 3, 3) and heads t (B, J, 3) down the tree, in place:
    for each bone c of ``order`` (parents before children; the root's rows are set by the
    caller) G_c = G_p Krot_c, t_c = t_p + G_p k_t_c, p its parent."""
    for b in range(G.shape[0]):
        for i in range(order.shape[0]):
            c = order[i]
            p = parents[c]
            for r in range(3):
                g0, g1, g2 = G[b, p, r, 0], G[b, p, r, 1], G[b, p, r, 2]
                for s in range(3):
                    G[b, c, r, s] = g0 * Krot[b, c, 0, s] + g1 * Krot[b, c, 1, s] + g2 * Krot[b, c, 2, s]
                t[b, c, r] = t[b, p, r] + g0 * k_t[b, c, 0] + g1 * k_t[b, c, 1] + g2 * k_t[b, c, 2]


@njit(cache=True)
def _fill_block(S, q_of, f_of, bone_of, bsub, heads, M, local_rows, local_cols, add, U0, out):
    """One Jacobian block (B, k, 3 rows, n columns), zeroed by the caller, in place: for each
    (landmark, driven bone) pair i of the block, d landmark / d the bone's 3 parameters is
    -[V]_x M_f with V = S_q - bsub_i * head (see the module docstring); pairs whose ``add``
    is set add to the cell (a bone that drives two joints), after every plain write. Then the
    translation columns (0..2): U_0^T."""
    B = out.shape[0]
    for b in range(B):
        for phase in range(2):
            for i in range(local_rows.shape[0]):
                if add[i] != (phase == 1):
                    continue
                q, f, r = q_of[i], f_of[i], local_rows[i]
                hb = bone_of[i]
                v0 = S[b, q, 0] - bsub[i] * heads[b, hb, 0]
                v1 = S[b, q, 1] - bsub[i] * heads[b, hb, 1]
                v2 = S[b, q, 2] - bsub[i] * heads[b, hb, 2]
                for comp in range(3):
                    col = local_cols[i, comp]
                    m0, m1, m2 = M[b, f, 0, comp], M[b, f, 1, comp], M[b, f, 2, comp]
                    j0 = v2 * m1 - v1 * m2
                    j1 = v0 * m2 - v2 * m0
                    j2 = v1 * m0 - v0 * m1
                    if phase == 1:
                        out[b, r, 0, col] += j0
                        out[b, r, 1, col] += j1
                        out[b, r, 2, col] += j2
                    else:
                        out[b, r, 0, col] = j0
                        out[b, r, 1, col] = j1
                        out[b, r, 2, col] = j2
        for r in range(out.shape[1]):
            for row in range(3):
                for c in range(3):
                    out[b, r, row, c] = U0[c, row]


@njit(cache=True)
def _fill_expression(vals, ex_rows, ex_cols, out):
    """out[b, ex_rows[i], row, ex_cols[e]] = vals[b, i, e, row] (the expression columns)."""
    for b in range(vals.shape[0]):
        for i in range(ex_rows.shape[0]):
            for e in range(ex_cols.shape[0]):
                for row in range(3):
                    out[b, ex_rows[i], row, ex_cols[e]] = vals[b, i, e, row]


def warm_up_kernels() -> None:
    """Compile (or load from numba's cache beside this file) the kernels above with the
    argument types the fitter passes (``appliance warmup`` runs it)."""
    f8, i8 = np.float64, np.int64
    G, t = np.zeros((1, 2, 3, 3)), np.zeros((1, 2, 3))
    _chain_transforms(np.zeros((1, 2, 3, 3)), np.zeros((1, 2, 3)), np.array([-1, 0], i8), np.array([1], i8), G, t)
    one = np.zeros(1, i8)
    _fill_block(np.zeros((1, 1, 3)), one, one, one, np.zeros(1, f8), np.zeros((1, 1, 3)), np.zeros((1, 1, 3, 3)),
                one, np.zeros((1, 3), i8), np.zeros(1, bool), np.eye(3), np.zeros((1, 1, 3, 3)))
    _fill_expression(np.zeros((1, 1, 1, 3)), one, one, np.zeros((1, 1, 3, 3)))


# ----------------------------------------------------------------------------- SO(3)

def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices [v]_x."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def _so3_coefficients(v: np.ndarray, small: float):
    th2 = (v * v).sum(-1)
    th = np.sqrt(th2)
    tiny = th < small
    ths = np.where(tiny, 1.0, th)
    return th, th2, tiny, ths


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (radians) -> (..., 3, 3) rotation matrices (Rodrigues:
    R = I + a [v]_x + b [v]_x^2 with a = sin(t)/t, b = (1 - cos(t))/t^2, t = |v|)."""
    v = np.asarray(v, dtype=np.float64)
    th, th2, tiny, ths = _so3_coefficients(v, 1e-8)
    a = np.where(tiny, 1.0, np.sin(ths) / ths)[..., None, None]
    b = np.where(tiny, 0.5, (1.0 - np.cos(ths)) / ths ** 2)[..., None, None]
    K = skew(v)
    # [v]_x^2 = v v^T - |v|^2 I
    K2 = v[..., :, None] * v[..., None, :] - th2[..., None, None] * np.eye(3)
    return np.eye(3) + a * K + b * K2


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors (radians, |v| <= pi)."""
    from appliance.sim.motion import rotmat_to_rotvec

    return rotmat_to_rotvec(np.asarray(R, dtype=np.float64))


def left_jacobian(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) left Jacobian of SO(3): exp(v + d) ~ exp(J_l(v) d) exp(v)."""
    v = np.asarray(v, dtype=np.float64)
    th, th2, tiny, ths = _so3_coefficients(v, 1e-6)
    a = np.where(tiny, 0.5, (1.0 - np.cos(ths)) / ths ** 2)[..., None, None]
    b = np.where(tiny, 1.0 / 6.0, (ths - np.sin(ths)) / ths ** 3)[..., None, None]
    K2 = v[..., :, None] * v[..., None, :] - th2[..., None, None] * np.eye(3)
    return np.eye(3) + a * skew(v) + b * K2


# ----------------------------------------------------------------------------- shapes

@dataclass
class BodyShape:
    """The rest-dependent constants of one person (fixed while the shape is held)."""

    #: (S,) the backend's shape parameters (anny: phenotype).
    shape: np.ndarray
    #: (J, 3) rest bone heads; (J, 3, 3) rest bone orientations.
    heads: np.ndarray
    rest_rot: np.ndarray
    #: (J, 3) U_p^T q_c: the bone's head offset in its parent's reference axes (row 0 unused).
    k_t: np.ndarray
    #: (n, 4) collapsed landmark coefficients a_lk of the (landmark, bone) pairs of
    #: :attr:`Kinematics.pairs` (see module docstring).
    coeffs: np.ndarray


@dataclass
class ShapeBatch:
    """:class:`BodyShape` arrays of B people stacked on a leading axis."""

    heads: np.ndarray
    rest_rot: np.ndarray
    k_t: np.ndarray
    coeffs: np.ndarray

    @classmethod
    def stack(cls, shapes: list[BodyShape]) -> "ShapeBatch":
        return cls(np.stack([s.heads for s in shapes]), np.stack([s.rest_rot for s in shapes]),
                   np.stack([s.k_t for s in shapes]), np.stack([s.coeffs for s in shapes]))


@dataclass
class Posed:
    """Posed bones of B people."""

    #: (B, J, 3, 3) posed global bone rotations G; (B, J, 3) posed bone heads t.
    rot: np.ndarray
    heads: np.ndarray
    #: (B, J, 3, 3) / (B, J, 3) skinning transforms (rotation G R^T, translation).
    skin_rot: np.ndarray
    skin_t: np.ndarray
    #: (B, F, 3) the parameters' rotation vectors per driven bone (share applied).
    drive_rotvec: np.ndarray


@dataclass
class Evaluated:
    """The kinematics of B people at one parameter vector each (:meth:`Kinematics.evaluate`):
    posed bones, (B, n, 3) pair contributions T_k a~_lk, (B, K, 3) landmarks (metres, world)."""

    posed: Posed
    contributions: np.ndarray
    landmarks: np.ndarray

    def where(self, mask: np.ndarray, other: "Evaluated") -> "Evaluated":
        """Person b from ``self`` where ``mask[b]``, else from ``other``."""
        def pick(a, b):
            return np.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

        p, q = self.posed, other.posed
        fields = ("rot", "heads", "skin_rot", "skin_t", "drive_rotvec")
        posed = Posed(*(pick(getattr(p, f), getattr(q, f)) for f in fields))
        return Evaluated(posed, pick(self.contributions, other.contributions),
                         pick(self.landmarks, other.landmarks))


class Kinematics:
    """Kinematics of one body model restricted to a landmark set and a parameter layout.

    ``landmarks`` is a :class:`appliance.bodymodels.landmarks.LandmarkRegressor` (K points:
    e.g. BODY25 + 2 x hand21 + face68); ``layout`` the parameter vector
    (:class:`appliance.fitting.layout.ParamLayout`). Everything is computed on the sparse
    (landmark, bone) pairs with a non-zero skinning weight (a few per landmark), not on the
    dense K x J grid.
    """

    def __init__(self, model, landmarks, layout: ParamLayout):
        import scipy.sparse as sp

        self.model = model
        self.layout = layout
        self.landmarks = landmarks
        K = self.num_landmarks = len(landmarks.names)
        self.parents = np.asarray(model.bone_parents, dtype=np.int64)
        J = len(self.parents)
        self.num_bones = J
        self.U = np.asarray(model.reference_orientations, dtype=np.float64)
        depth = np.zeros(J, dtype=np.int64)
        for c in range(1, J):  # parents come before children (anny's and SMPL-X's order)
            depth[c] = depth[self.parents[c]] + 1
        self.levels = [np.nonzero(depth == d)[0] for d in range(1, int(depth.max()) + 1)]
        self._order = np.concatenate(self.levels).astype(np.int64) if self.levels else np.zeros(0, np.int64)
        self.drive: BoneDrive = bone_drive(model, layout)
        F = len(self.drive.bones)
        desc = np.zeros((J, F))  # desc[k, f]: bone k is in the subtree of driven bone f
        for f, b in enumerate(self.drive.bones):
            for k in range(J):
                a = k
                while a >= 0 and a != b:
                    a = self.parents[a]
                desc[k, f] = float(a == b)
        self.desc = desc
        # constant reference rotations U_p^T U_c of the bones the parameters do not drive
        Up = self.U[self.parents]
        self._k_rot_rest = np.swapaxes(Up, -1, -2) @ self.U
        # the skinning structure of the landmarks: point -> (bone, weight) terms
        idx = np.asarray(landmarks.indices)
        cw = np.asarray(landmarks.weights, dtype=np.float64)
        kk, ss = np.nonzero(cw > 0)
        pid = idx[kk, ss]
        pw = np.asarray(model.point_weights, dtype=np.float64)[pid]  # (t, k)
        pb = np.asarray(model.point_bone_indices)[pid]
        term_l = np.repeat(kk, pw.shape[1])
        term_b = pb.reshape(-1)
        term_w = (cw[kk, ss][:, None] * pw).reshape(-1)
        keep = term_w > 0
        key = term_l[keep] * J + term_b[keep]
        uniq, inverse = np.unique(key, return_inverse=True)
        #: (landmark, bone) pairs
        self.pair_l = uniq // J
        self.pair_k = uniq % J
        n = len(uniq)
        self._term_pair = inverse
        self._term_point = np.repeat(pid, pw.shape[1])[keep]
        self._term_w = term_w[keep]
        self.pair_w = np.bincount(inverse, self._term_w, minlength=n)  # w_lk
        self._sum_l = sp.csr_matrix((np.ones(n), (self.pair_l, np.arange(n))), shape=(K, n))
        blend = np.zeros((J, K))
        blend[self.pair_k, self.pair_l] = self.pair_w
        self.blend = blend
        self.blend_sub = blend.T @ desc  # (K, F)
        # (landmark, driven bone) pairs where the landmark moves with the bone
        seen, second = set(), np.zeros(F, dtype=bool)
        for f, p in enumerate(self.drive.params):
            second[f] = int(p) in seen
            seen.add(int(p))
        ql, qf = np.nonzero(self.blend_sub > 1e-12)
        self._pairs = (ql, qf, second[qf])
        # subtree sums: row (l, f) sums the pairs (l, k) with k below f
        rows, cols = [], []
        lookup = {}
        for i, (l, k) in enumerate(zip(self.pair_l, self.pair_k)):
            lookup.setdefault(int(l), []).append((i, int(k)))
        for r, (l, f) in enumerate(zip(ql, qf)):
            for i, k in lookup[int(l)]:
                if desc[k, f]:
                    rows.append(r)
                    cols.append(i)
        self._sum_sub = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ql), n))
        # expressions: per landmark (K, E, 3) rest offsets
        E = len(model.expression_labels)
        self.expr_slice = layout.slice("expression")
        expr = np.zeros((K, E, 3))
        slots = np.asarray(model._expression_slot)[pid]
        sel = slots >= 0
        if sel.any():
            bs = np.asarray(model._expression_bs, dtype=np.float64)[:, slots[sel]]  # (E, m, 3)
            np.add.at(expr, kk[sel], (cw[kk[sel], ss[sel]][None, :, None] * bs).transpose(1, 0, 2))
        self.expression = expr
        self.expressive = np.nonzero(np.abs(expr).max(axis=(1, 2)) > 0)[0]
        self._expr_flat = np.swapaxes(expr[self.expressive], 0, 1).reshape(E, -1)  # (E, k*3)
        ex_set = np.zeros(K, dtype=bool)
        ex_set[self.expressive] = True
        self._pair_ex = np.nonzero(ex_set[self.pair_l])[0]
        slot = np.full(K, -1)
        slot[self.expressive] = np.arange(len(self.expressive))
        self._pair_ex_slot = slot[self.pair_l[self._pair_ex]]

    # ------------------------------------------------------------------ shapes
    def body_shape(self, rest) -> BodyShape:
        """Constants of one person from a :class:`appliance.bodymodels.base.RestBody` (P = 1)."""
        bp = rest.bone_poses[0].numpy().astype(np.float64)
        h = bp[:, :3, 3]
        R = bp[:, :3, :3]
        A = np.concatenate([np.eye(3)[None], self.U[1:] @ np.swapaxes(R[1:], -1, -2)])
        q_off = np.einsum("jab,jb->ja", A[self.parents], h - h[self.parents])
        k_t = np.einsum("jba,jb->ja", self.U[self.parents], q_off)  # U_p^T q_off
        k_t[0] = 0.0
        pts = rest.points()[0].numpy().astype(np.float64)[self._term_point]  # (terms, 3)
        n = len(self.pair_l)
        coeffs = np.zeros((n, 4))
        for i in range(3):
            coeffs[:, i] = np.bincount(self._term_pair, self._term_w * pts[:, i], minlength=n)
        coeffs[:, 3] = self.pair_w
        return BodyShape(rest.phenotypes[0].numpy().astype(np.float64), h, R, k_t, coeffs)

    def with_offsets(self, shape: BodyShape, offsets: np.ndarray) -> BodyShape:
        """``shape`` with landmark l's rest position moved by ``offsets[l]`` ((K, 3) metres,
        the rest frame; NaN rows = 0): every (l, k) pair's coefficient gains w_lk * offset_l,
        so the posed landmark moves by (sum_k w_lk G_k R_k^T) offset_l, rigidly with its bones.
        The Jacobians need no change (they read the coefficients)."""
        off = np.nan_to_num(np.asarray(offsets, dtype=np.float64))
        coeffs = shape.coeffs.copy()
        coeffs[:, :3] += self.pair_w[:, None] * off[self.pair_l]
        return BodyShape(shape.shape, shape.heads, shape.rest_rot, shape.k_t, coeffs)

    def landmark_rotations(self, posed: Posed, landmarks: np.ndarray) -> np.ndarray:
        """(B, k, 3, 3) blended skinning rotations sum_k w_lk G_k R_k^T of ``landmarks``: they
        take a rest-frame offset of the landmark to the world (see :meth:`with_offsets`)."""
        wts = self.blend[:, landmarks]  # (J, k)
        return np.einsum("jk,bjxy->bkxy", wts, posed.skin_rot)

    # ------------------------------------------------------------------ forward
    def forward(self, shapes: ShapeBatch, x: np.ndarray) -> Posed:
        """Pose B people: ``x`` (B, N) parameter vectors -> :class:`Posed`."""
        B = x.shape[0]
        J = self.num_bones
        d = self.drive
        rv = x[:, d.params[:, None] + np.arange(3)] * d.share[None, :, None]  # (B, F, 3)
        Krot = np.broadcast_to(self._k_rot_rest, (B, J, 3, 3)).copy()
        Up_t = np.swapaxes(self.U[self.parents[d.bones]], -1, -2)
        Krot[:, d.bones] = Up_t @ rotvec_to_matrix(rv) @ self.U[d.bones]
        par = self.parents
        G = np.empty((B, J, 3, 3))
        t = np.empty((B, J, 3))
        U0 = self.U[0]
        G[:, 0] = U0.T @ rotvec_to_matrix(rv[:, 0]) @ U0 if d.bones[0] == 0 else Krot[:, 0]
        t[:, 0] = x[:, 0:3] @ U0
        _chain_transforms(Krot, np.ascontiguousarray(shapes.k_t, dtype=np.float64), par, self._order, G, t)
        skin_rot = G @ np.swapaxes(shapes.rest_rot, -1, -2)
        skin_t = t - (skin_rot @ shapes.heads[..., None])[..., 0]
        return Posed(G, t, skin_rot, skin_t, rv)

    def _contributions(self, shapes: ShapeBatch, posed: Posed, x: np.ndarray) -> np.ndarray:
        """(B, n, 3): T_k a~_lk for the (landmark, bone) pairs."""
        a = shapes.coeffs  # (B, n, 4)
        pk = self.pair_k
        Rk = posed.skin_rot[:, pk]  # (B, n, 3, 3)
        a3 = a[..., :3].copy()
        if len(self.expressive):
            off = (x[:, self.expr_slice] @ self._expr_flat).reshape(len(x), len(self.expressive), 3)
            pe = self._pair_ex
            a3[:, pe] += off[:, self._pair_ex_slot] * self.pair_w[pe, None]
        return (Rk @ a3[..., None])[..., 0] + posed.skin_t[:, pk] * a[..., 3:4]

    def _landmark_sums(self, C: np.ndarray) -> np.ndarray:
        B, n, _ = C.shape
        flat = np.ascontiguousarray(np.swapaxes(C, 0, 1).reshape(n, B * 3))
        return np.swapaxes((self._sum_l @ flat).reshape(-1, B, 3), 0, 1)

    def points(self, shapes: ShapeBatch, x: np.ndarray, posed: Posed | None = None) -> np.ndarray:
        """(B, K, 3) landmarks (metres, world)."""
        posed = posed or self.forward(shapes, x)
        return self._landmark_sums(self._contributions(shapes, posed, x))

    def evaluate(self, shapes: ShapeBatch, x: np.ndarray) -> "Evaluated":
        """Everything :func:`block_jacobians` needs at ``x`` that does not depend on the blocks:
        the posed bones, the pairs' contributions and the landmarks (B, K, 3) metres, world."""
        posed = self.forward(shapes, x)
        C = self._contributions(shapes, posed, x)
        return Evaluated(posed, C, self._landmark_sums(C))

    def drive_frames(self, posed: Posed) -> np.ndarray:
        """(B, F, 3, 3) M_f = Q_p J_l(s theta) s per driven bone: a parameter change d of bone f
        is the world rotation M_f d about its head (see the module docstring)."""
        d = self.drive
        B, F = posed.rot.shape[0], len(d.bones)
        par = self.parents[d.bones]
        Q = np.empty((B, F, 3, 3))
        root = par < 0
        Q[:, root] = self.U[0].T
        nr = ~root
        Q[:, nr] = posed.rot[:, par[nr]] @ self.U[par[nr]][None].swapaxes(-1, -2)
        return (Q @ left_jacobian(posed.drive_rotvec)) * d.share[None, :, None, None]

    def _pair_jacobians(self, posed: Posed, S: np.ndarray, pl: np.ndarray, pf: np.ndarray) -> np.ndarray:
        """(B, q, 3 param components, 3 rows): d landmark pl / d the rotation parameters of
        driven bone pf, from the subtree sums S (B, q, 3) (see the module docstring)."""
        d = self.drive
        # V_lf = sum over the subtree of f of C_lk - c_f * (subtree weight)
        V = S - self.blend_sub[pl, pf][None, :, None] * posed.heads[:, d.bones[pf]]
        Mp = self.drive_frames(posed)[:, pf]
        # -[V]_x M, row by row
        v0, v1, v2 = (V[..., i, None] for i in range(3))
        M0, M1, M2 = Mp[:, :, 0], Mp[:, :, 1], Mp[:, :, 2]
        return np.stack([v2 * M1 - v1 * M2, v0 * M2 - v2 * M0, v1 * M0 - v0 * M1], -1)

    def points_and_jacobian(self, shapes: ShapeBatch, x: np.ndarray, active: np.ndarray | None = None
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Landmarks (B, K, 3) and their Jacobian (B, K, 3, N) w.r.t. the parameters.

        ``active`` (K,) bool limits the Jacobian's rows to some landmarks (others are 0).
        """
        posed = self.forward(shapes, x)
        C = self._contributions(shapes, posed, x)  # (B, n, 3)
        L = self._landmark_sums(C)
        B = x.shape[0]
        K = self.num_landmarks
        J = self.num_bones
        d = self.drive
        pl, pf, pc = self._pairs
        n = C.shape[1]
        flat = np.ascontiguousarray(np.swapaxes(C, 0, 1).reshape(n, B * 3))
        S = np.swapaxes((self._sum_sub @ flat).reshape(-1, B, 3), 0, 1)  # (B, q, 3)
        if active is not None:
            keep = active[pl]
            pl, pf, pc, S = pl[keep], pf[keep], pc[keep], S[:, keep]
        Jp = self._pair_jacobians(posed, S, pl, pf)  # (B, q, comp, row)
        Jac = np.zeros((B, K, self.layout.size, 3))
        first = ~pc
        li = np.repeat(pl[first], 3)
        ci = (d.params[pf[first], None] + np.arange(3)).reshape(-1)
        Jac[:, li, ci] = Jp[:, first].reshape(B, -1, 3)
        if pc.any():
            li = np.repeat(pl[pc], 3)
            ci = (d.params[pf[pc], None] + np.arange(3)).reshape(-1)
            Jac[:, li, ci] += Jp[:, pc].reshape(B, -1, 3)
        rows = np.arange(K) if active is None else np.nonzero(active)[0]
        Jac[:, rows, 0:3] = self.U[0]  # d L / d transl = U_0^T (stored transposed: [.., param, row])
        ex = self.expressive if active is None else self.expressive[active[self.expressive]]
        if len(ex):
            rb = (posed.skin_rot.reshape(B, J, 9).transpose(0, 2, 1) @ self.blend[:, ex])  # (B, 9, k)
            rb = rb.transpose(0, 2, 1).reshape(B, len(ex), 3, 3)
            Jac[:, ex, self.expr_slice] = np.swapaxes(rb @ np.swapaxes(self.expression[ex], 1, 2)[None], 2, 3)
        return L, np.swapaxes(Jac, 2, 3)


@dataclass
class JacobianBlock:
    """The non-zero part of the landmark Jacobian for one group of landmarks."""

    rows: np.ndarray  # (k,) landmark indices
    cols: np.ndarray  # (n,) parameter indices
    # scatter plan: pair selection, local row, local column (3 per pair), add (True) or write
    pairs: np.ndarray
    local_rows: np.ndarray
    local_cols: np.ndarray
    add: np.ndarray
    ex_rows: np.ndarray  # local rows of the expressive landmarks
    ex_landmarks: np.ndarray  # their landmark indices
    ex_cols: np.ndarray  # local columns of the expression weights
    # per pair: its driven bone (index into the drive), that bone's index, its subtree weight
    pair_f: np.ndarray
    pair_bone: np.ndarray
    pair_bsub: np.ndarray


def plan_blocks(kin: Kinematics, groups: list[np.ndarray]) -> list[JacobianBlock]:
    """Jacobian blocks for groups of landmark indices (see :meth:`Kinematics.block_jacobians`)."""
    pl, pf, pc = kin._pairs
    d = kin.drive
    ex_cols_all = np.r_[kin.expr_slice]
    out = []
    for rows in groups:
        rows = np.asarray(rows, dtype=np.int64)
        in_block = np.isin(pl, rows)
        sel = np.nonzero(in_block)[0]
        pair_cols = (d.params[pf[sel], None] + np.arange(3)).reshape(-1)
        ex_l = kin.expressive[np.isin(kin.expressive, rows)]
        cols = np.unique(np.concatenate([np.arange(3), pair_cols] + ([ex_cols_all] if len(ex_l) else [])))
        col_pos = {int(c): i for i, c in enumerate(cols)}
        row_pos = {int(r): i for i, r in enumerate(rows)}
        local_rows = np.array([row_pos[int(pl[i])] for i in sel], dtype=np.int64)
        local_cols = np.array([[col_pos[int(c)] for c in d.params[pf[i]] + np.arange(3)] for i in sel],
                              dtype=np.int64).reshape(-1, 3)
        out.append(JacobianBlock(
            rows=rows, cols=cols, pairs=sel, local_rows=local_rows, local_cols=local_cols, add=pc[sel],
            ex_rows=np.array([row_pos[int(r)] for r in ex_l], dtype=np.int64), ex_landmarks=ex_l,
            ex_cols=np.array([col_pos[int(c)] for c in ex_cols_all], dtype=np.int64) if len(ex_l) else np.zeros(0, np.int64),
            pair_f=pf[sel].astype(np.int64), pair_bone=d.bones[pf[sel]].astype(np.int64),
            pair_bsub=np.ascontiguousarray(kin.blend_sub[pl[sel], pf[sel]], dtype=np.float64),
        ))
    return out


def block_jacobians(kin: Kinematics, shapes: ShapeBatch, x: np.ndarray, blocks: list[JacobianBlock],
                    evaluated: Evaluated | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Landmarks (B, K, 3) and, per block, its Jacobian (B, k, 3, n) over the block's columns
    (the same numbers as :meth:`Kinematics.points_and_jacobian`, without the zeros).
    ``evaluated``: :meth:`Kinematics.evaluate` at ``x`` when the caller has it (not recomputed)."""
    ev = evaluated if evaluated is not None else kin.evaluate(shapes, x)
    posed, C, L = ev.posed, ev.contributions, ev.landmarks
    B = x.shape[0]
    pl, pf, _ = kin._pairs
    need = np.unique(np.concatenate([b.pairs for b in blocks])) if blocks else np.zeros(0, np.int64)
    n = C.shape[1]
    flat = np.ascontiguousarray(np.swapaxes(C, 0, 1).reshape(n, B * 3))
    S = np.ascontiguousarray(np.swapaxes((kin._sum_sub[need] @ flat).reshape(-1, B, 3), 0, 1))  # (B, q, 3)
    M = np.ascontiguousarray(kin.drive_frames(posed))
    heads = np.ascontiguousarray(posed.heads)
    where = np.full(len(pl), -1, dtype=np.int64)
    where[need] = np.arange(len(need))
    J_all = kin.num_bones
    U0 = np.ascontiguousarray(kin.U[0], dtype=np.float64)
    out = []
    for blk in blocks:
        Jb = np.zeros((B, len(blk.rows), 3, len(blk.cols)))
        _fill_block(S, where[blk.pairs], blk.pair_f, blk.pair_bone, blk.pair_bsub, heads, M,
                    blk.local_rows, blk.local_cols, blk.add, U0, Jb)
        if len(blk.ex_rows):
            ex = blk.ex_landmarks
            rb = (posed.skin_rot.reshape(B, J_all, 9).transpose(0, 2, 1) @ kin.blend[:, ex])
            rb = rb.transpose(0, 2, 1).reshape(B, len(ex), 3, 3)
            vals = np.swapaxes(rb @ np.swapaxes(kin.expression[ex], 1, 2)[None], 2, 3)  # (B, k, E, 3)
            _fill_expression(np.ascontiguousarray(vals), blk.ex_rows, blk.ex_cols, Jb)
        out.append(Jb)
    return L, out
