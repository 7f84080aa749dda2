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
#: --frames 40 --fit-mapping`` (ridge :data:`HAND_FIT_RIDGE`, 62 000 keypoints); evaluation
#: runs use seed 0 (and seed 5, held out too). A map over each keypoint's neighbours only (the
#: table before) scored 76.4 % within 5 px on seed 0 and 67.5 % on seed 5; this one 79.6 % and
#: 68.6 %. Rows: keypoints; columns: landmarks (both in OpenPose hand order).
_HAND_W = np.array([
    [+0.8906, +0.2828, +0.0106, +0.0659, -0.0387, +0.2002, +0.0800, -0.1435, -0.0535, -0.5309, -0.1512, +0.1752, -0.0885, +0.1515, -0.2184, +0.0984, +0.0085, +0.1623, +0.1091, +0.0998, -0.1103],   # wrist
    [+0.7308, +0.2107, -0.2153, +0.1226, +0.1076, +0.5119, +0.0469, -0.1053, +0.0035, -0.1852, +0.1290, +0.1764, -0.1640, +0.1410, -0.4300, -0.2436, +0.2123, -0.2089, +0.1839, +0.0843, -0.1086],   # thumb_cmc
    [+0.7035, +0.3905, -0.5574, +0.3462, +0.2129, +0.6025, -0.1766, -0.0225, +0.0992, -0.1638, +0.4034, +0.1926, -0.1978, -0.1078, -0.5149, -0.3974, +0.4443, -0.3937, +0.1645, -0.0715, +0.0438],   # thumb_mcp
    [+0.5764, +0.4304, -0.9240, +0.5151, +0.4033, +0.6358, -0.3264, +0.0700, +0.2017, -0.0302, +0.4847, +0.1225, -0.0486, -0.3347, -0.2513, -0.4607, +0.3695, -0.4862, +0.0582, -0.2364, +0.2312],   # thumb_ip
    [+0.3444, +0.5331, -1.0223, +0.2226, +0.6765, +0.5027, -0.3825, +0.0942, +0.2968, +0.1545, +0.5500, +0.0729, +0.0228, -0.4057, +0.0005, -0.4812, +0.3403, -0.5415, -0.1289, -0.3449, +0.4958],   # thumb_tip
    [+0.3082, -0.0622, -0.3222, +0.1357, +0.0814, +0.7998, +0.1558, +0.0333, +0.0221, -0.0163, +0.1649, +0.2256, -0.1685, +0.1621, -0.0779, -0.2626, +0.0414, -0.3370, +0.1865, +0.0533, -0.1234],   # index_mcp
    [+0.1570, -0.0305, -0.3569, +0.1212, +0.1090, +0.4972, +0.2352, +0.0187, +0.1580, +0.2347, +0.2562, +0.1396, -0.0692, +0.1061, +0.0710, -0.3299, +0.0463, -0.4735, +0.1473, -0.0575, +0.0202],   # index_pip
    [+0.0341, +0.1355, -0.5166, +0.2044, +0.1211, +0.3026, -0.0162, +0.0885, +0.3841, +0.2513, +0.4624, -0.0496, +0.0524, +0.0333, +0.0829, -0.4595, +0.2422, -0.4386, +0.1751, -0.2191, +0.1295],   # index_dip
    [+0.0215, +0.3148, -0.7086, +0.3925, +0.0752, +0.1222, -0.2323, -0.2763, +0.9124, +0.2165, +0.6847, -0.1283, +0.1143, -0.1575, -0.0292, -0.6259, +0.5393, -0.3584, +0.2520, -0.3323, +0.2033],   # index_tip
    [+0.1198, -0.0566, -0.0555, -0.0687, +0.0345, +0.3315, +0.2461, +0.0378, -0.0566, +0.1075, +0.0278, +0.2278, -0.1709, +0.2672, +0.0721, -0.1643, +0.0342, +0.0332, +0.0970, +0.1182, -0.1823],   # middle_mcp
    [-0.1093, -0.0283, -0.1139, +0.0073, +0.0170, +0.2248, +0.1200, +0.0910, -0.0658, +0.1183, +0.2566, +0.1895, +0.0639, +0.1583, +0.1276, -0.2088, +0.0645, -0.0185, +0.1279, +0.0151, -0.0372],   # middle_pip
    [-0.2069, +0.1240, -0.2670, +0.1469, -0.0078, +0.0410, -0.0020, +0.0261, +0.0678, +0.2035, +0.2170, +0.1947, +0.3298, +0.0037, +0.2685, -0.4216, +0.2378, -0.1505, +0.2189, -0.1463, +0.1224],   # middle_dip
    [-0.2264, +0.2590, -0.4550, +0.3168, -0.0566, -0.0309, -0.1341, -0.0100, +0.1364, +0.2098, +0.4016, -0.3461, +0.9739, -0.2335, +0.2333, -0.6000, +0.4591, -0.1526, +0.3209, -0.2978, +0.2321],   # middle_tip
    [+0.0034, -0.0178, +0.0874, -0.1320, -0.0364, +0.2514, +0.1913, +0.1240, -0.1141, -0.2485, -0.2043, +0.2189, -0.1040, +0.5890, +0.1361, -0.0004, -0.0813, +0.2112, +0.1445, +0.2110, -0.2294],   # ring_mcp
    [-0.2094, -0.0092, +0.0996, -0.1429, -0.0430, +0.1628, +0.0960, +0.2592, -0.1453, -0.0479, -0.3064, +0.1118, +0.0105, +0.1575, +0.6279, -0.0591, +0.0771, +0.3223, +0.0191, +0.1094, -0.0899],   # ring_pip
    [-0.2946, +0.0685, +0.0437, -0.0805, -0.0563, +0.0627, +0.0256, +0.2489, -0.0966, -0.0490, -0.1157, -0.0807, +0.0858, +0.0437, +0.3881, +0.0836, +0.4472, +0.2863, +0.0487, -0.1325, +0.0731],   # ring_dip
    [-0.3503, +0.2600, -0.0672, +0.0214, -0.1089, -0.1316, -0.0732, +0.1646, +0.1283, -0.0682, +0.1710, -0.4219, +0.2072, -0.1546, +0.4332, -0.4962, +1.2530, +0.2689, +0.1590, -0.3611, +0.1666],   # ring_tip
    [-0.1604, +0.0412, +0.2080, -0.0699, -0.1747, +0.0341, +0.1344, +0.0936, -0.1093, -0.2357, -0.2189, +0.2572, -0.0308, +0.0698, +0.1546, +0.1692, -0.1800, +0.9905, -0.0010, +0.2535, -0.2254],   # pinky_mcp
    [-0.2981, +0.0688, +0.2557, -0.1023, -0.1655, -0.1182, +0.1231, +0.1529, -0.1399, -0.2176, -0.2150, +0.1056, +0.0820, +0.2336, +0.2597, +0.1611, -0.0549, +0.5821, +0.2774, +0.0863, -0.0767],   # pinky_pip
    [-0.3548, +0.1181, +0.2385, -0.1003, -0.1638, -0.1176, +0.0908, +0.1164, -0.0567, -0.2417, -0.1140, -0.1186, +0.1416, +0.1163, +0.3305, +0.1208, +0.2343, +0.5365, +0.1692, -0.0022, +0.0566],   # pinky_dip
    [-0.3715, +0.2155, +0.1982, -0.0666, -0.1720, -0.2277, -0.0333, +0.1638, +0.0041, -0.1718, -0.0271, -0.3919, +0.3992, +0.0104, +0.3702, -0.1214, +0.5272, +0.4733, +0.1581, -0.3333, +0.3966],   # pinky_tip
])
#: along-finger offsets o_k (units of the hand's longer side)
_HAND_O = np.array([
    -0.0497,   # wrist
    -0.1036,   # thumb_cmc
    -0.1101,   # thumb_mcp
    -0.0869,   # thumb_ip
    -0.0181,   # thumb_tip
    -0.0764,   # index_mcp
    -0.0453,   # index_pip
    -0.0050,   # index_dip
    +0.0078,   # index_tip
    -0.0416,   # middle_mcp
    +0.0142,   # middle_pip
    +0.0582,   # middle_dip
    +0.0964,   # middle_tip
    -0.0248,   # ring_mcp
    +0.0261,   # ring_pip
    +0.0669,   # ring_dip
    +0.1157,   # ring_tip
    +0.0430,   # pinky_mcp
    +0.0825,   # pinky_pip
    +0.1269,   # pinky_dip
    +0.1427,   # pinky_tip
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
