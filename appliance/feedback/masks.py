"""Person masks rendered into every view, softened into continuous occupancy (feedback stage).

Paper section "Feedback Mechanism": the models of the previous frame are rendered into each
view; the binary person masks are softened by a distance transform into the occupancy
``tau^i(c) in [0, 1]`` of person ``i`` at a pixel (1 inside the mask, falling linearly to 0
``falloff_px`` pixels outside), and the next frame's temporal edges are reweighted by it
(:func:`reweight_temporal_edges`).

Rendering here is of the capsule proxy (:mod:`appliance.feedback.proxy`) of 3D skeletons,
with a z-buffer so a person hidden behind another gets no mask there. Masks are rendered at
``scale`` x the image size (pixel centres follow OpenCV: pixel (u, v) of the small image
covers full-resolution pixels around ((u + 0.5) / scale - 0.5, ...)).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from appliance.feedback.proxy import capsules_array


@njit(cache=True)
def _raster_capsules(uv, depth, rad_px, pairs, h, w, scale, ids, zbuf):
    """Z-buffered capsules of P people into ids (h, w) int (-1 = none); uv/depth/rad (P, C, 2)."""
    P = uv.shape[0]
    C = pairs.shape[0]
    for p in range(P):
        for c in range(C):
            ax, ay = uv[p, c, 0, 0] * scale, uv[p, c, 0, 1] * scale
            bx, by = uv[p, c, 1, 0] * scale, uv[p, c, 1, 1] * scale
            za, zb = depth[p, c, 0], depth[p, c, 1]
            ra, rb = rad_px[p, c, 0] * scale, rad_px[p, c, 1] * scale
            if not (np.isfinite(ax) and np.isfinite(ay) and np.isfinite(bx) and np.isfinite(by)):
                continue
            if not (za > 0 and zb > 0):
                continue
            r = max(ra, rb)
            x0 = max(int(np.floor(min(ax, bx) - r)), 0)
            x1 = min(int(np.ceil(max(ax, bx) + r)), w - 1)
            y0 = max(int(np.floor(min(ay, by) - r)), 0)
            y1 = min(int(np.ceil(max(ay, by) + r)), h - 1)
            dx, dy = bx - ax, by - ay
            L2 = dx * dx + dy * dy
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    # pixel centre in full-resolution-scaled coordinates
                    px = x + 0.5 - 0.5 * scale
                    py = y + 0.5 - 0.5 * scale
                    t = 0.0
                    if L2 > 1e-12:
                        t = ((px - ax) * dx + (py - ay) * dy) / L2
                        t = min(max(t, 0.0), 1.0)
                    qx, qy = ax + t * dx - px, ay + t * dy - py
                    rr = ra + t * (rb - ra)
                    if qx * qx + qy * qy <= rr * rr:
                        z = za + t * (zb - za)
                        if z < zbuf[y, x]:
                            zbuf[y, x] = z
                            ids[y, x] = p


def render_instance_mask(camera, joints: np.ndarray, scale: float = 0.25) -> np.ndarray:
    """(h, w) int32 person index (row of ``joints``) of each pixel, -1 where nobody.

    Args:
        camera: the view's :class:`~appliance.geometry.Camera`.
        joints: (P, 25, >=3) BODY25 world metres (NaN = missing: its capsules are skipped).
        scale: mask size / image size.
    """
    h, w = max(1, int(round(camera.height * scale))), max(1, int(round(camera.width * scale)))
    ids = np.full((h, w), -1, np.int32)
    joints = np.asarray(joints, np.float64).reshape(-1, 25, np.shape(joints)[-1] if np.size(joints) else 3)
    if not len(joints):
        return ids
    pairs, radii = capsules_array()
    ends = joints[:, :, :3][:, pairs]                                   # (P, C, 2, 3)
    uv, z = camera.project(ends, return_depth=True)
    f_px = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        rad_px = f_px * radii[None, :, None] / z
    zbuf = np.full((h, w), np.inf)
    _raster_capsules(np.ascontiguousarray(uv), np.ascontiguousarray(np.nan_to_num(z, nan=-1.0)),
                     np.ascontiguousarray(np.nan_to_num(rad_px, nan=0.0)), pairs, h, w, float(scale), ids, zbuf)
    return ids


@dataclass
class Occupancy:
    """Soft occupancy of one person in one view, stored on the box where it is non-zero.

    Attributes:
        y0, x0: top-left mask pixel of ``tau``; tau: (h, w) float32 in [0, 1].
    """

    y0: int
    x0: int
    tau: np.ndarray

    def dense(self, shape: tuple[int, int]) -> np.ndarray:
        out = np.zeros(shape, np.float32)
        h, w = self.tau.shape
        out[self.y0:self.y0 + h, self.x0:self.x0 + w] = self.tau
        return out


def soft_occupancy(ids: np.ndarray, people: int, falloff_px: float, scale: float) -> list[Occupancy | None]:
    """Per person (row of the rendered joints), its occupancy: 1 inside its mask,
    ``1 - d / falloff_px`` outside (``d`` = distance to the mask in full-resolution pixels),
    0 beyond; None when the person has no mask in this view. Only the mask's box grown by the
    falloff is computed (distance transform on that crop)."""
    h, w = ids.shape
    fall = max(falloff_px * scale, 1e-6)
    pad = int(np.ceil(fall)) + 1
    out: list[Occupancy | None] = []
    for i in range(people):
        ys, xs = np.nonzero(ids == i)
        if not len(ys):
            out.append(None)
            continue
        y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, h)
        x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, w)
        outside = (ids[y0:y1, x0:x1] != i).astype(np.uint8)
        d = cv2.distanceTransform(outside, cv2.DIST_L2, 3)
        out.append(Occupancy(int(y0), int(x0), np.clip(1.0 - d / fall, 0.0, 1.0).astype(np.float32)))
    return out


@dataclass
class FeedbackMasks:
    """Soft occupancy of every track in every view (the feedback of one frame).

    Attributes:
        tau: per view, per track (tracker-slot order), its :class:`Occupancy` or None.
        shapes: per view, the mask size (h, w); scale: mask size / image size.
    """

    tau: list[list[Occupancy | None]]
    shapes: list[tuple[int, int]]
    scale: float

    def tracks(self, view: int) -> int:
        return len(self.tau[view])

    def at(self, view: int, uv: np.ndarray) -> np.ndarray:
        """(T, n) occupancy of every track at full-resolution pixels uv (n, 2) of ``view``."""
        occ = self.tau[view]
        out = np.zeros((len(occ), len(uv)), np.float32)
        h, w = self.shapes[view]
        x = np.clip(np.floor((np.asarray(uv)[:, 0] + 0.5) * self.scale).astype(np.int64), 0, w - 1)
        y = np.clip(np.floor((np.asarray(uv)[:, 1] + 0.5) * self.scale).astype(np.int64), 0, h - 1)
        for t, o in enumerate(occ):
            if o is None:
                continue
            yy, xx = y - o.y0, x - o.x0
            inside = (yy >= 0) & (xx >= 0) & (yy < o.tau.shape[0]) & (xx < o.tau.shape[1])
            out[t, inside] = o.tau[yy[inside], xx[inside]]
        return out


def render_feedback(cameras, joints: np.ndarray, scale: float = 0.125, falloff_px: float = 40.0) -> FeedbackMasks:
    """Render ``joints`` (T, 25, >=3; one row per track) into every camera and soften them."""
    T = len(joints)
    tau, shapes = [], []
    for cam in cameras:
        ids = render_instance_mask(cam, joints, scale)
        tau.append(soft_occupancy(ids, T, falloff_px, scale))
        shapes.append(ids.shape)
    return FeedbackMasks(tau, shapes, scale)


def reweight_temporal_edges(temp: np.ndarray, node_view: np.ndarray, uv: np.ndarray, masks: FeedbackMasks) -> None:
    """``z^k(c) <- tau^k(c) / sum_i tau^i(c) * z^k(c)`` in place (paper Eqn. 4).

    ``temp``: (T, N) temporal edge weights (-1 = no edge) of the N candidates; ``node_view``
    (N,) and ``uv`` (N, >=2) their view and pixel. Candidates outside every mask (sum 0) keep
    their edges.
    """
    if temp.size == 0:
        return
    for v in range(len(masks.shapes)):
        nodes = np.nonzero(node_view == v)[0]
        if not len(nodes):
            continue
        tau = masks.at(v, uv[nodes, :2]).astype(np.float64)        # (T, n)
        s = tau.sum(axis=0)
        ok = s > 0
        if not ok.any():
            continue
        sub = temp[:, nodes]
        factor = np.where(ok[None, :], tau / np.where(ok, s, 1.0)[None, :], 1.0)
        temp[:, nodes] = np.where(sub >= 0, sub * factor, sub)
