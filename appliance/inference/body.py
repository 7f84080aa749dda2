"""Body role: BlazePose person detection and landmarks, BODY25 candidates with crop grouping.

Top-down: every person crop (from the projections of the tracked skeletons, else from the
person detector) goes through the landmark network (``pose_landmark_full``, 256x256), whose
33 points (refined with its 64x64 heatmaps, as MediaPipe does) become BODY25 joints by
:data:`BLAZEPOSE_TO_BODY25`. Each crop gives at most one candidate per BODY25 joint.

Parsing evidence in place of PAF scores: a top-down crop already says which joints belong
together, so the "PAF" score of limb (a, b) between candidate i of joint a and candidate j of
joint b is ``sqrt(score_i * score_j)`` when both come from the same crop and 0 otherwise.
The 4D association reads these matrices exactly as it reads OpenPose PAF scores: limbs
inside one crop are strong, limbs across crops do not exist.

Pixels are OpenCV pixels of the full camera image throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.inference.crops import Crop
from appliance.inference.regressor import PointRegressor
from appliance.skeletons import body25

#: BlazePose point names (33), MediaPipe order.
BLAZEPOSE_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)
#: BODY25 joint -> BlazePose points averaged (left/right = the person's own, as in both layouts).
#: BlazePose has no neck, mid hip or small toes: neck = mean of the shoulders, mid hip = mean of
#: the hips, small toe = the foot index point (BlazePose's only toe point) as the big toe.
BLAZEPOSE_TO_BODY25: tuple[tuple[int, ...], ...] = (
    (0,),        # nose
    (11, 12),    # neck
    (12,), (14,), (16,),   # r_shoulder, r_elbow, r_wrist
    (11,), (13,), (15,),   # l_shoulder, l_elbow, l_wrist
    (23, 24),    # mid_hip
    (24,), (26,), (28,),   # r_hip, r_knee, r_ankle
    (23,), (25,), (27,),   # l_hip, l_knee, l_ankle
    (5,), (2,), (8,), (7,),   # r_eye, l_eye, r_ear, l_ear
    (31,), (31,), (29,),   # l_bigtoe, l_smalltoe, l_heel
    (32,), (32,), (30,),   # r_bigtoe, r_smalltoe, r_heel
)

#: Source BlazePose points of each BODY25 joint for its regressor (the mapped point(s) of
#: :data:`BLAZEPOSE_TO_BODY25` first, then skeleton neighbours), see
#: :mod:`appliance.inference.regressor`.
BODY25_SOURCES: tuple[tuple[int, ...], ...] = (
    (0, 2, 5, 9, 10), (11, 12, 0, 9, 10), (12, 11, 14, 24), (14, 12, 16), (16, 14, 18, 20, 22),
    (11, 12, 13, 23), (13, 11, 15), (15, 13, 17, 19, 21), (23, 24, 11, 12, 25, 26), (24, 23, 26, 12),
    (26, 24, 28), (28, 26, 30, 32), (23, 24, 25, 11), (25, 23, 27), (27, 25, 29, 31), (5, 4, 6, 0),
    (2, 1, 3, 0), (8, 5, 0, 12), (7, 2, 0, 11), (31, 29, 27), (31, 29, 27), (29, 27, 31), (32, 30, 28),
    (32, 30, 28), (30, 28, 32),
)


def _mapping_weights() -> tuple[tuple[float, ...], ...]:
    out = []
    for src, mapped in zip(BODY25_SOURCES, BLAZEPOSE_TO_BODY25):
        out.append(tuple(1.0 / len(mapped) if s in mapped else 0.0 for s in src))
    return tuple(out)


#: The plain mapping table as a regressor (no offsets).
BODY25_MAPPING = PointRegressor(BODY25_SOURCES, _mapping_weights(), np.zeros((25, 2)))
#: The default BODY25 regressor: weights and offsets (fraction of the crop side, crop axes)
#: fitted on the rendered studio, scene seeds 1-4, frames 0-39 (`appliance eval inference --data
#: DIR1 DIR2 DIR3 DIR4 --frames 40 --fit-mapping`, 41 000 joints): evaluation runs use seeds 0
#: and 5, so it is not fitted to what it is scored on (the table before, fitted on seed 1 frames
#: 0-19 only: 82.2 / 77.6 % within 10 px on seeds 0 / 5, this one 82.9 / 78.4 %). Weights are
#: stored to 4 decimals and each row's first is made 1 - the others (:meth:`PointRegressor.exact`).
BODY25_REGRESSOR = PointRegressor(
    BODY25_SOURCES,
    (
        (+1.0361, -0.0096, -0.0095, -0.0085, -0.0085,),   # nose
        (+0.5048, +0.5140, -0.0078, -0.0058, -0.0052,),   # neck
        (+0.9276, -0.0116, +0.0581, +0.0259,),   # r_shoulder
        (+1.0495, -0.0585, +0.0089,),   # r_elbow
        (+1.0400, +0.0080, +0.0028, -0.0197, -0.0311,),   # r_wrist
        (+0.9548, +0.0005, +0.0372, +0.0074,),   # l_shoulder
        (+1.0656, -0.0565, -0.0091,),   # l_elbow
        (+1.0198, -0.0003, +0.0079, -0.0080, -0.0193,),   # l_wrist
        (+0.4344, +0.4876, +0.0462, +0.0253, +0.0044, +0.0020,),   # mid_hip
        (+0.9673, -0.0611, +0.0465, +0.0474,),   # r_hip
        (+1.0349, -0.0083, -0.0266,),   # r_knee
        (+1.0160, -0.0225, +0.0168, -0.0103,),   # r_ankle
        (+0.9840, -0.0514, +0.0028, +0.0647,),   # l_hip
        (+1.0207, -0.0034, -0.0172,),   # l_knee
        (+1.0196, -0.0231, +0.0209, -0.0174,),   # l_ankle
        (+0.9884, -0.0003, -0.0003, +0.0122,),   # r_eye
        (+0.9985, -0.0040, +0.0038, +0.0017,),   # l_eye
        (+0.9975, -0.0474, -0.0820, +0.1319,),   # r_ear
        (+1.0281, -0.0638, -0.1022, +0.1380,),   # l_ear
        (+1.1227, -0.0695, -0.0532,),   # l_bigtoe
        (+0.9648, +0.0392, -0.0039,),   # l_smalltoe
        (+1.0141, -0.0002, -0.0139,),   # l_heel
        (+1.1114, -0.0643, -0.0471,),   # r_bigtoe
        (+0.9270, +0.0498, +0.0232,),   # r_smalltoe
        (+1.0154, +0.0034, -0.0189,),   # r_heel
    ),
    np.array([
        (-0.0024, -0.0019),   # nose
        (-0.0017, -0.0179),   # neck
        (-0.0012, -0.0057),   # r_shoulder
        (-0.0021, -0.0055),   # r_elbow
        (-0.0016, -0.0005),   # r_wrist
        (-0.0017, +0.0033),   # l_shoulder
        (-0.0010, -0.0021),   # l_elbow
        (-0.0035, -0.0023),   # l_wrist
        (-0.0005, +0.0083),   # mid_hip
        (-0.0028, -0.0019),   # r_hip
        (-0.0033, -0.0026),   # r_knee
        (-0.0013, +0.0034),   # r_ankle
        (-0.0009, +0.0112),   # l_hip
        (-0.0005, -0.0026),   # l_knee
        (-0.0013, +0.0050),   # l_ankle
        (-0.0015, -0.0034),   # r_eye
        (-0.0032, -0.0029),   # l_eye
        (-0.0017, -0.0148),   # r_ear
        (-0.0035, -0.0148),   # l_ear
        (+0.0031, -0.0010),   # l_bigtoe
        (+0.0038, +0.0013),   # l_smalltoe
        (+0.0000, -0.0001),   # l_heel
        (-0.0044, +0.0003),   # r_bigtoe
        (-0.0043, +0.0040),   # r_smalltoe
        (-0.0010, -0.0020),   # r_heel
    ]),
).exact()

# -- person detector (pose_detection, 224x224) -------------------------------------------------
DET_SIZE = 224


def ssd_anchors(size: int, strides: tuple[int, ...], per_cell: tuple[int, ...]) -> np.ndarray:
    """(A, 2) anchor centres (fractions of the input) of MediaPipe's fixed-size SSD anchors."""
    out = []
    for stride, n in zip(strides, per_cell):
        fm = int(np.ceil(size / stride))
        ys, xs = np.meshgrid((np.arange(fm) + 0.5) / fm, (np.arange(fm) + 0.5) / fm, indexing="ij")
        c = np.stack([xs.ravel(), ys.ravel()], axis=1)
        out.append(np.repeat(c, n, axis=0))
    return np.concatenate(out)


