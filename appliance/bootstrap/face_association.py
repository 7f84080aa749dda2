"""Face association: gives the face detections of one view to tracked people.

The face half of the paper's bootstrapping ("the method for face is similar"). A face
detector reports boxes with 68 landmarks (iBUG order, :mod:`appliance.skeletons.face68`) and
no identity. Every (person, face) pair whose box lies mostly inside the person's face RoI
(:func:`appliance.bootstrap.rois.face_rois_for_view`) is a candidate, scored by the
cross-scale consistency between the body's face keypoints ``S^b`` (BODY25 nose, right eye,
left eye; :mod:`appliance.bootstrap.body_points`) and the same points of the landmarks
(nose tip 30, centres of 36-41 and 42-47), with ``diag`` the box diagonal:

    ``xi_face = mean over the body points known of max(0, 1 - 2 |S^b - S^f| / diag)``

(0 when the body shows none of them). Candidates are taken in decreasing ``xi_face``; one is
kept when neither its person nor its face is taken yet, ``xi_face > 0`` (a body that shows no
face keypoint near the face, e.g. seen from behind, takes none) and ``xi_face >= min_score``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.bootstrap.rois import FaceRoi

#: BODY25 nose, right eye, left eye ...
BODY_FACE_JOINTS = (0, 15, 16)
#: ... and the face landmarks that show the same points (index lists, averaged).
FACE_POINTS = ((30,), tuple(range(36, 42)), tuple(range(42, 48)))
#: A face box belongs to a RoI when at least this fraction of its area is inside the RoI.
MIN_BOX_IN_ROI = 0.5


@dataclass
class FaceCandidates:
    """(person, face) candidates of one view, N rows (pixels).

    Attributes:
        person: (N,) person (track) id; face: (N,) index of the face detection in the view.
        boxes: (N, 4) x0, y0, x1, y1 px; landmarks: (N, 68, 3) x, y px, score.
        body_points: (N, 3, 2) px, the person's BODY25 nose, right eye, left eye (NaN: unknown).
    """

    person: np.ndarray
    face: np.ndarray
    boxes: np.ndarray
    landmarks: np.ndarray
    body_points: np.ndarray

    def __len__(self) -> int:
        return len(self.person)


def face_points(landmarks: np.ndarray) -> np.ndarray:
    """(N, 3, 2) px: nose tip, right-eye centre, left-eye centre of (N, 68, >=2) landmarks."""
    lm = np.asarray(landmarks, float)[..., :2]
    return np.stack([lm[:, list(idx)].mean(axis=1) for idx in FACE_POINTS], axis=1)


def face_candidates(rois: list[FaceRoi], boxes: np.ndarray, landmarks: np.ndarray,
                    body_points: dict[tuple[int, int], np.ndarray]) -> FaceCandidates:
    """Pair every RoI with every face box mostly inside it.

    Args:
        rois: the view's face RoIs; boxes: (F, 4) px; landmarks: (F, 68, 3).
        body_points: (person id, BODY25 joint) -> (2,) px (``body_points_2d`` of
            :data:`BODY_FACE_JOINTS`).
    """
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    landmarks = np.asarray(landmarks, float).reshape(-1, 68, 3)
    rows = [(roi.person, f) for roi in rois for f in range(len(boxes)) if roi.fraction_inside(boxes[f]) >= MIN_BOX_IN_ROI]
    person = np.array([p for p, _ in rows], np.int64)
    face = np.array([f for _, f in rows], np.int64)
    nan = np.full(2, np.nan)
    bp = np.array([[body_points.get((p, j), nan) for j in BODY_FACE_JOINTS] for p, _ in rows]).reshape(-1, 3, 2)
    return FaceCandidates(person, face, boxes[face], landmarks[face], bp)


def cross_scale_face(body_points: np.ndarray, landmarks: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """xi_face (N,) (see the module docstring)."""
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    if not len(boxes):
        return np.zeros(0)
    diag = np.sqrt((np.maximum(boxes[:, 2:] - boxes[:, :2], 1e-6) ** 2).sum(axis=1))
    d = np.linalg.norm(np.asarray(body_points, float) - face_points(landmarks), axis=-1)   # (N, 3)
    s = np.maximum(0.0, 1.0 - 2.0 * d / diag[:, None])
    known = np.isfinite(s)
    return np.where(known.any(axis=1), np.nansum(s, axis=1) / np.maximum(known.sum(axis=1), 1), 0.0)


@dataclass
class FaceMatches:
    """Result of :func:`associate_faces`: ``keep`` (N,) bool and ``xi`` (N,) per candidate."""

    keep: np.ndarray
    xi: np.ndarray
    person: np.ndarray
    face: np.ndarray

    def chosen(self) -> dict[int, int]:
        """person id -> index of its face detection in the view."""
        return {int(self.person[i]): int(self.face[i]) for i in np.nonzero(self.keep)[0]}


def associate_faces(c: FaceCandidates, min_score: float = 0.0) -> FaceMatches:
    """Greedy one-to-one assignment of faces to people by decreasing ``xi_face``."""
    xi = cross_scale_face(c.body_points, c.landmarks, c.boxes)
    keep = np.zeros(len(c), np.bool_)
    people, faces = set(), set()
    for i in np.argsort(-xi, kind="stable"):
        if xi[i] <= 0.0 or xi[i] < min_score:
            break
        p, f = int(c.person[i]), int(c.face[i])
        if p in people or f in faces:
            continue
        keep[i] = True
        people.add(p)
        faces.add(f)
    return FaceMatches(keep, xi, c.person, c.face)
