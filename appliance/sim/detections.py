"""Simulated BODY25 detections: joint candidates with scores and raw PAF score matrices.

Produces exactly what the inference service produces for the body
(:class:`appliance.datasets.detections.ViewDetections`, pixels, OpenCV convention), from
ground-truth 3D joints (world metres, z up), one camera, and per-joint visibility from
the depth buffer (see :mod:`appliance.sim.frame` for the per-frame driver).

Model (settings in :class:`appliance.sim.config.BodySimConfig`):

- Each person is *perceived* by the detector, usually as is, but with probability
  ``limb_swap_rate`` per person and view with one limb chain mirrored (left/right swap of
  shoulder-elbow-wrist or hip-knee-ankle). Swapped joints move together with their PAF
  fields, as a real network's swap does.
- A perceived joint inside the image is detected with probability ``1 - miss_rate`` when
  visible in the depth buffer and ``occluded_detect_rate`` when hidden; its position is
  the projection plus Gaussian noise that grows with depth and occlusion (see
  :mod:`appliance.sim.config`), its score drops with depth and occlusion.
- False positives: Poisson(``false_positive_rate``) extra candidates per joint type,
  near the people in the image, with low scores.
- PAF scores follow OpenPose's line integral: the field of limb (a, b) is the unit
  direction of every perceived person's projected limb, inside a band of half-width
  ``paf_limb_halfwidth_m`` (projected at the limb's depth); overlapping limbs average; a limb
  whose two endpoints are both hidden in the depth buffer has a weaker field
  (``paf_hidden_weight``), so it scores low but not zero.
  A candidate pair scores the mean of field . direction over ``paf_samples`` points on
  its segment plus OpenPose's length prior, or 0 when fewer than
  ``paf_min_inlier_fraction`` samples agree. True limbs score about 1, wrong pairs 0,
  and limbs of people close together in a view confuse each other, as in real data.

Candidates of a joint are sorted by decreasing score, so their order says nothing
about identity. Every random draw comes from the ``rng`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from appliance.datasets.detections import ViewDetections
from appliance.geometry import Camera
from appliance.sim.config import BodySimConfig
from appliance.skeletons import body25 as B

#: Limb chains that a left/right swap exchanges (right chain, left chain), BODY25 indices.
SWAP_CHAINS: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...] = (
    ((2, 3, 4), (5, 6, 7)),        # arms: shoulder, elbow, wrist
    ((9, 10, 11), (12, 13, 14)),   # legs: hip, knee, ankle
)

_PAIRS = B.paf_pairs_array()


@dataclass
class BodyViewTruth:
    """Provenance of each candidate (for tests and diagnostics; never published).

    Attributes:
        person: per joint, (n,) int index into the frame's people, -1 for a false positive.
        physical_joint: per joint, (n,) int BODY25 joint whose true position it reports
            (differs from the label after a left/right swap), -1 for a false positive.
        visible: per joint, (n,) bool: the reported point was visible in the depth buffer.
    """

    person: list[np.ndarray]
    physical_joint: list[np.ndarray]
    visible: list[np.ndarray]


def noise_sigma(base_px: float, per_metre: float, ref_depth_m: float, depth_m: np.ndarray) -> np.ndarray:
    """Pixel noise std for points at camera depth ``depth_m`` (metres), see the config docs."""
    return base_px * (1.0 + per_metre * np.maximum(np.asarray(depth_m, float) - ref_depth_m, 0.0))


def in_image(uv: np.ndarray, depth: np.ndarray, camera: Camera, margin_px: float = 0.0) -> np.ndarray:
    """Points (..., 2) pixels with depth (...,) metres that land inside the image."""
    u, v = uv[..., 0], uv[..., 1]
    with np.errstate(invalid="ignore"):
        return (
            (depth > 1e-3)
            & np.isfinite(u) & np.isfinite(v)
            & (u >= -margin_px) & (u <= camera.width - 1 + margin_px)
            & (v >= -margin_px) & (v <= camera.height - 1 + margin_px)
        )


def perceived_labels(num_people: int, cfg: BodySimConfig, rng: np.random.Generator) -> np.ndarray:
    """(P, 25) int: for each person and joint label, the physical joint it reports."""
    labels = np.tile(np.arange(B.NUM_JOINTS), (num_people, 1))
    swap = rng.random(num_people) < cfg.limb_swap_rate
    chain = rng.integers(0, len(SWAP_CHAINS), size=num_people)
    for p in np.flatnonzero(swap):
        right, left = SWAP_CHAINS[chain[p]]
        labels[p, list(right)] = left
        labels[p, list(left)] = right
    return labels


def simulate_body_view(
    joints_world: np.ndarray,
    camera: Camera,
    visible: np.ndarray,
    cfg: BodySimConfig,
    rng: np.random.Generator,
    with_truth: bool = False,
    projected: tuple[np.ndarray, np.ndarray] | None = None,
):
    """Simulate one view's BODY25 detections.

    Args:
        joints_world: (P, 25, 3) true BODY25 joints of the people present, world metres.
        camera: the view's camera (pixels at its full resolution).
        visible: (P, 25) bool, joint visible in this view's depth buffer.
        cfg: body settings; rng: this view's generator.
        with_truth: also return a :class:`BodyViewTruth`.
        projected: optional (uv (P, 25, 2), depth (P, 25)) = ``camera.project(joints_world)``.

    Returns:
        ViewDetections (pixels), and the BodyViewTruth when ``with_truth``.
    """
    joints_world = np.asarray(joints_world, dtype=np.float64).reshape(-1, B.NUM_JOINTS, 3)
    P = joints_world.shape[0]
    visible = np.asarray(visible, dtype=bool).reshape(P, B.NUM_JOINTS)
    uv, depth = projected if projected is not None else camera.project(joints_world, return_depth=True)
    inside = in_image(uv, depth, camera)

    labels = perceived_labels(P, cfg, rng)
    rows = np.arange(P)[:, None]
    p_uv = uv[rows, labels]            # perceived skeleton, pixels (P, 25, 2)
    p_depth = depth[rows, labels]
    p_inside = inside[rows, labels]
    p_visible = visible[rows, labels]

    # -- joint candidates of the people -------------------------------------------------
    u_detect = rng.random((P, B.NUM_JOINTS))
    detect_prob = np.where(p_visible, 1.0 - cfg.miss_rate, cfg.occluded_detect_rate)
    detected = p_inside & (u_detect < detect_prob)
    sigma = noise_sigma(cfg.noise_px, cfg.noise_per_metre, cfg.noise_ref_depth_m, np.nan_to_num(p_depth))
    sigma = np.where(p_visible, sigma, sigma * cfg.occluded_noise_scale)
    noisy_uv = p_uv + rng.standard_normal((P, B.NUM_JOINTS, 2)) * sigma[..., None]
    lo_v, hi_v = cfg.visible_score
    lo_o, hi_o = cfg.occluded_score
    u_score = rng.random((P, B.NUM_JOINTS))
    score = np.where(p_visible, lo_v + (hi_v - lo_v) * u_score, lo_o + (hi_o - lo_o) * u_score)
    score = score - cfg.score_per_metre * np.nan_to_num(p_depth)
    detected &= score >= cfg.min_score

    # -- false positives, near the people in view -----------------------------------------
    n_fp = rng.poisson(cfg.false_positive_rate, size=B.NUM_JOINTS)
    fp_u = rng.random((B.NUM_JOINTS, max(int(n_fp.max(initial=0)), 1), 3))
    if inside.any():
        box_lo = np.nanmin(uv[inside], axis=0) - 50.0
        box_hi = np.nanmax(uv[inside], axis=0) + 50.0
    else:
        box_lo = np.zeros(2)
        box_hi = np.array([camera.width - 1.0, camera.height - 1.0])
    box_lo = np.clip(box_lo, 0, [camera.width - 1, camera.height - 1])
    box_hi = np.clip(box_hi, 0, [camera.width - 1, camera.height - 1])
    fp_lo, fp_hi = cfg.false_positive_score

    # -- gather all candidates, sorted by (joint, decreasing score) ---------------------------
    pp, jj = np.nonzero(detected)
    fp_joint = np.repeat(np.arange(B.NUM_JOINTS), n_fp)
    fp_rank = np.arange(len(fp_joint)) - np.repeat(np.cumsum(n_fp) - n_fp, n_fp)
    fp_draw = fp_u[fp_joint, fp_rank]
    fp_xy = box_lo + fp_draw[:, :2] * (box_hi - box_lo)
    fp_score = fp_lo + (fp_hi - fp_lo) * fp_draw[:, 2]
    all_joint = np.concatenate([jj, fp_joint])
    all_xy = np.vstack([noisy_uv[pp, jj], fp_xy])
    all_score = np.concatenate([score[pp, jj], fp_score])
    all_person = np.concatenate([pp, np.full(len(fp_joint), -1)])
    all_phys = np.concatenate([labels[pp, jj], np.full(len(fp_joint), -1)])
    all_vis = np.concatenate([p_visible[pp, jj], np.zeros(len(fp_joint), bool)])
    order = np.lexsort((-all_score, all_joint))
    all_joint, all_xy, all_score = all_joint[order], all_xy[order], all_score[order]
    all_person, all_phys, all_vis = all_person[order], all_phys[order], all_vis[order]
    counts = np.bincount(all_joint, minlength=B.NUM_JOINTS)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    cand = np.column_stack([all_xy, all_score])
    joints_out = [cand[offsets[j]:offsets[j + 1]] for j in range(B.NUM_JOINTS)]

    # -- PAF fields from the perceived skeletons ---------------------------------------------
    f_px = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    a_idx, b_idx = _PAIRS[:, 0], _PAIRS[:, 1]
    limb_ok = ((p_inside[:, a_idx] | p_inside[:, b_idx])
               & np.isfinite(p_uv[:, a_idx]).all(-1) & np.isfinite(p_uv[:, b_idx]).all(-1))
    limb_seen = p_visible[:, a_idx] | p_visible[:, b_idx]
    weight = np.where(limb_seen, 1.0, cfg.paf_hidden_weight)                             # (P, 26)
    limb_ok &= weight > 0
    mid_depth = np.maximum(0.5 * (np.nan_to_num(p_depth[:, a_idx]) + np.nan_to_num(p_depth[:, b_idx])), 0.1)
    halfwidth = np.where(limb_ok, cfg.paf_limb_halfwidth_m * f_px / mid_depth, -1.0)   # (P, 26); -1: no field
    seg_a = np.nan_to_num(p_uv[:, a_idx]).transpose(1, 0, 2)                             # (26, P, 2)
    seg_b = np.nan_to_num(p_uv[:, b_idx]).transpose(1, 0, 2)
    flat = _paf_all_kernel(np.ascontiguousarray(all_xy, dtype=np.float64), offsets.astype(np.int64), _PAIRS,
                           np.ascontiguousarray(seg_a), np.ascontiguousarray(seg_b),
                           np.ascontiguousarray(halfwidth.T), np.ascontiguousarray(weight.T),
                           float(camera.height), int(cfg.paf_samples),
                           float(cfg.paf_min_inlier_fraction))
    gains = 1.0 + cfg.paf_gain_std * rng.standard_normal(B.NUM_PAFS)
    sizes = counts[a_idx] * counts[b_idx]
    pair_of = np.repeat(np.arange(B.NUM_PAFS), sizes)
    nz = flat > 0
    flat = flat * gains[pair_of]
    if cfg.paf_noise_std > 0:
        flat = flat + cfg.paf_noise_std * rng.standard_normal(flat.shape)
    flat = np.where(nz, np.clip(flat, 0.01, None), 0.0)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    pafs = [flat[starts[p]:starts[p + 1]].reshape(counts[a], counts[b]) for p, (a, b) in enumerate(B.PAF_PAIRS)]

    det = ViewDetections(joints_out, pafs)
    if with_truth:
        split = lambda arr: [arr[offsets[j]:offsets[j + 1]] for j in range(B.NUM_JOINTS)]  # noqa: E731
        return det, BodyViewTruth(split(all_person), split(all_phys), split(all_vis))
    return det


@numba.njit(cache=True)
def _paf_all_kernel(xy, offsets, pairs, seg_a, seg_b, halfwidth, weight, image_height, samples, min_inlier):  # pragma: no cover
    """All 26 PAF matrices of a view, flattened in pair order (row-major each).

    xy: (N, 2) candidates sorted by joint, offsets: (26,) start of each joint's block;
    seg_a, seg_b: (26, P, 2) perceived limb endpoints; halfwidth: (26, P), < 0 = no field;
    weight: (26, P) field strength of each limb (1 seen, less when both endpoints are hidden).
    """
    total_size = 0
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        total_size += (offsets[a + 1] - offsets[a]) * (offsets[b + 1] - offsets[b])
    out = np.zeros(total_size)
    k = 0
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        for i in range(offsets[a], offsets[a + 1]):
            for j in range(offsets[b], offsets[b + 1]):
                out[k] = _pair_score(xy[i, 0], xy[i, 1], xy[j, 0], xy[j, 1], seg_a[p], seg_b[p], halfwidth[p],
                                     weight[p], image_height, samples, min_inlier)
                k += 1
    return out


@numba.njit(cache=True)
def _pair_score(ax, ay, bx, by, seg_a, seg_b, halfwidth, weight, image_height, samples, min_inlier):  # pragma: no cover
    dx = bx - ax
    dy = by - ay
    length = np.sqrt(dx * dx + dy * dy)
    if length < 1e-6:
        return 0.0
    ux, uy = dx / length, dy / length
    total = 0.0
    inliers = 0
    for s in range(samples):
        f = (s + 0.5) / samples
        px = ax + f * dx
        py = ay + f * dy
        fx = 0.0
        fy = 0.0
        count = 0
        for q in range(seg_a.shape[0]):
            if halfwidth[q] < 0:
                continue
            lx = seg_b[q, 0] - seg_a[q, 0]
            ly = seg_b[q, 1] - seg_a[q, 1]
            ll = np.sqrt(lx * lx + ly * ly)
            if ll < 1e-6:
                continue
            lx /= ll
            ly /= ll
            rx = px - seg_a[q, 0]
            ry = py - seg_a[q, 1]
            along = rx * lx + ry * ly
            across = abs(rx * ly - ry * lx)
            if along >= 0.0 and along <= ll and across <= halfwidth[q]:
                fx += weight[q] * lx
                fy += weight[q] * ly
                count += 1
        if count > 0:
            dot = (fx * ux + fy * uy) / count
            total += dot
            if dot > 0.05:
                inliers += 1
    score = total / samples + min(0.5 * image_height / length - 1.0, 0.0)
    if inliers >= min_inlier * samples - 1e-9 and score > 0.0:
        return score
    return 0.0


# ----------------------------------------------------------------------------------------
# Per-frame driver: visibility from the depth buffer, then body, hands and face per view.
# ----------------------------------------------------------------------------------------

#: Stream numbers mixed into the per-view seeds, so each kind of draw has its own generator.
STREAM_BODY, STREAM_HAND, STREAM_FACE = 0, 1, 2


def view_rng(seed: int, frame: int, view: int, stream: int) -> np.random.Generator:
    """The generator of one (frame, view, stream): independent of order and threads."""
    return np.random.default_rng([int(seed), int(frame), int(view), int(stream)])


def scaled_camera(camera: Camera, scale: float) -> Camera:
    """The same camera at ``scale`` x its resolution (OpenCV pixel centres kept consistent)."""
    if scale == 1.0:
        return camera
    w = max(int(round(camera.width * scale)), 1)
    h = max(int(round(camera.height * scale)), 1)
    sx, sy = w / camera.width, h / camera.height
    K = camera.K.copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 1] *= sy
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return Camera(name=camera.name, K=K, R=camera.R, t=camera.t, width=w, height=h, dist=camera.dist)


def depth_visibility(depth: np.ndarray, instance_map: np.ndarray, camera: Camera, points: np.ndarray,
                     owner: np.ndarray, tolerance_m: float, self_occlusion_m: float) -> np.ndarray:
    """Which world points (N, 3) metres are visible in a rendered depth/instance buffer.

    ``camera`` must match the buffer's resolution; ``owner`` (N,) is the instance id of
    the person each point belongs to. A point is visible when it projects in front of
    the camera inside the image and the surface at its nearest pixel is no nearer than
    ``z - tolerance_m``, or is its own person's no nearer than ``z - self_occlusion_m``.
    NaN points are not visible. Returns (N,) bool.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    owner = np.broadcast_to(np.asarray(owner), (len(pts),))
    uv, z = camera.project(pts, return_depth=True)
    h, w = depth.shape
    with np.errstate(invalid="ignore"):
        u = np.rint(uv[:, 0])
        v = np.rint(uv[:, 1])
        inside = np.isfinite(u) & np.isfinite(v) & (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    visible = np.zeros(len(pts), bool)
    idx = np.flatnonzero(inside)
    if idx.size:
        ui, vi = u[idx].astype(np.int64), v[idx].astype(np.int64)
        buf = depth[vi, ui].astype(np.float64)
        own = instance_map[vi, ui] == owner[idx]
        zi = z[idx]
        visible[idx] = (zi <= buf + tolerance_m) | (own & (zi <= buf + self_occlusion_m))
    return visible


def head_facing(joints_body25: np.ndarray) -> np.ndarray:
    """(P, 3) unit facing direction of each head (world), from the nose and the ears."""
    j = np.asarray(joints_body25, dtype=np.float64)
    ears = 0.5 * (j[:, B.JOINT_INDEX["r_ear"]] + j[:, B.JOINT_INDEX["l_ear"]])
    d = j[:, B.JOINT_INDEX["nose"]] - ears
    d[:, 2] = 0.0
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)


