"""Hand association: double-check NMS over the hand boxes found in skeleton RoIs (one view).

Paper section "Hand Association". Every coarse RoI (:mod:`appliance.bootstrap.rois`) of person
``p``, side ``s`` was answered by the hand detector with tight boxes (``RoI_beta``): possibly
several per RoI when hands are close, and the same box in two overlapping RoIs. Each
(RoI, box) pair is a *candidate* carrying

- the box (x0, y0, x1, y1 px) with its ``w``, ``h``;
- the keypoint detector's 21 keypoints ``S_dect`` (px; chirality-blind, heatmap based);
- the pose regression's 21 joints ``S_regr`` (px), regressed for the RoI's chirality: right
  for a hand of that chirality, mirrored and inconsistent for the other one;
- the person's 2D wrist from the body detections ``S_wrt`` (px): the body wrist detection
  assigned to ``p`` in this view, else the projection of its 3D wrist.

Two consistency scores, both in [0, 1], with ``diag = sqrt(w^2 + h^2)``:

- cross-modality ``zeta = mean_j max(0, 1 - 2 |S_regr_j - S_dect_j| / diag)`` (Eqn. 2);
- cross-scale ``xi = max(0, 1 - 2 |S_wrt - S_dect_wrist| / diag)`` (Eqn. 3).

Double-check NMS: candidates are taken in decreasing ``zeta + xi``; one is kept when its RoI
(person, side) has no box yet and its box overlaps no kept box by more than
``iou_threshold`` (the paper's 0.5), and ``zeta + xi >= min_score``. So each hand box goes to
at most one RoI, each RoI keeps at most one box, and a RoI whose only boxes are someone
else's hand (or its own person's other hand) is left empty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: OpenPose hand keypoint index of the wrist.
HAND_WRIST = 0
#: The paper's NMS threshold (IoU).
DEFAULT_IOU_THRESHOLD = 0.5


@dataclass
class HandCandidates:
    """The (RoI, box) candidates of one view, N rows (pixels).

    Attributes:
        person: (N,) int person (track) id of the RoI; side: (N,) int 0 left / 1 right.
        boxes: (N, 4) x0, y0, x1, y1 px; scores: (N,) detector confidence.
        keypoints: (N, 21, 3) x, y px, score from the keypoint detector.
        joints2d: (N, 21, 2) px from the pose regression run for ``side`` (NaN: no regression).
        body_wrist: (N, 2) px, the person's 2D wrist of ``side`` from the body (NaN: unknown).
    """

    person: np.ndarray
    side: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    keypoints: np.ndarray
    joints2d: np.ndarray
    body_wrist: np.ndarray

    def __len__(self) -> int:
        return len(self.person)

    @classmethod
    def empty(cls) -> "HandCandidates":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0),
                   np.zeros((0, 21, 3)), np.zeros((0, 21, 2)), np.zeros((0, 2)))

    def validate(self, where: str = "hand candidates") -> None:
        """Raise ValueError naming the field with a wrong shape or non-finite box."""
        n = len(self.person)
        shapes = {"side": (n,), "boxes": (n, 4), "scores": (n,), "keypoints": (n, 21, 3), "joints2d": (n, 21, 2),
                  "body_wrist": (n, 2)}
        for name, shape in shapes.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"{where}: {name} has shape {got}, expected {shape}")
        if not np.isfinite(self.boxes).all():
            raise ValueError(f"{where}: non-finite box coordinates")


def _diag(boxes: np.ndarray) -> np.ndarray:
    wh = np.maximum(boxes[:, 2:] - boxes[:, :2], 1e-6)
    return np.sqrt((wh ** 2).sum(axis=1))


def cross_modality(joints2d: np.ndarray, keypoints_xy: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """zeta (N,): agreement of the pose regression with the keypoint detector (0 without regression)."""
    d = np.linalg.norm(np.asarray(joints2d, float) - np.asarray(keypoints_xy, float)[..., :2], axis=-1)  # (N, 21)
    s = np.maximum(0.0, 1.0 - 2.0 * d / _diag(np.asarray(boxes, float))[:, None])
    return np.nan_to_num(s, nan=0.0).mean(axis=1)


def cross_scale(body_wrist: np.ndarray, hand_wrist: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """xi (N,): agreement of the body's 2D wrist with the hand detector's wrist (0 when unknown)."""
    d = np.linalg.norm(np.asarray(body_wrist, float) - np.asarray(hand_wrist, float)[:, :2], axis=-1)
    return np.nan_to_num(np.maximum(0.0, 1.0 - 2.0 * d / _diag(np.asarray(boxes, float))), nan=0.0)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) intersection over union of boxes (x0, y0, x1, y1)."""
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0.0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0.0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


