"""Feedback stage: person masks of 3D skeletons in every view, soft occupancy, and the
reweighting of the temporal edges (appliance.feedback.masks)."""

from __future__ import annotations

import numpy as np
import pytest

from _synthetic_scene import look_at_camera, make_rig, person_pose, render_detections
from appliance.association import AssociationConfig, Associator
from appliance.errors import DataFormatError
from appliance.feedback.masks import (
    FeedbackMasks, render_feedback, render_instance_mask, reweight_temporal_edges, soft_occupancy,
)


def _front_camera():
    return look_at_camera("f", [0.0, -4.0, 1.2], [0.0, 0.0, 1.0], 800.0, 640, 480)


def test_mask_covers_the_projected_joints_and_the_nearer_person_wins():
    cam = _front_camera()
    near = person_pose((0.0, 0.0), 0.0)
    far = person_pose((0.1, 1.5), 0.0)                      # behind, slightly to the side
    for scale in (0.25, 1.0):
        ids = render_instance_mask(cam, np.stack([far, near]), scale)
        assert ids.shape == (round(480 * scale), round(640 * scale))
        uv = cam.project(near[[1, 8, 10, 13]])              # neck, mid hip, knees of the near person
        x = np.floor((uv[:, 0] + 0.5) * scale).astype(int)
        y = np.floor((uv[:, 1] + 0.5) * scale).astype(int)
        assert (ids[y, x] == 1).all()                        # occluding person in front
        assert ids[0, 0] == -1 and ids[-1, -1] == -1
        assert (ids == 0).any()                              # the far person shows beside the near one
    alone = render_instance_mask(cam, far[None], 0.25)
    assert (alone == 0).sum() > (ids == 0).sum() * (0.25 / 1.0) ** 2    # it was partly hidden
    missing = near.copy()
    missing[:] = np.nan
    assert (render_instance_mask(cam, missing[None], 0.25) == -1).all()


def test_soft_occupancy_falls_off_outside_the_mask():
    ids = np.full((40, 40), -1, np.int32)
    ids[:, :10] = 0
    occ = soft_occupancy(ids, 2, falloff_px=40.0, scale=0.5)        # 20 small pixels of falloff
    assert occ[1] is None                                            # person 1 has no mask here
    tau = occ[0].dense(ids.shape)
    assert tau[5, 5] == 1.0 and tau[5, 39] == 0.0
    assert tau[5, 19] == pytest.approx(0.5, abs=0.06)               # 10 small pixels out
    assert occ[0].tau.shape[1] < 40                                  # only the grown box is computed


def test_temporal_edges_are_shared_by_occupancy():
    from appliance.feedback.masks import Occupancy

    a, b = np.zeros((10, 10), np.float32), np.zeros((10, 5), np.float32)
    a[:, :5] = 1.0
    b[:, :] = 1.0                                                     # columns 3-7
    masks = FeedbackMasks([[Occupancy(0, 0, a), Occupancy(0, 3, b)]], [(10, 10)], scale=1.0)
    temp = np.array([[0.8, 0.8, 0.8, -1.0], [0.6, 0.6, 0.6, 0.5]])
    uv = np.array([[1.0, 1.0], [4.0, 1.0], [9.0, 1.0], [1.0, 1.0]])   # in 0 only, in both, in none, in 0 only
    reweight_temporal_edges(temp, np.zeros(4, np.int64), uv, masks)
    np.testing.assert_allclose(temp, [[0.8, 0.4, 0.8, -1.0], [0.0, 0.3, 0.6, 0.0]])


def test_associator_with_feedback_tracks_two_close_people():
    cams = make_rig(4)
    rng = np.random.default_rng(3)
    assoc = Associator(cams, AssociationConfig(feedback=1))
    for f in range(8):
        people = [person_pose((-0.3, 0.0), 0.0, 0.3 * f), person_pose((0.35, 0.1), np.pi, 0.3 * f)]
        frame, _ = render_detections(cams, people, rng)
        out = assoc.step(frame)
    assert len(out) == 2
    for person in out:
        err = min(np.nanmedian(np.linalg.norm(person.joints[:, :3] - p, axis=1)) for p in people)
        assert err < 0.03
    # masks of the wrong shape are refused with a clear error
    bad = render_feedback(cams, np.zeros((5, 25, 3)))
    with pytest.raises(DataFormatError, match="feedback masks"):
        assoc.step(frame, visibility=bad)
    with pytest.raises(DataFormatError, match="expected FeedbackMasks"):
        assoc.step(frame, visibility=[None] * 4)