#: pose_detection: strides 8, 16, 32 with 2, 2, 6 anchors per cell (2254 anchors).
POSE_ANCHORS = ssd_anchors(DET_SIZE, (8, 16, 32), (2, 2, 6))


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -80, 80)))


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> list[int]:
    """Indices kept by greedy non-maximum suppression of (N, 4) x0, y0, x1, y1 boxes."""
    order = list(np.argsort(-scores))
    keep = []
    while order:
        i = order.pop(0)
        keep.append(i)
        rest = []
        for j in order:
            lo = np.maximum(boxes[i, :2], boxes[j, :2])
            hi = np.minimum(boxes[i, 2:], boxes[j, 2:])
            inter = np.prod(np.clip(hi - lo, 0, None))
            union = np.prod(boxes[i, 2:] - boxes[i, :2]) + np.prod(boxes[j, 2:] - boxes[j, :2]) - inter
            if inter / max(union, 1e-9) <= iou:
                rest.append(j)
        order = rest
    return keep


@dataclass
class PersonDetection:
    """A person found by the detector: box (4,) px, score, hip centre (2,) px, full-body
    circle point (2,) px (MediaPipe's keypoints 0 and 1)."""

    box: np.ndarray
    score: float
    hip: np.ndarray
    circle: np.ndarray


