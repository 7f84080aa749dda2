"""Simulated face detections: 68 landmarks (iBUG 300-W order) per visible face.

Stands in for FaceAlignment (settings in :class:`appliance.sim.config.FaceSimConfig`). A
face is reported in a view when the head faces the camera (cosine between the facing
direction and the direction to the camera above ``min_facing_cos``), at least
``min_visible_fraction`` of its landmarks are visible in the depth buffer and inside the
image, and it is not missed (``miss_rate``). Landmarks are the true projections plus
depth-scaled Gaussian noise, larger (and lower-scored) where hidden. Faces are sorted by
decreasing score, so their order says nothing about identity. Pixels are full-resolution
OpenCV pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.geometry import Camera
from appliance.sim.config import FaceSimConfig
from appliance.sim.detections import in_image, noise_sigma

NUM_FACE_LANDMARKS = 68


@dataclass
class FaceDetection:
    """One face in one view.

    Attributes:
        box: (4,) x0, y0, x1, y1 px; score: confidence in [0, 1].
        landmarks: (68, 3) x px, y px, score.
    """

    box: np.ndarray
    score: float
    landmarks: np.ndarray


def simulate_face_view(
    face_world: np.ndarray,
    facing: np.ndarray,
    visible: np.ndarray,
    camera: Camera,
    cfg: FaceSimConfig,
    rng: np.random.Generator,
    projected: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[list[FaceDetection], list[int]]:
    """Detect faces in one view.

    Args:
        face_world: (P, 68, 3) true landmarks, world metres.
        facing: (P, 3) unit facing direction of each head (world).
        visible: (P, 68) bool, landmark visible in the depth buffer.
        camera: the view's camera; cfg: face settings; rng: this view's generator.
        projected: optional (uv (P, 68, 2), depth (P, 68)) = ``camera.project(face_world)``.

    Returns:
        (detections sorted by decreasing score, index of the person each came from).
    """
    face_world = np.asarray(face_world, dtype=np.float64)
    P = face_world.shape[0]
    visible = np.asarray(visible, dtype=bool).reshape(P, NUM_FACE_LANDMARKS)
    found: list[tuple[FaceDetection, int]] = []
    uv_all, depth_all = projected if projected is not None else camera.project(face_world, return_depth=True)
    for p in range(P):
        uv, depth = uv_all[p], depth_all[p]
        noise = rng.standard_normal((NUM_FACE_LANDMARKS, 2))
        u_score = rng.random(NUM_FACE_LANDMARKS)
        u_miss = rng.random()
        inside = in_image(uv, depth, camera)
        seen = inside & visible[p]
        centroid = np.nanmean(face_world[p], axis=0)
        to_cam = camera.center - centroid
        to_cam /= max(np.linalg.norm(to_cam), 1e-9)
        facing_cos = float(np.dot(np.asarray(facing[p], float), to_cam))
        frac = float(seen.mean())
        if facing_cos <= cfg.min_facing_cos or frac < cfg.min_visible_fraction or u_miss < cfg.miss_rate:
            continue
        if not inside.all():
            continue
        sigma = noise_sigma(cfg.noise_px, cfg.noise_per_metre, cfg.noise_ref_depth_m, depth)
        sigma = np.where(seen, sigma, sigma * cfg.occluded_noise_scale)
        xy = uv + noise * sigma[:, None]
        lo_v, hi_v = cfg.visible_score
        lo_o, hi_o = cfg.occluded_score
        score = np.where(seen, lo_v + (hi_v - lo_v) * u_score, lo_o + (hi_o - lo_o) * u_score)
        lo, hi = xy.min(0), xy.max(0)
        m = cfg.box_margin * (hi - lo)
        box = np.concatenate([np.maximum(lo - m, 0), np.minimum(hi + m, [camera.width - 1, camera.height - 1])])
        conf = float(np.clip(0.4 + 0.5 * frac * max(facing_cos, 0.0) + 0.1 * u_score[0], 0.0, 1.0))
        found.append((FaceDetection(box, conf, np.column_stack([xy, score])), p))
    found.sort(key=lambda item: -item[0].score)
    return [f[0] for f in found], [f[1] for f in found]