@dataclass
class HandMatches:
    """Result of :func:`double_check_nms` for one view.

    Attributes:
        keep: (N,) bool, the candidate is its RoI's hand box.
        zeta, xi: (N,) the two consistency scores of every candidate.
        person, side: (N,) the candidates' RoIs (as in :class:`HandCandidates`).
    """

    keep: np.ndarray
    zeta: np.ndarray
    xi: np.ndarray
    person: np.ndarray
    side: np.ndarray

    @property
    def score(self) -> np.ndarray:
        return self.zeta + self.xi

    def chosen(self) -> dict[tuple[int, int], int]:
        """(person, side) -> index of the kept candidate."""
        return {(int(self.person[i]), int(self.side[i])): int(i) for i in np.nonzero(self.keep)[0]}


def double_check_nms(c: HandCandidates, iou_threshold: float = DEFAULT_IOU_THRESHOLD, min_score: float = 0.0,
                     use_zeta: bool = True, use_xi: bool = True) -> HandMatches:
    """Pick at most one box per RoI and one RoI per box (see the module docstring).

    ``use_zeta`` / ``use_xi`` switch one score off (ablations); with both off the detector
    score orders the candidates (the plain-NMS baseline).
    """
    n = len(c)
    if n == 0:
        z = np.zeros(0)
        return HandMatches(np.zeros(0, np.bool_), z, z.copy(), np.zeros(0, np.int64), np.zeros(0, np.int64))
    zeta = cross_modality(c.joints2d, c.keypoints[..., :2], c.boxes)
    xi = cross_scale(c.body_wrist, c.keypoints[:, HAND_WRIST, :2], c.boxes)
    if use_zeta or use_xi:
        order_score = (zeta if use_zeta else 0.0) + (xi if use_xi else 0.0)
    else:
        order_score = np.asarray(c.scores, float)
    order = np.lexsort((-np.asarray(c.scores, float), -order_score))  # ties: detector score
    iou = box_iou(c.boxes, c.boxes)
    keep = np.zeros(n, np.bool_)
    taken: set[tuple[int, int]] = set()
    kept: list[int] = []
    for i in order:
        if (use_zeta or use_xi) and order_score[i] < min_score:
            break
        slot = (int(c.person[i]), int(c.side[i]))
        if slot in taken or any(iou[i, k] > iou_threshold for k in kept):
            continue
        keep[i] = True
        taken.add(slot)
        kept.append(int(i))
    return HandMatches(keep, zeta, xi, np.asarray(c.person), np.asarray(c.side))


def body_wrists_2d(camera, person_ids, joints3d: np.ndarray, wrist_candidates, wrist_owner
                   ) -> dict[tuple[int, int], np.ndarray]:
    """The 2D body wrist ``S_wrt`` (px) of every (person id, side 0 left / 1 right) in one view:
    :func:`appliance.bootstrap.body_points.body_points_2d` of the two wrists.

    ``wrist_candidates`` / ``wrist_owner``: per side, the view's BODY25 wrist detections
    (n, 3) and the person id the association gave each (n,).
    """
    from appliance.bootstrap.body_points import body_points_2d
    from appliance.bootstrap.rois import wrist_index

    wrists = (wrist_index(0), wrist_index(1))
    pts = body_points_2d(camera, person_ids, joints3d, wrists, wrist_candidates, wrist_owner)
    return {(pid, wrists.index(j)): uv for (pid, j), uv in pts.items()}


def best_views(matches: list[HandMatches]) -> dict[tuple[int, int], tuple[int, int]]:
    """(person, side) -> (view, candidate index) of its kept box with the highest zeta + xi
    over the views (the paper's choice of the pose regression that initializes the hand)."""
    best: dict[tuple[int, int], tuple[int, int]] = {}
    score: dict[tuple[int, int], float] = {}
    for v, m in enumerate(matches):
        for slot, i in m.chosen().items():
            if slot not in best or m.score[i] > score[slot]:
                best[slot], score[slot] = (v, i), float(m.score[i])
    return best
