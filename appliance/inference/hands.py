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
in the same frame (:func:`crop_from_pose`), else the skeleton RoI square; then the re-crop
(:func:`crop_from_keypoints`) on the located keypoints, made consistent across the views by
:func:`multiview_points` (each hand's located keypoints triangulated over the views that see
it, per keypoint without the views that disagree, and reprojected: the crop's centre was the
lever). The same function answers the views a hand's network did not run in
(appliance.inference.frameset, ``hand_keypoint_views``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.geometry.camera import triangulate_robust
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

#: Sources of the output regressor: every keypoint looks at all 21 landmarks (its own first).
HAND_OUTPUT_SOURCES: tuple[tuple[int, ...], ...] = tuple((k,) + tuple(j for j in range(21) if j != k) for k in range(21))
#: The identity mapping over :data:`HAND_OUTPUT_SOURCES` (the prior of the fit).
HAND_OUTPUT_MAPPING = PointRegressor(HAND_OUTPUT_SOURCES, tuple((1.0,) + (0.0,) * 20 for _ in range(21)),
                                     np.zeros((21, 2)))
#: Ridge of the output regressor's fit (``appliance eval inference --fit-mapping``): weak, the
#: fit has thousands of hands for 21 weights per keypoint.
HAND_FIT_RIDGE = 1e-4

#: The output regressor (the keypoints published): keypoint k = sum_j W[k, j] p_j + s * (0, o_k)
#: in the crop's axes (s: the hand's longer side, px), a linear map over all 21 network
#: landmarks p_j (rows sum to 1, so it moves with the hand; the same for left and right hands,
#: which mirror each other) that absorbs how the network's annotation differs from the body
#: model's joints. Fitted with ``appliance eval inference --data <studio seeds 1, 2, 3, 4>
#: --frames 40 --fit-mapping`` (ridge :data:`HAND_FIT_RIDGE`, 62 000 keypoints) with the
#: service's crops (multi-view re-crops at ``hand_crop_scale`` 1.6); evaluation runs use seed 0
#: (and seed 5, held out too). A map over each keypoint's neighbours only (an earlier table)
#: scored 76.4 % within 5 px on seed 0 and 67.5 % on seed 5; this map with the single-view
#: re-crops at 1.4 79.6 % and 68.6 %; refitted for the multi-view re-crops at 1.6 83.5 % and
#: 77.0 %. Rows: keypoints; columns: landmarks (both in OpenPose hand order).
_HAND_W = np.array([
    [+0.9730, +0.0756, +0.0868, -0.0319, -0.0275, +0.1046, +0.1881, -0.0565, -0.1087, -0.3879, -0.1324, +0.1808, -0.0405, +0.1655, -0.2508, +0.1244, +0.0009, +0.1146, +0.0351, +0.0457, -0.0588],   # wrist
    [+0.7841, +0.1620, -0.2016, +0.1941, +0.0005, +0.2312, +0.2658, -0.0092, -0.1104, -0.1048, +0.2163, +0.0366, -0.0357, +0.1703, -0.2415, -0.2966, +0.1368, -0.3284, +0.1163, -0.0054, +0.0195],   # thumb_cmc
    [+0.5873, +0.4137, -0.6014, +0.3464, +0.1601, +0.2777, +0.1947, -0.0048, +0.0144, -0.0246, +0.3188, +0.0935, -0.0003, +0.0823, -0.2661, -0.3805, +0.2296, -0.4765, -0.0245, -0.1983, +0.2585],   # thumb_mcp
    [+0.3464, +0.5110, -0.8534, +0.3568, +0.4309, +0.2495, +0.0689, +0.0397, +0.0576, +0.0966, +0.5511, +0.1148, +0.0997, +0.0382, -0.2406, -0.5325, +0.2102, -0.5562, -0.1413, -0.3756, +0.5282],   # thumb_ip
    [+0.0630, +0.5839, -0.9245, +0.0392, +0.7336, +0.1885, +0.0143, +0.0624, +0.1271, +0.2225, +0.6163, +0.0747, +0.2289, +0.0425, -0.1069, -0.6694, +0.1878, -0.5504, -0.2281, -0.5436, +0.8381],   # thumb_tip
    [+0.3312, +0.0556, -0.2623, +0.1275, +0.0963, +0.4874, +0.1906, +0.1919, -0.1790, +0.0083, +0.3984, +0.1158, -0.1960, +0.2111, -0.1452, -0.2839, +0.0854, -0.2924, +0.0799, +0.0092, -0.0299],   # index_mcp
    [+0.1337, +0.1345, -0.3335, +0.1076, +0.1389, +0.2704, +0.2760, +0.1618, -0.0263, +0.1244, +0.5084, +0.0591, -0.1631, +0.2043, -0.0777, -0.3450, +0.1151, -0.3334, +0.0355, -0.1408, +0.1499],   # index_pip
    [-0.0116, +0.2411, -0.4464, +0.1289, +0.1798, +0.1706, -0.0651, +0.3775, +0.1404, +0.1210, +0.5965, -0.1088, +0.0275, +0.1438, +0.0018, -0.4519, +0.1944, -0.2761, +0.0258, -0.2519, +0.2627],   # index_dip
    [-0.0665, +0.3658, -0.5839, +0.1859, +0.1977, -0.0774, -0.1043, -0.1093, +0.7049, +0.1382, +0.7751, -0.1275, +0.1580, +0.0198, -0.1277, -0.6770, +0.4472, -0.2514, +0.1709, -0.3280, +0.2897],   # index_tip
    [+0.2293, +0.0112, -0.0386, +0.0225, +0.0093, +0.2550, +0.1807, +0.1609, -0.1897, -0.1028, +0.2228, +0.1444, -0.2055, +0.2655, -0.0327, -0.1494, +0.0560, +0.1195, +0.0956, +0.1111, -0.1653],   # middle_mcp
    [-0.0197, +0.0820, -0.1458, +0.0984, +0.0089, +0.1394, +0.0674, +0.1714, -0.1187, -0.0676, +0.4950, +0.0080, +0.0140, +0.1265, +0.0247, -0.1773, +0.0527, +0.0923, +0.1168, +0.0394, -0.0077],   # middle_pip
    [-0.1280, +0.1622, -0.2862, +0.1662, +0.0152, +0.0412, +0.0062, +0.0388, +0.0983, -0.0194, +0.4317, +0.0271, +0.2648, +0.0073, +0.1089, -0.3999, +0.2251, -0.0377, +0.2609, -0.1044, +0.1218],   # middle_dip
    [-0.1488, +0.2355, -0.4030, +0.2905, -0.0263, -0.0979, -0.0969, -0.0340, +0.2079, +0.0035, +0.4648, -0.3149, +0.8890, -0.1299, +0.2248, -0.5539, +0.3089, -0.2009, +0.3911, -0.1717, +0.1621],   # middle_tip
    [+0.1621, -0.0658, +0.1561, -0.0441, -0.0741, +0.1943, +0.1308, +0.1366, -0.1451, -0.4038, -0.0507, +0.2535, -0.2111, +0.5091, +0.0337, +0.1295, -0.0944, +0.3348, +0.1039, +0.1875, -0.2429],   # ring_mcp
    [-0.0587, -0.0186, +0.0581, +0.0143, -0.0730, +0.2125, +0.0258, +0.1995, -0.1366, -0.2868, -0.0800, +0.1331, -0.1177, +0.0701, +0.3730, +0.1014, +0.0608, +0.4738, +0.0761, +0.0871, -0.1143],   # ring_pip
    [-0.1184, +0.0541, -0.0052, -0.0052, -0.0310, +0.1127, +0.0083, +0.0784, +0.1091, -0.2536, +0.0799, -0.2265, -0.0566, -0.0492, +0.2532, +0.2488, +0.3913, +0.2443, +0.2988, -0.1115, -0.0218],   # ring_dip
    [-0.1772, +0.1913, -0.1020, +0.0671, -0.0813, -0.0061, -0.1034, +0.1364, +0.1698, -0.2896, +0.2030, -0.3528, +0.1138, -0.2104, +0.2784, -0.3876, +1.1785, +0.1417, +0.4760, -0.1992, -0.0466],   # ring_tip
    [+0.0220, +0.0023, +0.1992, +0.0276, -0.1743, +0.0566, +0.1212, +0.0122, -0.0960, -0.3569, -0.1777, +0.3210, -0.1735, -0.0970, +0.0685, +0.3145, -0.1518, +1.1376, -0.0514, +0.2611, -0.2653],   # pinky_mcp
    [-0.1206, +0.0586, +0.1834, -0.0011, -0.1543, -0.0114, +0.0908, +0.0495, -0.1058, -0.3973, -0.2214, +0.2484, -0.0724, +0.0994, +0.0874, +0.3139, +0.0013, +0.7295, +0.3143, +0.1122, -0.2046],   # pinky_pip
    [-0.1317, +0.0774, +0.1652, -0.0048, -0.1250, -0.0333, +0.1004, +0.0053, -0.0332, -0.4291, -0.1378, -0.0059, +0.0442, -0.0275, +0.2213, +0.2052, +0.2155, +0.6291, +0.2257, +0.1303, -0.0912],   # pinky_dip
    [-0.0964, +0.0911, +0.1163, +0.0907, -0.1984, -0.1319, +0.0556, +0.0007, +0.0955, -0.3835, -0.0084, -0.3317, +0.3071, -0.1144, +0.2518, -0.0140, +0.4859, +0.3407, +0.4225, -0.1240, +0.1448],   # pinky_tip
])
#: along-finger offsets o_k (units of the hand's longer side)
_HAND_O = np.array([
    -0.0004,   # wrist
    -0.0796,   # thumb_cmc
    +0.0111,   # thumb_mcp
    +0.0517,   # thumb_ip
    +0.1349,   # thumb_tip
    -0.1665,   # index_mcp
    -0.1341,   # index_pip
    -0.0638,   # index_dip
    +0.0194,   # index_tip
    -0.1840,   # middle_mcp
    -0.1244,   # middle_pip
    -0.0347,   # middle_dip
    +0.0506,   # middle_tip
    -0.1437,   # ring_mcp
    -0.0980,   # ring_pip
    -0.0465,   # ring_dip
    +0.0438,   # ring_tip
    -0.0889,   # pinky_mcp
    -0.0457,   # pinky_pip
    -0.0166,   # pinky_dip
    +0.0414,   # pinky_tip
])
HAND_REGRESSOR = PointRegressor(
    HAND_OUTPUT_SOURCES,
    tuple(tuple(float(_HAND_W[k, j]) for j in src) for k, src in enumerate(HAND_OUTPUT_SOURCES)),
    np.stack([np.zeros(21), _HAND_O], axis=1),
).exact()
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


def multiview_points(cameras, hands: list[tuple], max_residual: float = 0.15, min_views: int = 3,
                     targets: list | None = None) -> list[list[np.ndarray] | None]:
    """Each hand's 21 keypoints made consistent over its views: triangulated and reprojected.

    Args:
        cameras: the rig (:class:`appliance.geometry.CameraGroup`).
        hands: per hand ``(views, points, weights, sides_px)``: the view index of each of its
            items (distinct), (21, 2) px keypoints per item, a weight per item (the hand
            presence: positive weights are floored at 0.05, 0 leaves the item out) and the
            hand's longer side per item (px, the scale of the outlier test).
        max_residual: per keypoint, a view whose reprojection error is above this fraction of
            its hand's side is an outlier (a wrong hand, a finger taken for another in one
            view): each keypoint is triangulated from the pair of views that explains its views
            best (the least weighted sum of squared errors, each capped at this) and then from
            all the views that pair leaves within it
            (:func:`appliance.geometry.camera.triangulate_robust`).
        min_views: a hand with fewer items of positive weight gets None.
        targets: per hand the views to project it into (default: its own views).

    Returns:
        per hand, per target view the (21, 2) px projection of the triangulated hand, or None
        when it has too few views or cannot be triangulated. Each camera undistorts and
        projects once for all hands.
    """
    weights = [np.asarray(h[2], float) for h in hands]
    ok = [len(set(h[0])) == len(h[0]) and int((w > 0).sum()) >= max(min_views, 2) for h, w in zip(hands, weights)]
    # undistort every camera's points of all hands at once
    per_cam: dict[int, list[tuple[int, int]]] = {}
    for k, h in enumerate(hands):
        if ok[k]:
            for i, v in enumerate(h[0]):
                if weights[k][i] > 0:
                    per_cam.setdefault(int(v), []).append((k, i))
    xy = {}
    for v, items in per_cam.items():
        n = cameras[v].pixels_to_normalized(np.concatenate([np.asarray(hands[k][1][i], float)[:, :2] for k, i in items]))
        for m, (k, i) in enumerate(items):
            xy[k, i] = n[21 * m: 21 * (m + 1)]
    X_of: dict[int, np.ndarray] = {}
    for k, (views, _, _, sides) in enumerate(hands):
        if not ok[k]:
            continue
        use = np.flatnonzero(weights[k] > 0)
        cams = [cameras[views[i]] for i in use]
        xk = np.stack([xy[k, i] for i in use])                                                # (n, 21, 2)
        Rt = np.stack([np.hstack([c.R, c.t[:, None]]) for c in cams])                          # (n, 3, 4)
        scale = np.array([0.5 * (c.K[0, 0] + c.K[1, 1]) for c in cams]) / np.maximum(np.asarray(sides, float)[use], 1.0)
        w = np.repeat(np.maximum(weights[k][use], 0.05)[:, None], 21, axis=1)                 # (n, 21)
        X = triangulate_robust(xk, w, Rt, scale, max_residual)
        if X is not None:
            X_of[k] = X
    # project every camera's hands at once
    targets = [list(h[0]) for h in hands] if targets is None else [list(t) for t in targets]
    out: list[list | None] = [[None] * len(targets[k]) if k in X_of else None for k in range(len(hands))]
    to_cam: dict[int, list[tuple[int, int]]] = {}
    for k in X_of:
        for i, v in enumerate(targets[k]):
            to_cam.setdefault(int(v), []).append((k, i))
    for v, items in to_cam.items():
        uv = cameras[v].project(np.concatenate([X_of[k] for k, _ in items]))
        for m, (k, i) in enumerate(items):
            out[k][i] = uv[21 * m: 21 * (m + 1)]
    return [o if o is not None and all(np.isfinite(p).all() for p in o) else None for o in out]


@dataclass
class HandResult:
    """One hand crop's outputs (image px): keypoints (21, 3) x, y, presence; box (4,); score;
    right_prob: probability that it is the person's right hand; world (21, 3) metres; the
    crop; side_px: the longer side of the keypoints' box in crop axes (image px); raw: the
    network's 21 landmarks (image px) before :data:`HAND_REGRESSOR`; crop_points: the
    landmarks through :data:`HAND_CROP_REGRESSOR` (what re-crops are made from); source:
    ``"crop"`` (the network ran on this view's crop) or ``"views"`` (not run in this view: the
    hand triangulated from its other views and projected here, raw None)."""

    keypoints: np.ndarray
    box: np.ndarray
    score: float
    right_prob: float
    world: np.ndarray
    crop: Crop
    side_px: float = 0.0
    raw: np.ndarray | None = None
    crop_points: np.ndarray | None = None
    source: str = "crop"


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