def decode_person_detections(raw_boxes: np.ndarray, raw_scores: np.ndarray, frame_crop: Crop,
                             min_score: float = 0.5, iou: float = 0.3) -> list[PersonDetection]:
    """Person detections (image px) of one detector input made from ``frame_crop``."""
    s = _sigmoid(raw_scores.reshape(-1))
    idx = np.flatnonzero(s >= min_score)
    if not len(idx):
        return []
    r = raw_boxes.reshape(-1, 12)[idx] / DET_SIZE
    a = POSE_ANCHORS[idx]
    cx, cy = r[:, 0] + a[:, 0], r[:, 1] + a[:, 1]
    w, h = r[:, 2], r[:, 3]
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1) * DET_SIZE
    kps = (r[:, 4:12].reshape(-1, 4, 2) + a[:, None, :]) * DET_SIZE
    keep = nms(boxes, s[idx], iou)
    out = []
    for k in keep:
        corners = frame_crop.to_image(boxes[k].reshape(2, 2), DET_SIZE)
        kp = frame_crop.to_image(kps[k], DET_SIZE)
        out.append(PersonDetection(corners.reshape(4), float(s[idx][k]), kp[0], kp[1]))
    return out


def crop_from_detection(d: PersonDetection, scale: float = 1.25) -> Crop:
    """MediaPipe's landmark crop of a detection: centred on the hips, side 2 |circle - hip| x scale (upright)."""
    return Crop(center=d.hip.copy(), size=float(2.0 * np.linalg.norm(d.circle - d.hip) * scale))


def crop_from_points(points: np.ndarray, scale: float = 1.0) -> Crop | None:
    """Landmark crop around projected BODY25 joints (N, 2) px (NaN = missing): centred on the mid
    hip (else the points' box centre), side 2 x (largest distance of a joint from it) x ``scale``
    plus a head margin."""
    p = np.asarray(points, float)
    ok = np.isfinite(p).all(axis=1)
    if ok.sum() < 4:
        return None
    c = p[8] if ok[8] else 0.5 * (p[ok].min(axis=0) + p[ok].max(axis=0))
    r = np.linalg.norm(p[ok] - c, axis=1).max()
    return Crop(center=c.copy(), size=float(2.0 * r * 1.15 * scale))


# -- landmarks (pose_landmark_full, 256x256) --------------------------------------------------
LM_SIZE = 256
HM_SIZE = 64


