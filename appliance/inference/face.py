"""Face role: 68 landmarks from MediaPipe's face mesh (``face_landmark``, 192x192).

The crop comes from the BlazePose face points of the person's body crop in the same frame
(:func:`crop_from_pose`: eyes, ears, mouth; rotated so the eyes are level), or from the
previous landmarks of the same face (:func:`crop_from_landmarks`). The mesh's 468 points
become the iBUG 68 landmarks of :mod:`appliance.skeletons.face68` by :data:`MESH_TO_68`
(one mesh vertex per landmark; jaw 0-16 runs from the person's right ear level over the
chin, as in iBUG). The face-mesh presence flag is unreliable on the studio renders (see
../shared/notes/mediapipe-onnx.md), so a face's score is the mean visibility of the
BlazePose face points of its body crop, times the flag's sigmoid clipped below at 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.inference.crops import Crop, angle_up

LM_SIZE = 192

#: iBUG 68 landmark -> MediaPipe face mesh vertex (468-point canonical mesh).
MESH_TO_68: tuple[int, ...] = (
    # jaw 0-16: person's right (image left in a frontal view) over the chin to the left
    127, 234, 93, 132, 58, 172, 136, 149, 152, 378, 365, 397, 288, 361, 323, 454, 356,
    # right brow 17-21 (outer -> inner), left brow 22-26 (inner -> outer)
    70, 63, 105, 66, 107, 336, 296, 334, 293, 300,
    # nose bridge 27-30, nostrils 31-35 (right -> left)
    168, 197, 5, 4, 75, 97, 2, 326, 305,
    # right eye 36-41: outer corner, upper lid x2, inner corner, lower lid x2
    33, 160, 158, 133, 153, 144,
    # left eye 42-47: inner corner, upper lid x2, outer corner, lower lid x2
    362, 385, 387, 263, 373, 380,
    # outer lip 48-59 from the right mouth corner, over the upper lip
    61, 39, 37, 0, 267, 269, 291, 405, 314, 17, 84, 181,
    # inner lip 60-67
    78, 82, 13, 312, 308, 317, 14, 87,
)
assert len(MESH_TO_68) == 68

#: BlazePose points of the face: nose, eyes (inner, centre, outer) x2, ears, mouth corners.
POSE_FACE_POINTS = tuple(range(11))


def crop_from_pose(points: np.ndarray, scale: float = 2.0) -> Crop:
    """Face crop from BlazePose points 0-10 (px): centred between the eye centre and the
    mouth, rotated so the eyes are level, side ``scale`` x the larger of the ear-to-ear
    distance and twice the eye-to-mouth distance."""
    p = np.asarray(points, float)
    eye_r, eye_l = p[5], p[2]
    eyes = 0.5 * (eye_r + eye_l)
    mouth = 0.5 * (p[9] + p[10])
    center = 0.5 * (eyes + mouth)
    width = max(float(np.linalg.norm(p[7] - p[8])), 2.0 * float(np.linalg.norm(mouth - eyes)), 4.0)
    # "up" of the face: perpendicular to the eye line (image left eye -> right eye), towards the brows
    across = eye_l - eye_r
    up = np.array([across[1], -across[0]]) if np.linalg.norm(across) > 1e-6 else np.array([0.0, -1.0])
    if np.dot(up, eyes - mouth) < 0:
        up = -up
    return Crop(center=center, size=scale * width, angle=angle_up(up))


def crop_from_landmarks(lm68: np.ndarray, scale: float = 1.5) -> Crop:
    """Tracking crop from the previous 68 landmarks (px): their box centre, side ``scale``
    x its longer side, rotated so the eye corners (36, 45) are level."""
    p = np.asarray(lm68, float)[:, :2]
    across = p[45] - p[36]
    up = np.array([across[1], -across[0]])
    a = angle_up(up) if np.linalg.norm(up) > 1e-6 else 0.0
    c, s = np.cos(a), np.sin(a)
    R = np.array([[c, -s], [s, c]])
    r = p @ R.T
    lo, hi = r.min(axis=0), r.max(axis=0)
    return Crop(center=0.5 * (lo + hi) @ R, size=max(float(max(hi - lo)) * scale, 8.0), angle=a)


@dataclass
class FaceResult:
    """One face crop's outputs: landmarks (68, 3) x, y px, score; box (4,) px; flag in [0, 1]."""

    landmarks: np.ndarray
    box: np.ndarray
    flag: float
    crop: Crop


def decode_faces(outputs: dict[str, np.ndarray], crops: list[Crop], scores: list[float]) -> list[FaceResult]:
    """FaceResults of a batch of face_landmark outputs; ``scores`` per crop (see module docstring)."""
    mesh = outputs["conv2d_21"].reshape(len(crops), 468, 3)
    flag = 1.0 / (1.0 + np.exp(-outputs["conv2d_31"].reshape(-1)))
    res = []
    for k, crop in enumerate(crops):
        xy = crop.to_image(mesh[k, list(MESH_TO_68), :2], LM_SIZE)
        score = float(scores[k]) * max(float(flag[k]), 0.5)
        lm = np.concatenate([xy, np.full((68, 1), score)], axis=1)
        res.append(FaceResult(lm, np.concatenate([xy.min(axis=0), xy.max(axis=0)]), float(flag[k]), crop))
    return res
