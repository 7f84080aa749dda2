"""Simulated hand detections: a hand detector inside skeleton-guided RoIs, 21 keypoints per
box (heatmap style) and a pose regression per box.

Stands in for SRHandNet (boxes + keypoints) and the FrankMocap hand regressor, as the
paper's bootstrapping stage calls them (settings in :class:`appliance.sim.config.HandSimConfig`):

- The caller gives coarse RoIs (:class:`HandRoi`): a square of half-size ``radius`` px around
  ``center`` px, the projection of a 3D sphere around one hand of one skeleton, plus the
  chirality (0 left, 1 right) the skeleton says it is.
- The detector returns a tight box for **every** detectable hand whose box lies mostly
  inside that RoI -- including other people's hands and the person's other hand, so close
  hands give several boxes per RoI and overlapping RoIs share boxes (the ambiguity the
  paper's double-check NMS resolves).
- Keypoints (21, OpenPose hand order: wrist, thumb 1-4, index 5-8, middle 9-12, ring 13-16,
  pinky 17-20) are the true projections plus small noise where the point is visible in
  the depth buffer, and large noise with low scores where it is hidden; they do not
  depend on the RoI's chirality (a heatmap detector is chirality-blind).
- The regression runs with the RoI's chirality: on a hand of that chirality it returns the
  hand's pose parameters with small noise and 2D joints that follow the hand (all 21,
  occluded ones too) but are off by a smooth shift/scale error (not pixel-aligned); on a
  hand of the other chirality it returns scrambled pose parameters and joints mirrored in
  the box (wrong, and inconsistent with the keypoints).
- A detectable hand is missed with ``miss_rate``; false-positive boxes appear in a RoI at
  ``false_positive_rate``.

Everything drawn per hand is drawn once per view, before the RoIs are looked at, so the
same hand gives the same box, keypoints and regressions in every RoI that finds it.
Pixels are full-resolution OpenCV pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.bootstrap.rois import (  # noqa: F401 - the RoIs the simulated detector answers
    LEFT, RIGHT, ROI_FOREARM_EXTENSION, HandRoi, hand_rois_for_view, roi_from_arm,
)
from appliance.geometry import Camera
from appliance.sim.config import HandSimConfig
from appliance.sim.detections import in_image, noise_sigma

NUM_HAND_JOINTS = 21
#: Hand joints whose mean is the hand centre (wrist and the five MCPs / thumb CMC).
HAND_CENTER_JOINTS = (0, 1, 5, 9, 13, 17)


@dataclass
class HandDetection:
    """One tight box found inside a RoI, with both networks' outputs (pixels).

    Attributes:
        box: (4,) x0, y0, x1, y1 px; score: detector confidence in [0, 1].
        keypoints: (21, 3) x px, y px, score (heatmap detector).
        pose: (K,) hand pose parameters regressed for the RoI's chirality (radians).
        joints2d: (21, 2) px, the regressed hand's joints in the image.
    """

    box: np.ndarray
    score: float
    keypoints: np.ndarray
    pose: np.ndarray
    joints2d: np.ndarray


@dataclass
class HandRoiResult:
    """The detections of one RoI (sorted by decreasing score)."""

    roi: HandRoi
    detections: list[HandDetection]
    #: Provenance per detection: (person index, side) of the true hand, (-1, -1) for a
    #: false positive. For tests and diagnostics; never published.
    truth: list[tuple[int, int]]


@dataclass
class _HandDraw:
    """Per-view draws for one true hand."""

    detectable: bool
    box: np.ndarray
    score: float
    keypoints: np.ndarray
    regression_same: tuple[np.ndarray, np.ndarray]
    regression_other: tuple[np.ndarray, np.ndarray]


def _draw_hand(uv, depth, pose, visible, camera, cfg, rng) -> _HandDraw:
    inside = in_image(uv, depth, camera)
    seen = visible & inside
    # fixed number of draws per hand, whatever the outcome (order independence)
    u_miss = rng.random()
    jitter = rng.standard_normal(4)
    noise = rng.standard_normal((NUM_HAND_JOINTS, 2))
    u_score = rng.random(NUM_HAND_JOINTS)
    shift = rng.standard_normal(2)
    scale = rng.standard_normal()
    joint_noise = rng.standard_normal((NUM_HAND_JOINTS, 2))
    pose_noise = rng.standard_normal(pose.shape)
    pose_noise_other = rng.standard_normal(pose.shape)
    u_box_score = rng.random()

    frac = float(seen.mean())
    detectable = bool(frac >= cfg.min_visible_fraction and u_miss >= cfg.miss_rate and np.isfinite(uv[inside]).all())
    empty = np.zeros((0,))
    if not inside.any():
        return _HandDraw(False, np.zeros(4), 0.0, np.zeros((NUM_HAND_JOINTS, 3)), (empty, empty), (empty, empty))
    pts = uv[inside]
    lo, hi = pts.min(0), pts.max(0)
    size = max(float((hi - lo).max()), 4.0)
    c = 0.5 * (lo + hi)
    half = 0.5 * size * (1.0 + 2.0 * cfg.box_margin)
    box = np.array([c[0] - half, c[1] - half, c[0] + half, c[1] + half]) + cfg.box_jitter * size * jitter
    box[[0, 2]] = np.clip(box[[0, 2]], 0, camera.width - 1)
    box[[1, 3]] = np.clip(box[[1, 3]], 0, camera.height - 1)
    bsize = max(box[2] - box[0], box[3] - box[1], 1.0)

    safe_uv = np.where(np.isfinite(uv), uv, c)
    sigma = noise_sigma(cfg.keypoint_noise_px, cfg.noise_per_metre, cfg.noise_ref_depth_m, np.nan_to_num(depth))
    sigma = np.where(seen, sigma, sigma * cfg.occluded_noise_scale + 0.05 * bsize)
    kp_xy = safe_uv + noise * sigma[:, None]
    kp_xy[:, 0] = np.clip(kp_xy[:, 0], box[0], box[2])
    kp_xy[:, 1] = np.clip(kp_xy[:, 1], box[1], box[3])
    lo_v, hi_v = cfg.visible_score
    lo_o, hi_o = cfg.occluded_score
    kp_score = np.where(seen, lo_v + (hi_v - lo_v) * u_score, lo_o + (hi_o - lo_o) * u_score)
    keypoints = np.column_stack([kp_xy, kp_score])

    bc = 0.5 * (box[:2] + box[2:])
    reg_xy = bc + (1.0 + cfg.regression_scale_std * scale) * (safe_uv - bc)
    reg_xy = reg_xy + cfg.regression_shift * bsize * shift + cfg.regression_joint_noise * bsize * joint_noise
    same = (pose + cfg.pose_param_noise * pose_noise, reg_xy)
    mirrored = reg_xy.copy()
    mirrored[:, 0] = box[0] + box[2] - mirrored[:, 0]
    other = (pose + cfg.wrong_chirality_pose_noise * pose_noise_other, mirrored)
    score = float(np.clip(0.5 + 0.45 * frac + 0.05 * u_box_score, 0.0, 1.0))
    return _HandDraw(detectable, box, score, keypoints, same, other)


def simulate_hand_view(
    hands_world: np.ndarray,
    hand_pose: np.ndarray,
    visible: np.ndarray,
    camera: Camera,
    rois: list[HandRoi],
    cfg: HandSimConfig,
    rng: np.random.Generator,
    projected: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[HandRoiResult]:
    """Answer hand RoIs in one view.

    Args:
        hands_world: (P, 2, 21, 3) true hand joints [left, right], world metres.
        hand_pose: (P, 2, K) true hand pose parameters.
        visible: (P, 2, 21) bool, hand joint visible in the depth buffer.
        camera: the view's camera; rois: the coarse RoIs to answer, in order.
        cfg: hand settings; rng: this view's generator.
        projected: optional (uv (P, 2, 21, 2), depth (P, 2, 21)) = ``camera.project(hands_world)``.

    Returns:
        One :class:`HandRoiResult` per RoI, in the order given.
    """
    hands_world = np.asarray(hands_world, dtype=np.float64)
    P = hands_world.shape[0]
    hand_pose = np.asarray(hand_pose, dtype=np.float64)
    hand_pose = hand_pose.reshape(P, 2, -1) if P else hand_pose.reshape(0, 2, hand_pose.shape[-1])
    visible = np.asarray(visible, dtype=bool).reshape(P, 2, NUM_HAND_JOINTS)
    uv, depth = projected if projected is not None else camera.project(hands_world, return_depth=True)
    draws = [[_draw_hand(uv[p, s], depth[p, s], hand_pose[p, s], visible[p, s], camera, cfg, rng) for s in (LEFT, RIGHT)]
             for p in range(P)]
    K = hand_pose.shape[-1]
    results = []
    for roi in rois:
        found: list[tuple[HandDetection, tuple[int, int]]] = []
        for p in range(P):
            for s in (LEFT, RIGHT):
                d = draws[p][s]
                if not d.detectable or roi.fraction_inside(d.box) < cfg.min_box_overlap:
                    continue
                pose, joints2d = d.regression_same if s == roi.side else d.regression_other
                found.append((HandDetection(d.box.copy(), d.score, d.keypoints.copy(), pose.copy(), joints2d.copy()), (p, s)))
        for _ in range(int(rng.poisson(cfg.false_positive_rate))):
            found.append((_false_positive(roi, K, camera, cfg, rng), (-1, -1)))
        found.sort(key=lambda item: -item[0].score)
        results.append(HandRoiResult(roi, [f[0] for f in found], [f[1] for f in found]))
    return results


def _false_positive(roi: HandRoi, K: int, camera: Camera, cfg: HandSimConfig, rng: np.random.Generator) -> HandDetection:
    half = roi.radius * rng.uniform(0.25, 0.5)
    c = roi.center + rng.uniform(-0.5, 0.5, size=2) * roi.radius
    box = np.array([c[0] - half, c[1] - half, c[0] + half, c[1] + half])
    box[[0, 2]] = np.clip(box[[0, 2]], 0, camera.width - 1)
    box[[1, 3]] = np.clip(box[[1, 3]], 0, camera.height - 1)
    xy = box[:2] + rng.random((NUM_HAND_JOINTS, 2)) * (box[2:] - box[:2])
    lo, hi = cfg.occluded_score
    kp = np.column_stack([xy, lo + (hi - lo) * rng.random(NUM_HAND_JOINTS)])
    joints2d = xy + rng.standard_normal((NUM_HAND_JOINTS, 2)) * 0.1 * half
    return HandDetection(box, float(rng.uniform(0.2, 0.4)), kp, rng.standard_normal(K) * 0.5, joints2d)