def refine_with_heatmaps(xy: np.ndarray, heatmaps: np.ndarray, kernel: int = 7, min_conf: float = 0.5) -> np.ndarray:
    """MediaPipe's heatmap refinement: (B, 39, 2) crop px -> refined, from (B, 39, 64, 64) logits.

    Each point moves to the sigmoid-weighted mean position of a ``kernel`` x ``kernel`` window
    of its heatmap around it, when the window's peak confidence reaches ``min_conf``."""
    B, J = xy.shape[:2]
    half = kernel // 2
    scale = LM_SIZE / HM_SIZE
    c = np.trunc(xy / scale).astype(np.int64)                 # (B, J, 2) heatmap cell of each point
    d = np.arange(-half, half + 1)
    xs = c[..., 0, None] + d                                   # (B, J, k) window columns
    ys = c[..., 1, None] + d
    okx, oky = (xs >= 0) & (xs < HM_SIZE), (ys >= 0) & (ys < HM_SIZE)
    hm = np.asarray(heatmaps).reshape(B, J, HM_SIZE, HM_SIZE)
    bi, ji = np.arange(B)[:, None, None, None], np.arange(J)[None, :, None, None]
    win = hm[bi, ji, np.clip(ys, 0, HM_SIZE - 1)[..., :, None], np.clip(xs, 0, HM_SIZE - 1)[..., None, :]]
    conf = _sigmoid(win.astype(np.float64)) * (oky[..., :, None] & okx[..., None, :])   # (B, J, k, k)
    tot = conf.sum(axis=(2, 3))
    peak = conf.max(axis=(2, 3))
    ok = (peak >= min_conf) & (tot > 0) & okx.any(axis=2) & oky.any(axis=2)
    safe = np.where(tot > 0, tot, 1.0)
    mx = (conf.sum(axis=2) * xs).sum(axis=2) / safe
    my = (conf.sum(axis=3) * ys).sum(axis=2) / safe
    out = xy.copy()
    out[..., 0] = np.where(ok, mx * scale, xy[..., 0])
    out[..., 1] = np.where(ok, my * scale, xy[..., 1])
    return out


@dataclass
class BodyLandmarks:
    """Landmarks of one crop: points (33, 2) image px, visibility (33,) in [0, 1], flag
    (pose presence in [0, 1]), the crop, and the BODY25 joints (25, 3): x, y px, score."""

    points: np.ndarray
    visibility: np.ndarray
    flag: float
    crop: Crop
    body25: np.ndarray


def crop_axes(crop: Crop) -> np.ndarray:
    """(2, 2) rotation image axes -> crop axes of ``crop``."""
    c, s = np.cos(crop.angle), np.sin(crop.angle)
    return np.array([[c, -s], [s, c]])


def decode_landmarks(outputs: dict[str, np.ndarray], crops: list[Crop], refine: bool = True,
                     regressor: PointRegressor | None = None) -> list[BodyLandmarks]:
    """BodyLandmarks of a batch of pose_landmark_full outputs (outputs in the model's order);
    BODY25 joints from ``regressor`` (default :data:`BODY25_REGRESSOR`)."""
    regressor = BODY25_REGRESSOR if regressor is None else regressor
    lm = outputs["Identity"].reshape(len(crops), 39, 5)
    flag = outputs["Identity_1"].reshape(-1)
    xy = lm[:, :, :2].astype(np.float64)
    if refine:
        xy = refine_with_heatmaps(xy, outputs["Identity_3"])
    res = []
    for k, crop in enumerate(crops):
        pts = crop.to_image(xy[k, :33], LM_SIZE)
        vis = _sigmoid(lm[k, :33, 3])
        j = np.zeros((25, 3))
        j[:, :2] = regressor.apply(pts, crop_axes(crop), crop.size)
        for b, src in enumerate(BLAZEPOSE_TO_BODY25):
            j[b, 2] = vis[list(src)].min()
        res.append(BodyLandmarks(pts, vis, float(flag[k]), crop, j))
    return res


def body_view(landmarks: list[BodyLandmarks], min_flag: float = 0.5, min_joint_score: float = 0.05):
    """BODY25 candidates and crop-grouping PAF matrices of one view.

    Returns (joints, pafs): joints a list of 25 (N_j, 3) arrays (x, y px, score), pafs a list
    of 26 (N_a, N_b) arrays in :data:`appliance.skeletons.body25.PAF_PAIRS` order (see the
    module docstring)."""
    kept = [b for b in landmarks if b.flag >= min_flag]
    joints, owner = [], []
    for j in range(25):
        rows = [(b.body25[j], k) for k, b in enumerate(kept) if b.body25[j, 2] >= min_joint_score]
        joints.append(np.array([r[0] for r in rows], np.float64).reshape(-1, 3))
        owner.append(np.array([r[1] for r in rows], np.int64))
    pafs = []
    for a, b in body25.PAF_PAIRS:
        if not len(joints[a]) or not len(joints[b]):
            pafs.append(np.zeros((len(joints[a]), len(joints[b]))))
            continue
        same = owner[a][:, None] == owner[b][None, :]
        pafs.append(np.where(same, np.sqrt(np.outer(joints[a][:, 2], joints[b][:, 2])), 0.0))
    return joints, pafs
