"""Hand bootstrapping: RoIs from 3D skeletons and the double-check NMS (appliance.bootstrap)."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.bootstrap.hand_association import (
    HandCandidates, box_iou, cross_modality, cross_scale, double_check_nms,
)
from appliance.bootstrap.rois import ROI_FOREARM_EXTENSION, hand_rois_for_view, roi_from_arm
from appliance.geometry import Camera


def _camera():
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    return Camera(name="0", K=K, R=np.eye(3), t=np.zeros(3), width=640, height=480)


def test_roi_is_the_projected_sphere_beyond_the_wrist():
    cam = _camera()
    elbow, wrist = np.array([0.0, 0.0, 2.0]), np.array([0.2, 0.0, 2.0])
    center, radius = roi_from_arm(cam, elbow, wrist, 0.15)
    hand = wrist + ROI_FOREARM_EXTENSION * (wrist - elbow)          # (0.26, 0, 2)
    np.testing.assert_allclose(center, [320 + 800 * hand[0] / 2.0, 240])
    assert radius == pytest.approx(800 * 0.15 / 2.0)
    assert roi_from_arm(cam, -elbow, -wrist) is None                 # behind the camera
    j = np.full((2, 25, 3), np.nan)
    j[0, 3], j[0, 4] = elbow, wrist                                  # right arm of person 7
    j[1, 6], j[1, 7] = elbow + [0, 0, 2], wrist + [0, 0, 2]          # left arm of person 9, farther
    rois = hand_rois_for_view(cam, j, [7, 9], 0.15)
    assert [(r.person, r.side) for r in rois] == [(7, 1), (9, 0)]
    np.testing.assert_allclose(rois[0].center, center)
    assert rois[1].radius == pytest.approx(800 * 0.15 / 4.0)
    np.testing.assert_allclose(rois[0].box, np.r_[center - radius, center + radius])


def test_iou_and_consistency_scores():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0], [0.0, 0.0, 10.0, 10.0]])
    np.testing.assert_allclose(box_iou(a, b), [[50 / 150, 0.0, 1.0]])
    diag = np.hypot(10, 10)
    kp = np.zeros((1, 21, 2))
    assert cross_modality(kp, kp, a)[0] == pytest.approx(1.0)
    shifted = kp + [diag / 4, 0]                                     # half-way to the cut-off
    assert cross_modality(shifted, kp, a)[0] == pytest.approx(0.5)
    assert cross_modality(kp + [diag, 0], kp, a)[0] == 0.0           # clipped at 0
    half = kp.copy()
    half[0, :10] += diag                                             # 10 of 21 joints far off
    assert cross_modality(half, kp, a)[0] == pytest.approx(11 / 21)
    assert cross_modality(np.full((1, 21, 2), np.nan), kp, a)[0] == 0.0   # no regression
    assert cross_scale(np.array([[diag / 4, 0.0]]), np.zeros((1, 2)), a)[0] == pytest.approx(0.5)
    assert cross_scale(np.full((1, 2), np.nan), np.zeros((1, 2)), a)[0] == 0.0


def _hand(center, size=40.0):
    box = np.array([center[0] - size / 2, center[1] - size / 2, center[0] + size / 2, center[1] + size / 2])
    rng = np.random.default_rng(int(center[0]))
    kp = np.column_stack([center + rng.uniform(-size / 2, size / 2, (21, 2)), np.full(21, 0.8)])
    kp[0, :2] = [center[0], center[1] + size / 2]                    # wrist at the bottom of the box
    return box, kp


def _candidates(rows):
    """rows: (person, side, (box, kp), detector score, regression consistent?, body wrist)."""
    person, side, boxes, scores, kps, regr, wrists = [], [], [], [], [], [], []
    for p, s, (box, kp), score, consistent, bw in rows:
        person.append(p)
        side.append(s)
        boxes.append(box)
        scores.append(score)
        kps.append(kp)
        j = kp[:, :2].copy()
        if not consistent:                                           # wrong chirality: mirrored in the box
            j[:, 0] = box[0] + box[2] - j[:, 0]
        regr.append(j)
        wrists.append(bw)
    return HandCandidates(np.array(person), np.array(side), np.array(boxes), np.array(scores), np.array(kps),
                          np.array(regr), np.array(wrists, dtype=float))


def test_double_check_nms_resolves_shared_boxes_where_the_detector_score_fails():
    # person 0's right hand (A) and person 1's left hand (B) are close: both RoIs see both boxes,
    # and A has the higher detector score in both
    A, B = _hand(np.array([100.0, 100.0])), _hand(np.array([150.0, 105.0]))
    wrist_a, wrist_b = A[1][0, :2] + 2.0, B[1][0, :2] - 2.0
    c = _candidates([
        (1, 0, A, 0.95, False, wrist_b), (1, 0, B, 0.70, True, wrist_b),
        (0, 1, A, 0.95, True, wrist_a), (0, 1, B, 0.70, False, wrist_a),
    ])
    m = double_check_nms(c)
    assert m.chosen() == {(0, 1): 2, (1, 0): 1}
    assert m.zeta[2] > m.zeta[3] and m.xi[1] > m.xi[0]
    # ordered by the detector score alone, person 1's RoI takes A first: both hands go wrong
    base = double_check_nms(c, use_zeta=False, use_xi=False)
    assert base.chosen() == {(1, 0): 0, (0, 1): 3}
    # each box goes to one RoI at most, each RoI keeps one box at most
    for mm in (m, base):
        kept = np.nonzero(mm.keep)[0]
        assert len({tuple(c.boxes[i]) for i in kept}) == len(kept)
        assert len({(c.person[i], c.side[i]) for i in kept}) == len(kept)


def test_a_roi_with_only_the_wrong_hand_is_left_empty_above_min_score():
    A = _hand(np.array([100.0, 100.0]))
    far_wrist = A[1][0, :2] + 200.0
    c = _candidates([(0, 0, A, 0.9, False, far_wrist)])               # mirrored regression, wrist elsewhere
    m = double_check_nms(c, min_score=0.8)
    assert m.chosen() == {}
    assert double_check_nms(c, min_score=0.0).chosen() == {(0, 0): 0}
    assert double_check_nms(HandCandidates.empty()).chosen() == {}


def test_candidates_validate_names_the_bad_field():
    c = HandCandidates.empty()
    c.boxes = np.zeros((1, 4))
    with pytest.raises(ValueError, match="boxes"):
        c.validate()


# -- faces ----------------------------------------------------------------------------------

def _face(center, size=60.0):
    """A face box with landmarks: nose tip (30) at the centre, eyes (36-41 / 42-47) above."""
    lm = np.zeros((68, 3))
    lm[:, :2] = center
    lm[:, 2] = 0.9
    lm[36:42, :2] = center + [-size / 5, -size / 6]     # right eye: image left in a frontal view
    lm[42:48, :2] = center + [size / 5, -size / 6]
    box = np.r_[center - size / 2, center + size / 2]
    return box, lm


def test_face_rois_and_cross_scale_scores():
    from appliance.bootstrap.face_association import cross_scale_face, face_points
    from appliance.bootstrap.rois import face_rois_for_view

    cam = _camera()
    j = np.full((2, 25, 3), np.nan)
    j[0, [0, 15, 16, 17, 18]] = [[0, 0, 2.0], [-0.03, -0.03, 2.0], [0.03, -0.03, 2.0], [-0.07, 0, 2.05], [0.07, 0, 2.05]]
    rois = face_rois_for_view(cam, j, [4, 5], 0.15)                  # person 5 has no head joints
    assert [r.person for r in rois] == [4]
    head = j[0, [0, 15, 16, 17, 18]].mean(axis=0)
    np.testing.assert_allclose(rois[0].center, cam.project(head[None])[0])
    assert rois[0].radius == pytest.approx(800 * 0.15 / head[2])

    box, lm = _face(np.array([100.0, 100.0]))
    pts = face_points(lm[None])[0]
    np.testing.assert_allclose(pts, [[100, 100], [88, 90], [112, 90]])
    diag = np.hypot(60, 60)
    assert cross_scale_face(pts[None], lm[None], box[None])[0] == pytest.approx(1.0)
    half = pts.copy()
    half[0] += [diag / 4, 0]                                         # nose half-way off; eyes unknown
    half[1:] = np.nan
    assert cross_scale_face(half[None], lm[None], box[None])[0] == pytest.approx(0.5)
    assert cross_scale_face(np.full((1, 3, 2), np.nan), lm[None], box[None])[0] == 0.0


def test_faces_go_one_to_one_by_cross_scale_and_never_without_evidence():
    from appliance.bootstrap.face_association import associate_faces, face_candidates, face_points
    from appliance.bootstrap.rois import FaceRoi

    fa, fb = _face(np.array([100.0, 100.0])), _face(np.array([130.0, 100.0]))
    boxes, lms = np.array([fa[0], fb[0]]), np.array([fa[1], fb[1]])
    pa, pb = face_points(fa[1][None])[0], face_points(fb[1][None])[0]
    # both RoIs hold both faces (close heads); RoI centres favour the wrong pairing
    rois = [FaceRoi(1, np.array([128.0, 100.0]), 80.0), FaceRoi(2, np.array([102.0, 100.0]), 80.0)]
    body = {(1, 0): pa[0], (1, 15): pa[1], (1, 16): pa[2], (2, 0): pb[0], (2, 15): pb[1], (2, 16): pb[2]}
    c = face_candidates(rois, boxes, lms, body)
    assert len(c) == 4
    m = associate_faces(c)
    assert m.chosen() == {1: 0, 2: 1}
    # a person whose body shows no face keypoint (seen from behind) takes no face
    c2 = face_candidates(rois, boxes[:1], lms[:1], {(1, 0): pa[0]})
    assert associate_faces(c2).chosen() == {1: 0}
    far = face_candidates(rois, boxes, lms, {})
    assert associate_faces(far).chosen() == {}
    assert associate_faces(face_candidates([], boxes, lms, body)).chosen() == {}
