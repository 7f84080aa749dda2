"""Optional SMPL-X backend: a user's own ``SMPLX_NEUTRAL.npz`` as a :class:`BodyModel`.

The SMPL-X model files (smpl-x.is.tue.mpg.de) have a non-commercial licence, so nothing of
SMPL-X ships with the appliance and the ``smplx`` Python package is not used: this module
reads the official ``.npz`` itself (numpy + torch, own code) when the user points
``[fitting] smplx_path`` at it (``body_model = "smplx"``, see :func:`load_body_model`).

Keys read from the file (official SMPL-X layout, V = 10475 vertices, J = 55 joints):

===========================  ================  ============================================
``v_template``               (V, 3)            rest vertices of the mean shape, metres
``f``                        (F, 3)            triangles
``shapedirs``                (V, 3, S)         shape (first 300 components) and expression
                                               (next 100) directions; a file with fewer than
                                               400 has 10 shape + 10 expression components
``J_regressor``              (J, V)            joint locations from the shaped vertices
``weights``                  (V, J)            skinning weights
``kintree_table``            (2, J)            row 0: parent of each joint (root: any value
                                               outside 0..J-1); must be the SMPL-X tree of
                                               :data:`appliance.skeletons.smplx_layout.PARENTS`
``posedirs``                 (V, 3, 9 (J-1))   pose-corrective directions (optional: used
                                               only with ``pose_correctives=True``)
``lmk_faces_idx``,           (51,), (51, 3)    the 51 inner face landmarks (iBUG 17-67) as
``lmk_bary_coords``                            barycentric points of triangles (optional:
                                               needed for the face68 regressor)
``dynamic_lmk_faces_idx``,   (Y, 17),          the face contour (iBUG 0-16) per head-yaw bin;
``dynamic_lmk_bary_coords``  (Y, 17, 3)        the frontal bin (0) is used (optional)
===========================  ================  ============================================

Other keys (``hands_components*``, ``hands_mean*``, ``vt``/``ft``, ...) are ignored: the
appliance's hand poses are full axis-angle rotations (``flat_hand_mean`` in SMPL-X terms).

Conventions (SMPL/SMPL-X): the canonical frame is the model's own (metres, y up, z forward,
x the person's left); the rest pose is the T-pose with every joint's orientation the
identity; ``forward_kinematics`` takes per-joint *local* rotations in the parent's frame
(G_c = G_parent R_c, head t_c = t_parent + G_parent (j_c - j_parent), root G_0 = R_0,
t_0 = ``root_translation``, the posed pelvis joint). That is anny's ``local-ref`` scheme with
identity reference orientations, so :func:`appliance.bodymodels.anny_model.local_ref_fk` does
the work. ``bone_labels`` are the 55 SMPL-X joint names, ``phenotype_labels`` ``beta0``..,
``expression_labels`` ``expression0``..

Pose correctives (``posedirs``) are off by default: linear blend skinning of the shaped
rest mesh, exactly what the fitter's landmark kinematics model. With
``pose_correctives=True`` the full meshes (:meth:`SmplxBodyModel.skin_all_vertices`) add
``posedirs @ (R_c - I)`` of the local rotations R_c (recovered from the transforms); the
sparse landmarks (:meth:`skin`, :func:`appliance.bodymodels.anny_model.landmark_basis`)
never do (a few millimetres).

Skinning weights keep each vertex's ``MAX_INFLUENCES`` largest weights, renormalised (the
official weights have at most a few non-zero ones per vertex). The points of
:meth:`skin` are the vertices followed by one point per joint (index ``V + joint``), as in
:mod:`appliance.bodymodels.base`.

Landmark regressors (:meth:`SmplxBodyModel.regressors`): SMPL-X joints are the joint points;
BODY25 takes its limb joints from the SMPL-X joints (``neck`` = SMPL-X ``neck``, ``mid_hip``
= ``pelvis``, as SMPLify-X maps OpenPose) and its nose, eyes, ears, toes and heels from fixed
vertices of the official topology (:data:`SURFACE_VERTEX_IDS`, the vertex ids the SMPL-X
authors publish for OpenPose keypoints); the hands' tips are fixed vertices too, their other
joints the SMPL-X finger joints; face68 is the file's landmark embedding. The fixed vertex
ids need the official 10475-vertex topology: another topology gets a clear error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from appliance.bodymodels.base import RestBody
from appliance.errors import ConfigError, DataFormatError
from appliance.skeletons import smplx_layout

DTYPE = torch.float32
#: Vertices of the official SMPL-X topology.
OFFICIAL_NUM_VERTICES = 10475
#: Shape / expression components of the official files (the first 300 of ``shapedirs`` are
#: shape, the next 100 expression).
SHAPE_SPACE_DIM, EXPRESSION_SPACE_DIM = 300, 100
#: Largest skinning weights kept per vertex.
MAX_INFLUENCES = 8

#: Official-topology vertex of each surface keypoint (OpenPose names; SMPL-X authors' ids).
SURFACE_VERTEX_IDS: dict[str, int] = {
    "nose": 9120, "r_eye": 9929, "l_eye": 9448, "r_ear": 616, "l_ear": 6,
    "l_bigtoe": 5770, "l_smalltoe": 5780, "l_heel": 8846,
    "r_bigtoe": 8463, "r_smalltoe": 8474, "r_heel": 8635,
}
#: Official-topology vertex of each finger tip, per side.
FINGERTIP_VERTEX_IDS: dict[str, dict[str, int]] = {
    "left": {"thumb": 5361, "index": 4933, "middle": 5058, "ring": 5169, "pinky": 5286},
    "right": {"thumb": 8079, "index": 7669, "middle": 7794, "ring": 7905, "pinky": 8022},
}

_REQUIRED = ("v_template", "f", "shapedirs", "J_regressor", "weights", "kintree_table")


def kinematic_chain(parents) -> tuple[list[tuple[int, int]], torch.Tensor]:
    """The ``(levels, (local, order, inverse, parent))`` structure of
    :func:`appliance.bodymodels.anny_model.local_ref_fk` for a tree given by ``parents``
    (-1 for the root, parents before children)."""
    parents = [int(p) for p in parents]
    J = len(parents)
    depth = [0] * J
    for c in range(1, J):
        if not 0 <= parents[c] < c:
            raise ValueError(f"joint {c}: parent {parents[c]} must come before it")
        depth[c] = depth[parents[c]] + 1
    order = sorted(range(J), key=lambda j: (depth[j], j))
    levels, pos_in_level = [], {}
    start = 0
    for d in range(max(depth) + 1):
        members = [j for j in order if depth[j] == d]
        levels.append((start, start + len(members)))
        for i, j in enumerate(members):
            pos_in_level[j] = i
        start += len(members)
    local = [0 if depth[j] == 0 else pos_in_level[parents[j]] for j in order]
    inverse = [0] * J
    for i, j in enumerate(order):
        inverse[j] = i
    parent = [max(p, 0) for p in parents]
    return levels, torch.tensor([local, order, inverse, parent], dtype=torch.int64)


class SmplxBodyModel:
    """The SMPL-X model of one ``.npz`` file, with the interface of
    :class:`appliance.bodymodels.anny_model.AnnyBodyModel` (see module docstring)."""

    name = "smplx"

    def __init__(self, data: dict, path: str = "SMPLX_NEUTRAL.npz", num_betas: int = 10,
                 num_expressions: int = 10, pose_correctives: bool = False) -> None:
        self.path = str(path)
        arrays = _checked_arrays(data, self.path, num_betas, num_expressions, pose_correctives)
        v_template, faces, shape_dirs, expr_dirs, J_reg, weights, parents, posedirs = arrays
        V, J = v_template.shape[0], len(parents)
        self.faces = torch.as_tensor(faces, dtype=torch.int64)
        self.num_vertices = V
        self.bone_labels = list(smplx_layout.JOINT_NAMES)
        self.bone_parents = [int(p) for p in parents]
        self.num_bones = J
        self.bone_index = {n: i for i, n in enumerate(self.bone_labels)}
        self.phenotype_labels = [f"beta{i}" for i in range(shape_dirs.shape[2])]
        self.expression_labels = [f"expression{i}" for i in range(expr_dirs.shape[2])]
        self.reference_orientations = torch.eye(3, dtype=DTYPE).expand(J, 3, 3).contiguous()
        self._chain = kinematic_chain(self.bone_parents)
        self._v_template = torch.as_tensor(v_template, dtype=DTYPE)
        self._shape_dirs = torch.as_tensor(shape_dirs, dtype=DTYPE)  # (V, 3, B)
        self._J_regressor = torch.as_tensor(J_reg, dtype=DTYPE)  # (J, V)
        self._posedirs = None if posedirs is None else torch.as_tensor(
            posedirs.reshape(V * 3, -1).T.copy(), dtype=DTYPE)  # (9 (J-1), 3V)
        self.pose_correctives = self._posedirs is not None
        self._landmark_data = {k: np.asarray(data[k]) for k in ("lmk_faces_idx", "lmk_bary_coords",
                                                               "dynamic_lmk_faces_idx", "dynamic_lmk_bary_coords")
                               if k in data}

        # sparse skinning of the points: vertices, then one point per joint head
        w = torch.as_tensor(weights, dtype=DTYPE)
        k = min(MAX_INFLUENCES, J)
        top_w, top_i = torch.topk(w, k, dim=1)
        top_w = top_w / top_w.sum(1, keepdim=True).clamp_min(1e-12)
        head_w = torch.zeros((J, k), dtype=DTYPE)
        head_w[:, 0] = 1.0
        head_i = torch.zeros((J, k), dtype=torch.int64)
        head_i[:, 0] = torch.arange(J)
        self.point_weights = torch.cat([top_w, head_w])
        self.point_bone_indices = torch.cat([top_i, head_i])
        self.num_points = V + J
        dense = torch.zeros((V, J), dtype=DTYPE)
        dense.scatter_add_(1, top_i, top_w)
        self._dense_weights = dense

        # expressions, restricted to the vertices they move (the layout landmark_basis reads)
        bs = torch.as_tensor(np.moveaxis(expr_dirs, 2, 0), dtype=DTYPE)  # (E, V, 3)
        moved = bs.abs().amax(dim=(0, 2)) > 1e-9 if bs.shape[0] else torch.zeros(V, dtype=torch.bool)
        self.expression_vertex_ids = torch.nonzero(moved).flatten()
        self._expression_bs = bs[:, self.expression_vertex_ids].contiguous()
        slot = torch.full((self.num_points,), -1, dtype=torch.int64)
        slot[self.expression_vertex_ids] = torch.arange(len(self.expression_vertex_ids))
        self._expression_slot = slot

    # ------------------------------------------------------------------ rest shapes
    @torch.no_grad()
    def rest(self, phenotypes: torch.Tensor, keep: bool = True) -> RestBody:
        """Rest bodies (T-pose) of (P, B) betas: vertices v_template + shapedirs betas, joints
        J_regressor v, bone poses identity rotations at the joints (computed each time: nothing
        is cached, ``keep`` is ignored)."""
        betas = torch.as_tensor(phenotypes, dtype=DTYPE).reshape(-1, len(self.phenotype_labels))
        verts = self._v_template[None] + torch.einsum("vdb,pb->pvd", self._shape_dirs, betas)
        joints = torch.einsum("jv,pvd->pjd", self._J_regressor, verts)
        poses = torch.eye(4, dtype=DTYPE).repeat(betas.shape[0], self.num_bones, 1, 1)
        poses[..., :3, 3] = joints
        return RestBody(verts.contiguous(), poses, betas.clone())

    # ------------------------------------------------------------------ expressions
    def expression_offsets(self, weights: torch.Tensor, point_indices: torch.Tensor) -> torch.Tensor:
        """(B, S, 3) rest offsets of the points ``point_indices`` for (B, E) expression
        coefficients (SMPL-X expression space, 0 = neutral)."""
        weights = torch.as_tensor(weights, dtype=DTYPE)
        point_indices = torch.as_tensor(point_indices)
        slots = self._expression_slot[point_indices]
        out = torch.zeros((weights.shape[0], len(point_indices), 3), dtype=DTYPE)
        sel = slots >= 0
        if bool(sel.any()):
            out[:, sel] = torch.einsum("be,esd->bsd", weights, self._expression_bs[:, slots[sel]])
        return out

    # ------------------------------------------------------------------ kinematics
    @torch.no_grad()
    def forward_kinematics(self, rest_bone_poses: torch.Tensor, rotations: torch.Tensor,
                           root_translation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Skinning transforms (rest -> posed) and posed joint poses, (B, J, 4, 4), for (B, J,
        3, 3) local rotations (parent frame) and the (B, 3) posed root joint position."""
        from appliance.bodymodels.anny_model import local_ref_fk

        return local_ref_fk(self._chain, torch.as_tensor(rest_bone_poses, dtype=DTYPE),
                            torch.as_tensor(rotations, dtype=DTYPE), torch.as_tensor(root_translation, dtype=DTYPE),
                            self.reference_orientations)

    @staticmethod
    def rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
        """(..., 3) rotation vectors (radians) -> (..., 3, 3) matrices."""
        from appliance.bodymodels.anny_model import AnnyBodyModel

        return AnnyBodyModel.rotvec_to_matrix(rotvec)

    # ------------------------------------------------------------------ skinning
    def skin(self, rest_points: torch.Tensor, point_indices: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
        """Linear blend skinning of (B, S, 3) rest points (indices into vertices + joints) by
        (B, J, 4, 4) transforms -> (B, S, 3) (no pose correctives)."""
        point_indices = torch.as_tensor(point_indices)
        w = self.point_weights[point_indices]
        idx = self.point_bone_indices[point_indices]
        t = transforms[:, :, :3, :]
        blended = torch.einsum("sk,bskij->bsij", w, t[:, idx])
        return torch.einsum("bsij,bsj->bsi", blended[..., :3], rest_points) + blended[..., 3]

    def skin_all_vertices(self, rest_vertices: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
        """(B, V, 3) posed mesh vertices for (B, V, 3) rest vertices (with the pose
        correctives when the model was loaded with ``pose_correctives=True``)."""
        b = transforms.shape[0]
        if self._posedirs is not None:
            rest_vertices = rest_vertices + self.pose_offsets(transforms)
        t12 = transforms[:, :, :3, :].reshape(b, self.num_bones, 12)
        blended = torch.matmul(self._dense_weights, t12).reshape(b, -1, 3, 4)
        out = blended[..., 3].clone()
        for k in range(3):
            out += blended[..., k] * rest_vertices[..., k:k + 1]
        return out

    def pose_offsets(self, transforms: torch.Tensor) -> torch.Tensor:
        """(B, V, 3) pose-corrective offsets ``posedirs @ (R_c - I)`` of the local rotations
        R_c = G_parent^T G_c of the non-root joints (G_c = the transforms' rotations: the
        rest orientations are the identity). Zero without ``posedirs``."""
        b = transforms.shape[0]
        if self._posedirs is None:
            return torch.zeros((b, self.num_vertices, 3), dtype=DTYPE)
        G = transforms[:, :, :3, :3]
        par = torch.as_tensor(self.bone_parents[1:])
        local = G[:, par].transpose(-1, -2) @ G[:, 1:]
        feat = (local - torch.eye(3, dtype=DTYPE)).reshape(b, -1)
        return (feat @ self._posedirs).reshape(b, self.num_vertices, 3)

    # ------------------------------------------------------------------ landmarks
    def regressors(self) -> dict:
        """The landmark regressors of this backend (see module docstring): ``body25``,
        ``left_hand``, ``right_hand``, ``face68``, ``smplx55``
        (:class:`appliance.bodymodels.landmarks.LandmarkRegressor`)."""
        from appliance.bodymodels.landmarks import LandmarkRegressor
        from appliance.skeletons import body25, face68, hand21

        if self.num_vertices != OFFICIAL_NUM_VERTICES:
            raise DataFormatError(
                f"{self.path}: {self.num_vertices} vertices; the BODY25, hand and face landmarks need the official "
                f"SMPL-X topology ({OFFICIAL_NUM_VERTICES} vertices)")
        V = self.num_vertices
        joint = {n: V + i for i, n in enumerate(self.bone_labels)}
        smplx55 = LandmarkRegressor.from_terms(self.bone_labels, [[(joint[n], 1.0)] for n in self.bone_labels])
        limbs = {"neck": "neck", "mid_hip": "pelvis",
                 "r_shoulder": "right_shoulder", "r_elbow": "right_elbow", "r_wrist": "right_wrist",
                 "l_shoulder": "left_shoulder", "l_elbow": "left_elbow", "l_wrist": "left_wrist",
                 "r_hip": "right_hip", "r_knee": "right_knee", "r_ankle": "right_ankle",
                 "l_hip": "left_hip", "l_knee": "left_knee", "l_ankle": "left_ankle"}
        terms = [[(SURFACE_VERTEX_IDS[n], 1.0)] if n in SURFACE_VERTEX_IDS else [(joint[limbs[n]], 1.0)]
                 for n in body25.JOINT_NAMES]
        out = {"body25": LandmarkRegressor.from_terms(body25.JOINT_NAMES, terms), "smplx55": smplx55}
        for side in ("left", "right"):
            terms = []
            for name in hand21.JOINT_NAMES:
                if name == "wrist":
                    terms.append([(joint[f"{side}_wrist"], 1.0)])
                    continue
                finger, part = name.split("_")
                if part == "tip":
                    terms.append([(FINGERTIP_VERTEX_IDS[side][finger], 1.0)])
                else:
                    k = {"cmc": 1, "mcp": 2, "ip": 3} if finger == "thumb" else {"mcp": 1, "pip": 2, "dip": 3}
                    terms.append([(joint[f"{side}_{finger}{k[part]}"], 1.0)])
            out[f"{side}_hand"] = LandmarkRegressor.from_terms(hand21.JOINT_NAMES, terms)
        out["face68"] = LandmarkRegressor.from_terms(face68.JOINT_NAMES, self._face_terms())
        return out

    def _face_terms(self) -> list:
        need = ("lmk_faces_idx", "lmk_bary_coords", "dynamic_lmk_faces_idx", "dynamic_lmk_bary_coords")
        missing = [k for k in need if k not in self._landmark_data]
        if missing:
            raise DataFormatError(f"{self.path}: no {', '.join(missing)}: the face landmarks are not available")
        d = self._landmark_data
        faces = self.faces.numpy()
        tri = np.concatenate([np.asarray(d["dynamic_lmk_faces_idx"])[0], np.asarray(d["lmk_faces_idx"]).reshape(-1)])
        bary = np.concatenate([np.asarray(d["dynamic_lmk_bary_coords"])[0], np.asarray(d["lmk_bary_coords"]).reshape(-1, 3)])
        if len(tri) != 68 or bary.shape != (68, 3):
            raise DataFormatError(f"{self.path}: face landmarks: expected 17 contour + 51 inner points, got {len(tri)}")
        if tri.min() < 0 or tri.max() >= len(faces):
            raise DataFormatError(f"{self.path}: face landmark triangles outside 0..{len(faces) - 1}")
        return [[(int(v), float(w)) for v, w in zip(faces[t], b) if w > 0] or [(int(faces[t][0]), 1.0)]
                for t, b in zip(tri, bary)]


# ----------------------------------------------------------------------------- loading


def _checked_arrays(data, path: str, num_betas: int, num_expressions: int, pose_correctives: bool):
    """The arrays the model needs, checked (DataFormatError naming the file and the key)."""
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise DataFormatError(f"{path}: not an SMPL-X model file: missing {', '.join(missing)}")

    def arr(key, ndim, dtype=np.float64):
        try:
            a = np.asarray(data[key], dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise DataFormatError(f"{path}: {key}: not a numeric array ({exc})") from None
        if a.ndim != ndim:
            raise DataFormatError(f"{path}: {key}: expected {ndim} dimensions, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise DataFormatError(f"{path}: {key}: non-finite values")
        return a

    v = arr("v_template", 2)
    V = v.shape[0]
    if v.shape[1] != 3 or V < 1:
        raise DataFormatError(f"{path}: v_template: expected (V, 3), got {v.shape}")
    f = arr("f", 2, np.int64)
    if f.shape[1] != 3 or f.min(initial=0) < 0 or f.max(initial=0) >= V:
        raise DataFormatError(f"{path}: f: expected (F, 3) vertex indices in 0..{V - 1}")
    kin = np.asarray(data["kintree_table"]).astype(np.int64)
    J = smplx_layout.NUM_JOINTS
    if kin.ndim != 2 or kin.shape != (2, J):
        raise DataFormatError(f"{path}: kintree_table: expected (2, {J}), got {kin.shape}")
    parents = np.where((kin[0] >= 0) & (kin[0] < J), kin[0], -1)
    parents[0] = -1
    if tuple(int(p) for p in parents) != tuple(smplx_layout.PARENTS):
        raise DataFormatError(f"{path}: kintree_table: not the SMPL-X joint tree (see appliance.skeletons.smplx_layout)")
    sd = arr("shapedirs", 3)
    if sd.shape[:2] != (V, 3):
        raise DataFormatError(f"{path}: shapedirs: expected ({V}, 3, S), got {sd.shape}")
    S = sd.shape[2]
    shape_dim, expr_start = (SHAPE_SPACE_DIM, SHAPE_SPACE_DIM) if S >= SHAPE_SPACE_DIM + EXPRESSION_SPACE_DIM else (10, 10)
    if not 1 <= num_betas <= min(shape_dim, S):
        raise ConfigError(f"{path}: {num_betas} betas asked, the file has {min(shape_dim, S)} shape components")
    n_expr_avail = max(0, S - expr_start)
    if not 0 <= num_expressions <= n_expr_avail:
        raise ConfigError(f"{path}: {num_expressions} expression coefficients asked, the file has {n_expr_avail}")
    shape_dirs = sd[:, :, :num_betas]
    expr_dirs = sd[:, :, expr_start:expr_start + num_expressions]
    jr = arr("J_regressor", 2)
    if jr.shape != (J, V):
        raise DataFormatError(f"{path}: J_regressor: expected ({J}, {V}), got {jr.shape}")
    w = arr("weights", 2)
    if w.shape != (V, J):
        raise DataFormatError(f"{path}: weights: expected ({V}, {J}), got {w.shape}")
    if np.any(w < -1e-6) or np.any(np.abs(w.sum(1) - 1.0) > 1e-3):
        raise DataFormatError(f"{path}: weights: each vertex's weights must be >= 0 and sum to 1")
    posedirs = None
    if pose_correctives:
        if "posedirs" not in data:
            raise DataFormatError(f"{path}: no posedirs: pose correctives asked (pose_correctives = true)")
        posedirs = arr("posedirs", 3)
        if posedirs.shape != (V, 3, 9 * (J - 1)):
            raise DataFormatError(f"{path}: posedirs: expected ({V}, 3, {9 * (J - 1)}), got {posedirs.shape}")
    return v, f, shape_dirs, expr_dirs, jr, w, parents, posedirs


def load_smplx_model(path: str | Path, num_betas: int = 10, num_expressions: int = 10,
                     pose_correctives: bool = False) -> SmplxBodyModel:
    """Load ``SMPLX_*.npz`` (see module docstring); DataFormatError naming the file and what is
    wrong when it is missing or malformed."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise DataFormatError(f"{p}: SMPL-X model file not found (download SMPLX_NEUTRAL.npz from "
                              "smpl-x.is.tue.mpg.de -- non-commercial licence -- and set [fitting] smplx_path)")
    try:
        with np.load(p, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except ValueError as exc:
        raise DataFormatError(f"{p}: cannot read as a numpy .npz without pickles ({exc})") from None
    except (OSError, EOFError) as exc:
        raise DataFormatError(f"{p}: cannot read ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - zipfile.BadZipFile and friends: say which file
        raise DataFormatError(f"{p}: not a valid .npz file ({type(exc).__name__}: {exc})") from None
    return SmplxBodyModel(data, str(p), num_betas, num_expressions, pose_correctives)


#: Settings of the body-model choice (a [fitting] table) and their defaults.
BODY_MODEL_SETTINGS = {"body_model": "anny", "smplx_path": "", "smplx_betas": 10, "smplx_expressions": 10,
                       "smplx_pose_correctives": False}


def load_body_model(table: dict | None = None, where: str = "fitting"):
    """The body model a ``[fitting]`` table selects: ``body_model = "anny"`` (default, the
    free embedded model) or ``"smplx"`` with ``smplx_path`` (the user's SMPLX_*.npz),
    ``smplx_betas`` (10), ``smplx_expressions`` (10), ``smplx_pose_correctives`` (false)."""
    t = dict(BODY_MODEL_SETTINGS)
    t.update({k: v for k, v in (table or {}).items() if k in BODY_MODEL_SETTINGS})
    name = t["body_model"]
    if name == "anny":
        from appliance.bodymodels.anny_model import load_anny_model

        return load_anny_model()
    if name != "smplx":
        raise ConfigError(f'[{where}] body_model = {name!r}: expected "anny" or "smplx"')
    if not t["smplx_path"]:
        raise ConfigError(f'[{where}] body_model = "smplx" needs smplx_path = "/path/to/SMPLX_NEUTRAL.npz" '
                          "(the SMPL-X files have a non-commercial licence; download them yourself)")
    for key in ("smplx_betas", "smplx_expressions"):
        if isinstance(t[key], bool) or not isinstance(t[key], int):
            raise ConfigError(f"[{where}] {key} = {t[key]!r}: expected an integer")
    return load_smplx_model(t["smplx_path"], t["smplx_betas"], t["smplx_expressions"], bool(t["smplx_pose_correctives"]))
