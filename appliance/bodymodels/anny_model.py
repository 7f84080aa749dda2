"""The anny body model (PyPI ``anny``, Apache-2.0 code, CC0 assets) as a :class:`BodyModel`.

Only anny's own default topology and rig are used (``topology="anny"``, ``rig="anny"``):
never its ``smplx``/``smpl`` topologies, which download non-commercial files. Everything
works offline once anny's model data is built; the first build takes ~1-2 min and ~1.8 GB
of RAM and is cached by anny under ``ANNY_CACHE_DIR`` (default ``<repo>/.cache/anny``, the
Makefile exports the same path); later loads take ~2 s.

Mesh: 13718 vertices, 27420 triangles (eyes and mouth cavity included), 104 bones with
articulated fingers and toes, 52 ARKit-style facial expression blendshapes.

Frames and units: the canonical frame is anny's: metres, z up, x towards the person's own
left, the person looking along -y; the rest pose is an A-pose with the pelvis near the
origin. Pose parameters are anny's ``local-ref`` deltas: for each bone a rotation about its
head, expressed in axes that are world-aligned when every parent is in the reference pose
(so "rotate the left knee by +a about +x" bends the knee the same way whatever the hips
do). The root's delta also carries the root translation (its head's canonical position).

All tensors are float32 on the CPU.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass
import os
import threading
from pathlib import Path

import numpy as np
import torch

from appliance.bodymodels.base import BodyModel, RestBody

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CACHE_DIR = REPO_ROOT / ".cache" / "anny"
DTYPE = torch.float32
#: rest bodies kept in memory per model (least recently used dropped; ~170 KB each)
REST_CACHE_SIZE = 64

_LOCK = threading.Lock()


def anny_cache_dir() -> Path:
    """Where anny caches its built model data: ``$ANNY_CACHE_DIR`` or ``<repo>/.cache/anny``."""
    return Path(os.environ.get("ANNY_CACHE_DIR") or DEFAULT_CACHE_DIR)


STATE_VERSION = 1


def _appliance_cache() -> Path:
    """Where this module caches its own anny-derived data (per anny version)."""
    import importlib.metadata

    try:
        version = importlib.metadata.version("anny")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover
        version = "unknown"
    return anny_cache_dir() / f"appliance-anny{version}"


def _atomic_save(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


@functools.lru_cache(maxsize=1)
def _build_anny():
    """The ``anny.Anny`` model itself (imports anny; built once and cached by anny)."""
    with _LOCK:
        cache = anny_cache_dir()
        cache.mkdir(parents=True, exist_ok=True)
        os.environ.setdefault("ANNY_CACHE_DIR", str(cache))
        import anny
        import anny.paths

        anny.paths.set_anny_cache_path(cache)
        model = anny.Anny(
            rig="anny",
            topology="anny",
            facial_actions="all",
            skinning_method="lbs",
        )
        return model.to(DTYPE)


def _state_from_anny(m) -> dict:
    """Everything :class:`AnnyBodyModel` needs, as plain tensors and lists."""
    import anny.paths

    labels = list(m.blendshape_labels)
    rows = [labels.index(f"facial_action:{e}") for e in m.facial_action_labels]
    coco = torch.load(anny.paths.get_anny_root_dir() / "data" / "keypoints" / "coco.pth", weights_only=True)
    base = m.base_mesh_vertex_indices
    levels, indices = m.kinematic_chain_levels, m.kinematic_chain_indices
    return {
        "version": STATE_VERSION,
        "faces": m.faces.to(torch.int64),
        "template_vertices": m.template_vertices.to(DTYPE),
        "bone_labels": list(m.bone_labels),
        "bone_parents": [int(p) for p in m.bone_parents],
        "phenotype_labels": list(m.phenotype_labels),
        "expression_labels": list(m.facial_action_labels),
        "reference_orientations": m.reference_bone_orientations.to(DTYPE),
        "chain_levels": [[int(a), int(b)] for a, b in levels],
        "chain_indices": indices.to(torch.int64),
        "vertex_bone_weights": m.vertex_bone_weights.to(DTYPE),
        "vertex_bone_indices": m.vertex_bone_indices.to(torch.int64),
        "expression_blendshapes": m.blendshapes[rows].to(DTYPE),
        "coco_names": list(coco.keys()),
        "coco_weights": torch.stack([coco[k][base].to(DTYPE) for k in coco]),
    }


@functools.lru_cache(maxsize=1)
def load_anny_model() -> "AnnyBodyModel":
    """The process-wide :class:`AnnyBodyModel`.

    The first call ever builds anny's model data (~1-2 min, cached by anny) and saves what
    this module needs to ``<ANNY_CACHE_DIR>/appliance-anny<version>/``; later processes load that file
    without importing anny (fast). anny itself is imported again only for a phenotype whose
    rest shape is not cached on disk yet (see :meth:`AnnyBodyModel.rest`).
    """
    path = _appliance_cache() / f"state_v{STATE_VERSION}.pt"
    state = None
    if path.exists():
        try:
            state = torch.load(path, weights_only=True)
        except Exception:  # a corrupt/partial cache file: rebuild it
            state = None
    if state is None or state.get("version") != STATE_VERSION:
        state = _state_from_anny(_build_anny())
        _atomic_save(state, path)
    return AnnyBodyModel(state)


def local_ref_fk(chain, rest_bone_poses, rotations, root_translation, reference_orientations):
    """Forward kinematics of anny's ``local-ref`` parameterization with batched matmuls.

    Same maths as ``anny.utils.kinematics.forward_kinematic(..., "local-ref", U)`` (the
    posed pose of bone c is W_c = W_p K_c with K_c = [U_p^T D_c U_c | U_p^T (q_c - q_p)],
    q the reference heads, W_0 = [U_0^T D_0 U_0 | U_0^T d_0]), written with torch.matmul
    (several times faster on a CPU). Returns (transforms = W P^-1, poses = W), (B, J, 4, 4).
    """
    levels, (local, order, inverse, parent) = chain
    R = rest_bone_poses[..., :3, :3]
    h = rest_bone_poses[..., :3, 3]
    U = reference_orientations
    b = rotations.shape[0]
    if R.shape[0] != b:
        R = R.expand(b, -1, -1, -1)
        h = h.expand(b, -1, -1)
    # reference head offsets q_c - q_p = A_p (h_c - h_p), A_p = U_p R_p^T (A_0 = I)
    h_off = h - h[:, parent]
    A = U[None, 1:] @ R[:, 1:].transpose(-1, -2)
    A = torch.cat([torch.eye(3, dtype=R.dtype).expand(b, 1, 3, 3), A], 1)
    q_off = (A[:, parent] @ h_off[..., None])[..., 0]
    Upt = U[parent].transpose(-1, -2)  # (J, 3, 3)
    K_rot = Upt[None] @ rotations @ U[None]
    K_t = (Upt[None] @ q_off[..., None])[..., 0]
    K = torch.zeros((b, R.shape[1], 4, 4), dtype=R.dtype)
    K[..., :3, :3] = K_rot
    K[..., :3, 3] = K_t
    K[..., 3, 3] = 1.0
    W0 = torch.zeros((b, 4, 4), dtype=R.dtype)
    U0t = U[0].transpose(-1, -2)
    W0[:, :3, :3] = U0t @ rotations[:, 0] @ U[0]
    W0[:, :3, 3] = root_translation @ U[0]
    W0[:, 3, 3] = 1.0
    Ko = K[:, order]
    chain_w = [W0[:, None]]
    for first, last in levels[1:]:
        chain_w.append(chain_w[-1][:, local[first:last]] @ Ko[:, first:last])
    W = torch.cat(chain_w, 1)[:, inverse]
    T_rot = W[..., :3, :3] @ R.transpose(-1, -2)
    T = torch.zeros_like(W)
    T[..., :3, :3] = T_rot
    T[..., :3, 3] = W[..., :3, 3] - (T_rot @ h[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T, W


class AnnyBodyModel(BodyModel):
    """Batched rest shapes, forward kinematics and skinning on top of an ``anny.Anny``."""

    name = "anny"

    def __init__(self, state: dict) -> None:
        self.faces = state["faces"]
        self.num_vertices = int(state["template_vertices"].shape[0])
        self.bone_labels = list(state["bone_labels"])
        self.bone_parents = [int(p) for p in state["bone_parents"]]
        self.num_bones = len(self.bone_labels)
        self.bone_index = {name: i for i, name in enumerate(self.bone_labels)}
        self.phenotype_labels = list(state["phenotype_labels"])
        self.expression_labels = list(state["expression_labels"])
        self.reference_orientations = state["reference_orientations"]
        self._chain = ([tuple(x) for x in state["chain_levels"]], state["chain_indices"])
        self.coco_weights = {n: state["coco_weights"][i].numpy() for i, n in enumerate(state["coco_names"])}

        # Skinning weights of the points: vertices, then one point per bone head.
        w = state["vertex_bone_weights"]
        idx = state["vertex_bone_indices"]
        k = w.shape[1]
        head_w = torch.zeros((self.num_bones, k), dtype=DTYPE)
        head_w[:, 0] = 1.0
        head_idx = torch.zeros((self.num_bones, k), dtype=torch.int64)
        head_idx[:, 0] = torch.arange(self.num_bones)
        self.point_weights = torch.cat([w, head_w])
        self.point_bone_indices = torch.cat([idx, head_idx])
        self.num_points = self.num_vertices + self.num_bones

        # Facial expression blendshapes, restricted to the vertices they move.
        face_bs = state["expression_blendshapes"]  # (E, V, 3)
        moved = face_bs.abs().amax(dim=(0, 2)) > 1e-7
        self.expression_vertex_ids = torch.nonzero(moved).flatten()
        self._expression_bs = face_bs[:, self.expression_vertex_ids].contiguous()  # (E, Vf, 3)
        slot = torch.full((self.num_points,), -1, dtype=torch.int64)
        slot[self.expression_vertex_ids] = torch.arange(len(self.expression_vertex_ids))
        self._expression_slot = slot
        self._rest_cache: OrderedDict[bytes, RestBody] = OrderedDict()

    @property
    def anny(self):
        """The underlying ``anny.Anny`` (imported and loaded on first use only)."""
        return _build_anny()

    # ------------------------------------------------------------------ rest shapes
    @torch.no_grad()
    def rest(self, phenotypes: torch.Tensor, keep: bool = True) -> RestBody:
        """Rest bodies for (P, 6) phenotypes (gender, age, muscle, weight, height, proportions
        in [0, 1], anny's definitions); cached per distinct phenotype row, in memory (the
        ``REST_CACHE_SIZE`` last used) and on disk. ``keep=False``: a one-off phenotype (the
        shape estimator's intermediate steps): read from the caches if there, else computed
        and neither kept in memory nor written to disk (an always-on fitter would otherwise
        grow both with every new track)."""
        phen = torch.as_tensor(phenotypes, dtype=DTYPE).reshape(-1, len(self.phenotype_labels))
        out_v, out_p = [], []
        for row in phen:
            key = row.numpy().tobytes()
            hit = self._rest_cache.get(key)
            if hit is None:
                hit = self._rest_from_disk(key)
            if hit is None:
                hit = self._rest_one(row[None])
                if keep:
                    _atomic_save({"vertices": hit.vertices, "bone_poses": hit.bone_poses,
                                  "phenotype": hit.phenotypes}, self._rest_path(key))
            if keep or key in self._rest_cache:
                self._rest_cache[key] = hit
                self._rest_cache.move_to_end(key)
                while len(self._rest_cache) > REST_CACHE_SIZE:
                    self._rest_cache.popitem(last=False)
            out_v.append(hit.vertices)
            out_p.append(hit.bone_poses)
        return RestBody(torch.cat(out_v), torch.cat(out_p), phen.clone())

    @staticmethod
    def _rest_path(key: bytes) -> Path:
        import hashlib

        return _appliance_cache() / "rest" / f"{hashlib.sha1(key).hexdigest()}.pt"

    def _rest_from_disk(self, key: bytes) -> RestBody | None:
        path = self._rest_path(key)
        if not path.exists():
            return None
        try:
            d = torch.load(path, weights_only=True)
            return RestBody(d["vertices"], d["bone_poses"], d["phenotype"])
        except Exception:
            return None

    def _rest_one(self, phen: torch.Tensor) -> RestBody:
        """Rest body of one phenotype computed by anny, on one thread (cached results must
        not depend on the thread count)."""
        before = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._rest_one_anny(phen)
        finally:
            torch.set_num_threads(before)

    def blendshape_coefficients(self, phen: torch.Tensor) -> torch.Tensor:
        """(P, C) anny's blendshape coefficients of (P, 6) phenotypes (no local changes, neutral
        expression): the rest vertices and bone heads are the template plus these times the
        blendshapes (:meth:`rest_points_affine`)."""
        m = self.anny
        phen = torch.as_tensor(phen, dtype=DTYPE).reshape(-1, len(self.phenotype_labels))
        return m._get_phenotype_blendshape_coefficients(
            phen,
            torch.zeros((len(phen), len(m.local_change_labels)), dtype=DTYPE),
            torch.zeros((len(phen), len(self.expression_labels)), dtype=DTYPE),
        )

    def rest_points_affine(self, point_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rest positions of the points ``point_ids`` (vertices, then V + bone for bone heads;
        metres, canonical frame) as an affine function of :meth:`blendshape_coefficients`:
        (N, 3) template and (C, N, 3) offsets per coefficient, float64. Anny's rest vertices
        and bone heads are both linear blendshapes, so a few landmarks of any phenotype cost a
        small product instead of a whole rest body."""
        m = self.anny
        ids = np.asarray(point_ids, dtype=np.int64)
        V = int(m.template_vertices.shape[0])
        vert, bone = ids < V, ids >= V
        C = int(m.blendshapes.shape[0])
        template = np.zeros((len(ids), 3))
        offsets = np.zeros((C, len(ids), 3))
        template[vert] = m.template_vertices[torch.as_tensor(ids[vert])].double().numpy()
        template[bone] = m.template_bone_heads[torch.as_tensor(ids[bone] - V)].double().numpy()
        offsets[:, vert] = m.blendshapes[:, torch.as_tensor(ids[vert])].double().numpy()
        offsets[:, bone] = m.bone_heads_blendshapes[:, torch.as_tensor(ids[bone] - V)].double().numpy()
        return template, offsets

    def _rest_one_anny(self, phen: torch.Tensor) -> RestBody:
        m = self.anny
        coeffs = self.blendshape_coefficients(phen)
        rest = m.get_rest_model(coeffs)
        return RestBody(
            rest["rest_vertices"].to(DTYPE).contiguous(),
            rest["rest_bone_poses"].to(DTYPE).contiguous(),
            phen.clone(),
        )

    # ------------------------------------------------------------------ expressions
    def expression_offsets(self, weights: torch.Tensor, point_indices: torch.Tensor) -> torch.Tensor:
        """(B, S, 3) rest offsets of the points ``point_indices`` (into vertices + bone heads)
        for (B, 52) expression weights (0 = neutral, 1 = full action unit)."""
        weights = torch.as_tensor(weights, dtype=DTYPE)
        slots = self._expression_slot[point_indices]
        out = torch.zeros((weights.shape[0], len(point_indices), 3), dtype=DTYPE)
        sel = slots >= 0
        if bool(sel.any()):
            bs = self._expression_bs[:, slots[sel]]  # (E, S', 3)
            out[:, sel] = torch.einsum("be,esd->bsd", weights, bs)
        return out

    # ------------------------------------------------------------------ kinematics
    @torch.no_grad()
    def forward_kinematics(
        self, rest_bone_poses: torch.Tensor, rotations: torch.Tensor, root_translation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Bone transforms (rest -> posed, for skinning) and posed bone poses, (B, J, 4, 4).

        ``rest_bone_poses`` (B, J, 4, 4); ``rotations`` (B, J, 3, 3) local-ref rotations (see
        module docstring); ``root_translation`` (B, 3) the posed root-head position (metres,
        canonical frame).
        """
        return local_ref_fk(
            self._chain, rest_bone_poses, rotations, root_translation, self.reference_orientations
        )

    @staticmethod
    def rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
        """(..., 3) rotation vectors (radians) -> (..., 3, 3) matrices."""
        r = torch.as_tensor(rotvec, dtype=torch.float64)
        angle = torch.linalg.norm(r, dim=-1, keepdim=True)
        axis = r / angle.clamp_min(1e-12)
        x, y, z = axis.unbind(-1)
        c, s_ = torch.cos(angle[..., 0]), torch.sin(angle[..., 0])
        C = 1 - c
        m = torch.stack([
            torch.stack([c + x * x * C, x * y * C - z * s_, x * z * C + y * s_], -1),
            torch.stack([y * x * C + z * s_, c + y * y * C, y * z * C - x * s_], -1),
            torch.stack([z * x * C - y * s_, z * y * C + x * s_, c + z * z * C], -1),
        ], -2)
        return m.to(DTYPE)

    # ------------------------------------------------------------------ skinning
    def skin(
        self, rest_points: torch.Tensor, point_indices: torch.Tensor, transforms: torch.Tensor
    ) -> torch.Tensor:
        """Linear blend skinning of (B, S, 3) rest points (indices ``point_indices`` into
        vertices + bone heads) by (B, J, 4, 4) bone transforms -> (B, S, 3)."""
        w = self.point_weights[point_indices]  # (S, K)
        idx = self.point_bone_indices[point_indices]  # (S, K)
        t = transforms[:, :, :3, :]  # (B, J, 3, 4)
        blended = torch.einsum("sk,bskij->bsij", w, t[:, idx])  # (B, S, 3, 4)
        return torch.einsum("bsij,bsj->bsi", blended[..., :3], rest_points) + blended[..., 3]

    def skin_all_vertices(self, rest_vertices: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
        """(B, V, 3) posed mesh vertices for (B, V, 3) rest vertices (dense (V, J) weight
        matrix times the (J, 12) transforms: one BLAS product per body)."""
        if not hasattr(self, "_dense_weights"):
            w = torch.zeros((self.num_vertices, self.num_bones), dtype=DTYPE)
            w.scatter_add_(1, self.point_bone_indices[: self.num_vertices],
                           self.point_weights[: self.num_vertices])
            self._dense_weights = w
        b = transforms.shape[0]
        t12 = transforms[:, :, :3, :].reshape(b, self.num_bones, 12)
        blended = torch.matmul(self._dense_weights, t12).reshape(b, -1, 3, 4)  # (B, V, 3, 4)
        out = blended[..., 3].clone()
        out += blended[..., 0] * rest_vertices[..., 0:1]
        out += blended[..., 1] * rest_vertices[..., 1:2]
        out += blended[..., 2] * rest_vertices[..., 2:3]
        return out


def bone_heads_numpy(model: AnnyBodyModel, rest: RestBody) -> dict[str, np.ndarray]:
    """Name -> (P, 3) rest bone heads (convenience for the skeleton mappings)."""
    heads = rest.bone_heads.numpy()
    return {name: heads[:, i] for i, name in enumerate(model.bone_labels)}


def coco_keypoint_weights() -> dict[str, np.ndarray]:
    """anny's own COCO-WholeBody-style surface keypoint regressors (nose, eyes, ears, big/small
    toes, heels, limbs): name -> (V,) float32 vertex weights summing to 1, for the default
    ``anny`` topology."""
    return load_anny_model().coco_weights


def dominant_bone(model: AnnyBodyModel) -> np.ndarray:
    """(V,) index of the bone with the largest skinning weight of each vertex."""
    w = model.point_weights[: model.num_vertices]
    idx = model.point_bone_indices[: model.num_vertices]
    return idx[torch.arange(model.num_vertices), w.argmax(1)].numpy()


DEFAULT_PHENOTYPE = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5)


@torch.no_grad()
def rest_heights(model: AnnyBodyModel, phenotypes: torch.Tensor) -> torch.Tensor:
    """(P,) standing height (top of head to sole, metres) of the rest meshes of (P, 6)
    phenotypes, without building their rig (cheap; used to calibrate the height parameter).
    Cached on disk per phenotype set."""
    import hashlib

    phen = torch.as_tensor(phenotypes, dtype=DTYPE).reshape(-1, len(model.phenotype_labels))
    key = phen.numpy().tobytes()
    path = _appliance_cache() / "heights" / f"{hashlib.sha1(key).hexdigest()}.pt"
    if path.exists():
        try:
            return torch.load(path, weights_only=True)
        except Exception:
            pass
    m = model.anny
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        z = m.get_rest_vertices(model.blendshape_coefficients(phen))[..., 2]
        out = (z.amax(dim=1) - z.amin(dim=1)).contiguous()
    finally:
        torch.set_num_threads(before)
    _atomic_save(out, path)
    return out


@dataclass
class LandmarkBasis:
    """Landmarks of P people collapsed onto the bones (exact for linear blend skinning).

    A landmark l = sum_i c_li v_i (posed points v_i = sum_k w_ik T_k [v_i^rest; 1]) equals
    sum_k T_k a_lk with a_lk = sum_i c_li w_ik [v_i^rest; 1]; expression offsets are added in
    rest space and turned by the landmark's blended bone rotation sum_k omega_lk R_k
    (exact for single-vertex landmarks such as the face68 points).
    """

    #: (P, J*4, K) collapsed rest coefficients a_lk, laid out for one matmul.
    coeffs: torch.Tensor
    #: (K, E, 3) expression offsets of each landmark (rest frame).
    expression: torch.Tensor
    #: (J, K) blend weights omega_lk of each landmark (columns sum to 1).
    blend: torch.Tensor
    #: indices of the landmarks that move with expressions.
    expressive: torch.Tensor


def landmark_basis(model: AnnyBodyModel, rest: RestBody, indices: np.ndarray, weights: np.ndarray) -> LandmarkBasis:
    """Collapse a (K, S) landmark regressor (point indices/weights over vertices + bone
    heads, see :mod:`appliance.bodymodels.landmarks`) for the people of ``rest``."""
    K, S = indices.shape
    J = model.num_bones
    P = rest.vertices.shape[0]
    idx = torch.as_tensor(indices)
    c = torch.as_tensor(weights, dtype=DTYPE)  # (K, S)
    kk, ss = torch.nonzero(c > 0, as_tuple=True)  # drop the padding
    pid = idx[kk, ss]
    pts = rest.points()[:, pid]  # (P, n, 3)
    pts_h = torch.cat([pts, torch.ones_like(pts[..., :1])], -1)  # (P, n, 4)
    cw = c[kk, ss][:, None] * model.point_weights[pid]  # (n, k)
    flat = (kk[:, None] * J + model.point_bone_indices[pid]).reshape(-1)  # (n*k,)
    contrib = (cw[None, :, :, None] * pts_h[:, :, None, :]).reshape(P, -1, 4)
    coeff = torch.zeros((P, K * J, 4), dtype=DTYPE)
    coeff.index_add_(1, flat, contrib)
    coeff = coeff.view(P, K, J, 4)
    blend = torch.zeros((K * J,), dtype=DTYPE).index_add_(0, flat, cw.reshape(-1)).reshape(K, J)
    # expression offsets of each landmark
    slots = model._expression_slot[pid]  # (n,)
    E = len(model.expression_labels)
    expr = torch.zeros((K, E, 3), dtype=DTYPE)
    sel = slots >= 0
    if bool(sel.any()):
        d = model._expression_bs[:, slots[sel]]  # (E, m, 3)
        expr.index_add_(0, kk[sel], (c[kk[sel], ss[sel]][None, :, None] * d).permute(1, 0, 2))
    expressive = torch.nonzero(expr.abs().amax(dim=(1, 2)) > 0).flatten()
    return LandmarkBasis(
        coeffs=coeff.permute(0, 2, 3, 1).reshape(P, J * 4, K).contiguous(),
        expression=expr, blend=blend.T.contiguous(), expressive=expressive,
    )


def pose_landmarks(basis: LandmarkBasis, transforms: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
    """(T, P, K, 3) posed landmarks from (T*P, J, 4, 4) transforms and (T*P, E) weights."""
    P = basis.coeffs.shape[0]
    B, J = transforms.shape[:2]
    T = B // P
    t34 = transforms[:, :, :3, :].reshape(T, P, J, 3, 4).permute(1, 0, 3, 2, 4).reshape(P, T * 3, J * 4)
    out = torch.bmm(t34, basis.coeffs)  # (P, T*3, K)
    out = out.reshape(P, T, 3, -1).permute(1, 0, 3, 2).contiguous()  # (T, P, K, 3)
    ex = basis.expressive
    if len(ex):
        w = expression.reshape(T, P, -1)
        off = torch.einsum("tpe,ked->tpkd", w, basis.expression[ex])  # (T, P, k, 3)
        rot = transforms[:, :, :3, :3].reshape(T, P, J, 9)
        rb = torch.einsum("tpjn,jk->tpkn", rot, basis.blend[:, ex]).reshape(T, P, len(ex), 3, 3)
        out[:, :, ex] += (rb @ off[..., None])[..., 0]
    return out
