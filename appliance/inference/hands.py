"""Hand roles: hand box, 21 keypoints and pose regression from MediaPipe's hand landmark model.

The paper's bootstrapping uses two hand networks: a chirality-blind keypoint detector
(SRHandNet heatmaps) and a chirality-specific pose regressor (FrankMocap), and scores their
agreement ``zeta`` (Eqn. 2). Both modalities come from one run of ``hand_landmark_full``
(224x224) on each hand crop:

- ``hand_keypoints`` (chirality-blind): the 21 image landmarks of the network, in OpenPose
  hand order (MediaPipe's order is the same: wrist, thumb CMC..tip, index, middle, ring,
  pinky), each with the hand-presence score. They do not depend on which side was asked for.
- ``hand_regression`` (chirality-specific): the network's 21 *world* landmarks (metres, a
  3D hand shape regressed with its own handedness), posed into the image for the RoI's
  chirality: when the network's handedness differs from the RoI's side the shape is
  mirrored (x -> -x) first; then a 2D similarity (rotation, scale, translation; no
  reflection) fitted to the keypoints places its xy in the image. ``params`` are the 63
  world coordinates of the (possibly mirrored) shape, ``joints_2d`` the placed joints. For a
  hand of the RoI's chirality the placed joints follow the keypoints (zeta near 1); for the
  other hand the mirrored shape cannot (zeta drops), which is what the double-check NMS
  needs from the regressor.
- ``hand_box``: the box of the 21 keypoints, grown by ``BOX_MARGIN``; its score is the
  hand-presence flag.
- chirality: MediaPipe's handedness output assumes a mirrored (selfie) image; camera images
  are not mirrored, so a score s > 0.5 means the person's left hand here.

Crops (pixels): from the BlazePose wrist, index and pinky points of the person's body crop
in the same frame (:func:`crop_from_pose`), or from the previous keypoints of the same hand
(:func:`crop_from_keypoints`, MediaPipe's tracking crop), else the skeleton RoI square.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.inference.crops import Crop, angle_up
from appliance.inference.regressor import PointRegressor

LM_SIZE = 224
#: Source landmarks of each keypoint's regressor (the same-named landmark first, then its
#: neighbours; the wrist also looks at the knuckles), see :mod:`appliance.inference.regressor`.
HAND_SOURCES: tuple[tuple[int, ...], ...] = ((0, 5, 9, 17),) + tuple(
    (k, k - 1 if k % 4 != 1 else 0) + ((k + 1,) if k % 4 != 0 else ()) for k in range(1, 21))
#: The identity mapping (MediaPipe's 21 landmarks are in OpenPose hand order).
HAND_MAPPING = PointRegressor(HAND_SOURCES, tuple((1.0,) + (0.0,) * (len(s) - 1) for s in HAND_SOURCES),
                              np.zeros((21, 2)))
#: The crop regressor: the identity mapping plus per-keypoint offsets (fraction of the
#: hand's longer side, crop axes: fingers up), the median residual on the rendered studio,
#: scene seed 1; evaluation runs use seed 0. Only the component along the fingers is kept: the
#: across component changes sign between left and right hands (the crop is not mirrored).
#: Re-crops are made from these points.
HAND_CROP_REGRESSOR = PointRegressor(
    HAND_SOURCES,
    HAND_MAPPING.weights,
    np.array([
        (0.0, +0.1141),   # wrist
        (0.0, -0.0363),   # thumb_cmc
        (0.0, +0.0549),   # thumb_mcp
        (0.0, +0.0048),   # thumb_ip
        (0.0, -0.0573),   # thumb_tip
        (0.0, -0.0530),   # index_mcp
        (0.0, -0.0066),   # index_pip
        (0.0, -0.0183),   # index_dip
        (0.0, -0.0154),   # index_tip
        (0.0, -0.0485),   # middle_mcp
        (0.0, -0.0196),   # middle_pip
        (0.0, -0.0399),   # middle_dip
        (0.0, -0.0504),   # middle_tip
        (0.0, -0.0540),   # ring_mcp
        (0.0, -0.0218),   # ring_pip
        (0.0, -0.0413),   # ring_dip
        (0.0, -0.0298),   # ring_tip
        (0.0, -0.0566),   # pinky_mcp
        (0.0, -0.0208),   # pinky_pip
        (0.0, -0.0061),   # pinky_dip
        (0.0, -0.0039),   # pinky_tip
    ]),
)

#: The output regressor: per keypoint, the fitted linear map over its neighbours where it scored
#: better on seed 1 than the offsets alone (``--fit-mapping``), else the offsets (the wrist, the
#: pinky tip and ties); the crops of the refinement pass use :data:`HAND_CROP_REGRESSOR`.
HAND_REGRESSOR = PointRegressor(
    HAND_SOURCES,
    (
        (+1.0000, +0.0000, +0.0000, +0.0000,),   # wrist
        (+0.6976, +0.3181, -0.0157,),   # thumb_cmc
        (+0.4142, +0.3313, +0.2545,),   # thumb_mcp
        (+0.9966, -0.1322, +0.1356,),   # thumb_ip
        (+1.3066, -0.3066,),   # thumb_tip
        (+1.3964, -0.1577, -0.2386,),   # index_mcp
        (+0.8188, +0.3231, -0.1419,),   # index_pip
        (+0.7215, +0.2433, +0.0351,),   # index_dip
        (+1.3352, -0.3352,),   # index_tip
        (+1.2749, -0.0163, -0.2585,),   # middle_mcp
        (+1.0000, +0.0000, +0.0000,),   # middle_pip
        (+1.0000, +0.0000, +0.0000,),   # middle_dip
        (+1.4750, -0.4750,),   # middle_tip
        (+1.4024, -0.1515, -0.2509,),   # ring_mcp
        (+1.1017, +0.0619, -0.1636,),   # ring_pip
        (+1.0000, +0.0000, +0.0000,),   # ring_dip
        (+1.5745, -0.5745,),   # ring_tip
        (+1.3004, -0.1525, -0.1479,),   # pinky_mcp
        (+1.0604, +0.0164, -0.0769,),   # pinky_pip
        (+1.0000, +0.0000, +0.0000,),   # pinky_dip
        (+1.0000, +0.0000,),   # pinky_tip
    ),
    np.array([
        (+0.0000, +0.1141),   # wrist
        (+0.0000, -0.0237),   # thumb_cmc
        (+0.0000, +0.0907),   # thumb_mcp
        (+0.0000, +0.0772),   # thumb_ip
        (+0.0000, -0.0058),   # thumb_tip
        (+0.0000, +0.0031),   # index_mcp
        (+0.0000, -0.0963),   # index_pip
        (+0.0000, -0.0407),   # index_dip
        (+0.0000, -0.0071),   # index_tip
        (+0.0000, -0.0972),   # middle_mcp
        (+0.0000, -0.0196),   # middle_pip
        (+0.0000, -0.0399),   # middle_dip
        (+0.0000, -0.0457),   # middle_tip
        (+0.0000, -0.0085),   # ring_mcp
        (+0.0000, -0.0553),   # ring_pip
        (+0.0000, -0.0413),   # ring_dip
        (+0.0000, -0.0255),   # ring_tip
        (+0.0000, +0.0108),   # pinky_mcp
        (+0.0000, -0.0250),   # pinky_pip
        (+0.0000, -0.0061),   # pinky_dip
        (+0.0000, -0.0039),   # pinky_tip
    ]),
)
#: Box of the keypoints grown by this fraction of its side on each side.
BOX_MARGIN = 0.1
#: BlazePose (wrist, pinky, index) of the left and right hand.
POSE_HAND_POINTS = {0: (15, 17, 19), 1: (16, 18, 20)}


def crop_from_pose(wrist: np.ndarray, pinky: np.ndarray, index: np.ndarray, scale: float = 4.0,
                   shift: float = 0.7) -> Crop:
    """Hand crop from three BlazePose points (px): fingers up, centred ``shift`` x the
    wrist -> knuckles vector beyond the wrist, side ``scale`` x the hand's span (the larger
    of the wrist-knuckles length and the pinky-index distance)."""
    knuckles = 0.5 * (np.asarray(pinky, float) + np.asarray(index, float))
    d = knuckles - wrist
    span = max(float(np.linalg.norm(d)), float(np.linalg.norm(np.asarray(index) - np.asarray(pinky))), 1.0)
    return Crop(center=np.asarray(wrist, float) + shift * d, size=scale * span, angle=angle_up(d))


def crop_from_keypoints(kp: np.ndarray, scale: float = 1.4, shift_y: float = -0.1) -> Crop:
    """Re-crop from 21 hand keypoints (px), as MediaPipe tracks a hand: rotated so the wrist ->
    middle MCP points up, the rotated box of the keypoints, shifted ``shift_y`` of its height
    towards the fingers, side ``scale`` x its longer side."""
    kp = np.asarray(kp, float)[:, :2]
    d = kp[9] - kp[0]
    a = angle_up(d)
    c, s = np.cos(a), np.sin(a)
    R = np.array([[c, -s], [s, c]])
    r = kp @ R.T
    lo, hi = r.min(axis=0), r.max(axis=0)
    center_r = 0.5 * (lo + hi)
    side = float(max(hi - lo))
    center_r = center_r + np.array([0.0, shift_y * (hi - lo)[1]])
    return Crop(center=center_r @ R, size=max(side * scale, 8.0), angle=a)


@dataclass
class HandResult:
    """One hand crop's outputs (image px): keypoints (21, 3) x, y, presence; box (4,); score;
    right_prob: probability that it is the person's right hand; world (21, 3) metres; the
    crop; side_px: the longer side of the keypoints' box in crop axes (image px); raw: the
    network's 21 landmarks (image px) before :data:`HAND_REGRESSOR`; crop_points: the
    landmarks through :data:`HAND_CROP_REGRESSOR` (what re-crops are made from)."""

    keypoints: np.ndarray
    box: np.ndarray
    score: float
    right_prob: float
    world: np.ndarray
    crop: Crop
    side_px: float = 0.0
    raw: np.ndarray | None = None
    crop_points: np.ndarray | None = None


def hand_side(xy_crop: np.ndarray) -> float:
    """Longer side (px, any unit) of the box of keypoints given in crop axes."""
    return float(max(np.ptp(xy_crop[:, 0]), np.ptp(xy_crop[:, 1]), 1e-6))


def decode_hands(outputs: dict[str, np.ndarray], crops: list[Crop], regressor: PointRegressor | None = None
                 ) -> list[HandResult]:
    """HandResults of a batch of hand_landmark_full outputs; keypoints from ``regressor``
    (default :data:`HAND_REGRESSOR`)."""
    regressor = HAND_REGRESSOR if regressor is None else regressor
    lm = outputs["Identity"].reshape(len(crops), 21, 3)
    presence = outputs["Identity_1"].reshape(-1)
    handed = outputs["Identity_2"].reshape(-1)
    world = outputs["Identity_3"].reshape(len(crops), 21, 3)
    res = []
    for k, crop in enumerate(crops):
        side_img = hand_side(lm[k, :, :2]) * crop.size / LM_SIZE
        raw = crop.to_image(lm[k, :, :2], LM_SIZE)
        xy = regressor.apply(raw, _axes(crop), side_img)
        for_crops = HAND_CROP_REGRESSOR.apply(raw, _axes(crop), side_img)
        kp = np.concatenate([xy, np.full((21, 1), float(presence[k]))], axis=1)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        m = BOX_MARGIN * (hi - lo)
        # the network's handedness is that of a mirrored image: > 0.5 = the person's left hand here
        res.append(HandResult(kp, np.concatenate([lo - m, hi + m]), float(presence[k]), float(handed[k]),
                              world[k].astype(np.float64), crop, side_img, raw, for_crops))
    return res


def _axes(crop: Crop) -> np.ndarray:
    c, s = np.cos(crop.angle), np.sin(crop.angle)
    return np.array([[c, -s], [s, c]])


def place_regression(world: np.ndarray, keypoints_xy: np.ndarray, mirror: bool) -> tuple[np.ndarray, np.ndarray]:
    """The regressed shape posed in the image: (params (63,), joints_2d (21, 2) px).

    ``world`` (21, 3) metres; mirrored (x -> -x) when ``mirror``; its xy fitted to the
    keypoints by a 2D similarity without reflection (least squares)."""
    w = np.asarray(world, float).copy()
    if mirror:
        w[:, 0] = -w[:, 0]
    a = w[:, :2] - w[:, :2].mean(axis=0)
    b = np.asarray(keypoints_xy, float)[:, :2]
    bm = b.mean(axis=0)
    bc = b - bm
    # complex least squares: b ~ z * a (z = scale * rotation)
    za = a[:, 0] + 1j * a[:, 1]
    zb = bc[:, 0] + 1j * bc[:, 1]
    den = float(np.vdot(za, za).real)
    z = np.vdot(za, zb) / den if den > 0 else 0.0
    p = z * za
    return w.reshape(-1), np.stack([p.real, p.imag], axis=1) + bm