def cluster_decimation(vertices: np.ndarray, faces: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering decimation of a mesh, for fast visibility renders.

    Vertices (V, 3) metres are binned into cubes of ``cell_m``; each cube is represented by
    its first vertex (an actual mesh vertex, so a posed mesh's vertices can be reused), and
    faces are re-indexed to the representatives, dropping the collapsed ones.

    Returns:
        (R,) int64 indices of the kept vertices, (F', 3) int32 faces indexing into them.
    """
    v = np.asarray(vertices, dtype=np.float64)
    cells = np.floor((v - v.min(0)) / cell_m).astype(np.int64)
    _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(first, kind="stable")            # keep representatives in vertex order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    keep = first[order]
    f = rank[inverse[np.asarray(faces, dtype=np.int64)]]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[ok]
    # drop duplicate triangles (same vertex set)
    _, uniq = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return keep.astype(np.int64), np.ascontiguousarray(f[np.sort(uniq)], dtype=np.int32)


_SKIN_CACHE: dict = {}


def _skin_subset(seq, t: int, keep: np.ndarray | None):
    """(P, R, 3) posed positions of the ``keep`` vertices of frame ``t`` of an anny scene
    sequence, by linear blend skinning of only those vertices (expression blendshapes left out: sub-centimetre, face only); None when the
    sequence does not expose its skinning (the caller then uses ``seq.vertices``).

    Uses the scene's skinning state (``_model.point_weights/point_bone_indices``,
    ``_rest_vertices``, ``_transforms``); a public ``vertices(t, vertex_ids)`` in
    appliance.sim.scenes would replace it.
    """
    if keep is None:
        return None
    model = getattr(seq, "_model", None)
    rest = getattr(seq, "_rest_vertices", None)
    transforms = getattr(seq, "_transforms", None)
    if model is None or rest is None or transforms is None or not hasattr(model, "point_weights"):
        return None
    key = (id(seq), id(keep))
    hit = _SKIN_CACHE.get(key)
    if hit is None:
        w = np.asarray(model.point_weights[keep], dtype=np.float32)          # (R, K)
        bones = np.asarray(model.point_bone_indices[keep], dtype=np.int64)   # (R, K)
        rest_np = np.asarray(rest[:, keep], dtype=np.float32)                # (P, R, 3)
        _SKIN_CACHE.clear()
        _SKIN_CACHE[key] = hit = (w, bones, rest_np)
    w, bones, rest_np = hit
    P = rest_np.shape[0]
    tr = np.asarray(transforms[t * P:(t + 1) * P, :, :3, :], dtype=np.float32)  # (P, J, 3, 4)
    out = np.empty_like(rest_np)
    for p in range(P):
        flat = np.ascontiguousarray(tr[p]).reshape(tr.shape[1], 12)
        m = np.einsum("rk,rkc->rc", w, flat[bones]).reshape(-1, 3, 4)           # (R, 3, 4)
        out[p] = np.einsum("rij,rj->ri", m[:, :, :3], rest_np[p]) + m[:, :, 3]
    return out


@dataclass
class FrameVisibility:
    """Depth-buffer visibility of one frame, per view, for the people present.

    Attributes (V views, P present people):
        body: (V, P, 25) bool; hands: (V, P, 2, 21) bool; face: (V, P, 68) bool.
    """

    body: np.ndarray
    hands: np.ndarray
    face: np.ndarray


@dataclass
class FrameDetections:
    """Everything the detector outputs for one frame (pixels), plus provenance.

    Attributes:
        frame: frame index; person_ids: (P,) ids of the people present, in the order the
            provenance indices refer to.
        body: one ViewDetections per view.
        hands: per view, one HandRoiResult per coarse RoI.
        faces: per view, the face detections.
        body_truth, face_truth: per view provenance (tests/diagnostics only).
        visibility: the depth-buffer visibility used.
    """

    frame: int
    person_ids: np.ndarray
    body: list
    hands: list
    faces: list
    body_truth: list
    face_truth: list
    visibility: FrameVisibility


class FrameSimulator:
    """Simulates every detector output of a sequence's frames for a rig.

    Args:
        cameras: the rig (full-resolution cameras).
        cfg: :class:`appliance.sim.config.SimConfig`.
        seed: mixed with frame and view into every generator (see :func:`view_rng`).
    """

    def __init__(self, cameras, cfg, seed: int = 0):
        from appliance.render import renderer as _renderer_mod  # the renderer is optional for tests

        self.cameras = list(cameras)
        self.cfg = cfg
        self.seed = int(seed)
        scale = float(cfg.visibility.depth_scale)
        self.vis_cameras = [scaled_camera(c, scale) for c in self.cameras]
        self._renderers: dict[tuple[int, int], object] = {}
        self._Renderer = _renderer_mod.Renderer
        self._decimated = None   # (kept vertex ids, faces) of the visibility mesh

    def _renderer(self, cam: Camera):
        key = (cam.width, cam.height)
        if key not in self._renderers:
            self._renderers[key] = self._Renderer(cam.width, cam.height, room=False)
        return self._renderers[key]

    def visibility(self, seq, t: int, present: np.ndarray) -> FrameVisibility:
        """Render instance + depth per view (reduced resolution) and test every point."""
        from appliance.render.mesh import Mesh

        idx = np.flatnonzero(present)
        P = len(idx)
        V = len(self.cameras)
        body = np.zeros((V, P, B.NUM_JOINTS), bool)
        hands = np.zeros((V, P, 2, 21), bool)
        face = np.zeros((V, P, 68), bool)
        if P == 0:
            return FrameVisibility(body, hands, face)
        cell = float(self.cfg.visibility.mesh_cell_m)
        if cell > 0:
            if self._decimated is None:   # from frame 0, person 0: independent of the frame order
                self._decimated = cluster_decimation(seq.vertices(0)[0], seq.faces, cell)
            keep, faces = self._decimated
            verts = self._frame_vertices(seq, t, keep)
            grey = np.full((len(keep), 3), 128, np.uint8)
            meshes = [Mesh(verts[p], faces, grey, instance=k) for k, p in enumerate(idx)]
        else:
            verts = self._frame_vertices(seq, t)
            meshes = [Mesh(verts[p], seq.faces, seq.vertex_colors[p], instance=k) for k, p in enumerate(idx)]
        pts_body = np.asarray(seq.joints_body25[t])[idx].reshape(-1, 3)
        pts_hand = np.asarray(seq.hands[t])[idx].reshape(-1, 3)
        pts_face = np.asarray(seq.face68[t])[idx].reshape(-1, 3)
        points = np.concatenate([pts_body, pts_hand, pts_face])
        owner = np.concatenate([np.repeat(np.arange(P), 25), np.repeat(np.arange(P), 42), np.repeat(np.arange(P), 68)])
        vc = self.cfg.visibility
        nb_, nh_ = len(pts_body), len(pts_hand)
        for v, cam in enumerate(self.vis_cameras):
            res = self._renderer(cam).render_instance_depth(cam, meshes)
            vis = depth_visibility(res.depth, res.instance, cam, points, owner, vc.depth_tolerance_m, vc.self_occlusion_m)
            body[v] = vis[:nb_].reshape(P, 25)
            hands[v] = vis[nb_:nb_ + nh_].reshape(P, 2, 21)
            face[v] = vis[nb_ + nh_:].reshape(P, 68)
        return FrameVisibility(body, hands, face)

    def _frame_vertices(self, seq, t: int, keep: np.ndarray | None = None) -> np.ndarray:
        """Posed vertices of frame ``t`` (P, V, 3), or only the ``keep`` ones (P, R, 3).

        One frame at a time (never batched), so the result does not depend on the order
        frames are asked for."""
        verts = _skin_subset(seq, t, keep)
        if verts is None:
            verts = seq.vertices(t)
            if keep is not None:
                verts = verts[:, keep]
        return verts

    def hand_rois(self, view: int, joints_body25: np.ndarray, person_ids: np.ndarray) -> list:
        """Coarse hand RoIs of one view from (ground-truth or tracked) BODY25 skeletons."""
        from appliance.sim.hand_detections import hand_rois_for_view

        return hand_rois_for_view(self.cameras[view], joints_body25, person_ids, self.cfg.hand.roi_radius_m)

    def simulate(self, seq, t: int, hand_rois: list | None = None) -> FrameDetections:
        """All detector outputs of frame ``t``.

        ``hand_rois``: per view, the coarse RoIs to answer (the live detector gets them
        from the tracker); default: RoIs from the ground-truth skeletons.
        """
        from appliance.sim.face_detections import simulate_face_view
        from appliance.sim.hand_detections import simulate_hand_view

        present = np.asarray(seq.present[t], dtype=bool)
        idx = np.flatnonzero(present)
        person_ids = np.asarray(seq.person_ids)[idx]
        vis = self.visibility(seq, t, present)
        j25 = np.asarray(seq.joints_body25[t], dtype=np.float64)[idx]
        hands = np.asarray(seq.hands[t], dtype=np.float64)[idx]
        face = np.asarray(seq.face68[t], dtype=np.float64)[idx]
        hand_pose = np.asarray(seq.hand_pose[t], dtype=np.float64)[idx]
        facing = head_facing(j25)
        body_out, body_truth, hand_out, face_out, face_truth = [], [], [], [], []
        P = len(idx)
        all_pts = np.concatenate([j25.reshape(-1, 3), hands.reshape(-1, 3), face.reshape(-1, 3)])
        nb_, nh_ = P * 25, P * 42
        for v, cam in enumerate(self.cameras):
            uv_all, z_all = cam.project(all_pts, return_depth=True)
            proj_body = (uv_all[:nb_].reshape(P, 25, 2), z_all[:nb_].reshape(P, 25))
            proj_hand = (uv_all[nb_:nb_ + nh_].reshape(P, 2, 21, 2), z_all[nb_:nb_ + nh_].reshape(P, 2, 21))
            proj_face = (uv_all[nb_ + nh_:].reshape(P, 68, 2), z_all[nb_ + nh_:].reshape(P, 68))
            det, truth = simulate_body_view(j25, cam, vis.body[v], self.cfg.body,
                                            view_rng(self.seed, t, v, STREAM_BODY), with_truth=True,
                                            projected=proj_body)
            body_out.append(det)
            body_truth.append(truth)
            rois = hand_rois[v] if hand_rois is not None else self.hand_rois(v, j25, person_ids)
            hand_out.append(simulate_hand_view(hands, hand_pose, vis.hands[v], cam, rois, self.cfg.hand,
                                               view_rng(self.seed, t, v, STREAM_HAND), projected=proj_hand))
            faces, owners = simulate_face_view(face, facing, vis.face[v], cam, self.cfg.face,
                                               view_rng(self.seed, t, v, STREAM_FACE), projected=proj_face)
            face_out.append(faces)
            face_truth.append(owners)
        return FrameDetections(t, person_ids, body_out, hand_out, face_out, body_truth, face_truth, vis)
