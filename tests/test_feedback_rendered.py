"""Feedback from the fitted meshes (appliance.feedback.rendered, appliance.feedback.inbox):
masks land where the camera model projects the mesh (distortion included), tau is 1 inside and
falls off outside, the compact message round-trips, Eqn. 4 on a hand-made case, and late /
missing / malformed masks leave association unblocked."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from appliance.bus.codec import decode, encode
from appliance.bus.schemas import MessageError
from appliance.feedback.inbox import FeedbackInbox
from appliance.feedback.masks import reweight_temporal_edges
from appliance.feedback.rendered import (
    MeshMaskRenderer, decimate_faces, masks_from_views, masks_to_views, scaled_camera,
)
from appliance.sim.rig import make_rig


def box_mesh(center, size):
    """A closed axis-aligned box (8 vertices, 12 triangles), metres."""
    c, s = np.asarray(center, float), np.asarray(size, float) / 2
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s + c
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def dense_box_mesh(center, size, n=12):
    """A box whose faces are n x n grids (so its projected vertices sample the silhouette)."""
    c, s = np.asarray(center, float), np.asarray(size, float) / 2
    verts, faces = [], []
    g = np.linspace(-1, 1, n)
    for axis in range(3):
        for sign in (-1, 1):
            a, b = [k for k in range(3) if k != axis]
            base = len(verts)
            for i in g:
                for j in g:
                    p = np.zeros(3)
                    p[axis], p[a], p[b] = sign, i, j
                    verts.append(p * s + c)
            for i in range(n - 1):
                for j in range(n - 1):
                    q = base + i * n + j
                    faces += [[q, q + 1, q + n + 1], [q, q + n + 1, q + n]]
    return np.array(verts), np.array(faces)


@pytest.fixture(scope="module")
def rig():
    cams = make_rig(4, 640, 480, seed=3, distortion=True)
    assert any(np.abs(c.dist).max() > 0.01 for c in cams)  # the check covers distortion
    return cams


def test_scaled_camera_matches_the_mask_pixel_convention(rig):
    cam = rig[0]
    small = scaled_camera(cam, 0.25)
    X = np.array([[0.1, -0.2, 1.0], [0.4, 0.3, 1.5]])
    uv, uvs = cam.project(X), small.project(X)
    np.testing.assert_allclose(uvs, (uv + 0.5) * 0.25 - 0.5, atol=1e-9)
    assert (small.width, small.height) == (160, 120)


def test_masks_render_where_the_camera_projects_the_mesh(rig):
    from appliance.geometry import Camera

    # strong barrel distortion, the mesh off the image centre: ignoring it would miss by pixels
    cams = [Camera(c.name, c.K, c.R, c.t, c.width, c.height, [-0.3, 0.1, 0.002, -0.002, 0.0]) for c in rig]
    v, f = dense_box_mesh([0.5, 0.4, 1.0], [0.5, 0.4, 1.8])
    scale = 0.25
    r = MeshMaskRenderer(cams, scale, 20.0)
    ids = r.instance_masks([(v, f)])
    for cam, m in zip(cams, ids):
        uv = cam.project(v)                                   # full-resolution, distorted
        inside = (uv[:, 0] > 0) & (uv[:, 1] > 0) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] < cam.height - 1)
        assert inside.mean() > 0.9
        x = np.floor((uv[inside, 0] + 0.5) * scale).astype(int)
        y = np.floor((uv[inside, 1] + 0.5) * scale).astype(int)
        # every projected vertex lies on the mask or within one mask pixel of it (silhouette edge)
        grown = cv2.dilate((m >= 0).astype(np.uint8), np.ones((3, 3), np.uint8))
        assert grown[y, x].all()
        # and the mask does not reach past the projected vertices' hull (+1 mask pixel)
        hull = np.zeros_like(grown)
        pts = np.stack([(uv[:, 0] + 0.5) * scale - 0.5, (uv[:, 1] + 0.5) * scale - 0.5], 1)
        cv2.fillConvexPoly(hull, np.round(cv2.convexHull(pts.astype(np.float32))[:, 0]).astype(np.int32), 1)
        hull = cv2.dilate(hull, np.ones((3, 3), np.uint8))
        assert ((m >= 0) & (hull == 0)).sum() == 0
        assert (m >= 0).sum() > 50


def test_the_nearer_mesh_wins_and_tau_falls_off_outside(rig):
    cam = rig[0]
    towards = cam.center - np.array([0.0, 0.0, 1.0])
    towards = towards / np.linalg.norm(towards)
    near = box_mesh(np.array([0, 0, 1.0]) + 1.0 * towards, [0.4, 0.4, 0.4])
    far = box_mesh([0, 0, 1.0], [0.6, 0.6, 0.6])
    falloff, scale = 24.0, 0.5
    r = MeshMaskRenderer([cam], scale, falloff)
    (ids,) = r.instance_masks([far, near])
    cx, cy = np.floor((cam.project((np.array([0, 0, 1.0]) + towards)[None])[0] + 0.5) * scale).astype(int)
    assert ids[cy, cx] == 1                                   # the nearer box hides the far one
    masks = r.render([far, near])
    for i in (0, 1):
        tau = masks.tau[0][i].dense(ids.shape)
        assert (tau[ids == i] == 1.0).all()                   # 1 inside the rendered mask
        d = cv2.distanceTransform((ids != i).astype(np.uint8), cv2.DIST_L2, 3) / scale  # full-res px
        out = (ids != i) & (d < falloff * 0.9)
        np.testing.assert_allclose(tau[out], 1 - d[out] / falloff, atol=0.03)
        assert (tau[d > falloff + 1] == 0).all()
        assert 0 < tau[out].min() < tau[out].max() < 1
    # decimated faces still cover the silhouette up to pinholes the fall-off closes
    v, f = dense_box_mesh([0, 0, 1.0], [0.5, 0.5, 1.2], n=30)
    full = r.render([(v, f)]).tau[0][0].dense(ids.shape)
    dec = r.render([(v, decimate_faces(f, 0.25))]).tau[0][0].dense(ids.shape)
    assert np.abs(full - dec).mean() < 0.02


def unvalidated(body):
    """Pack a feedback_masks body without the sender's validation (what a broken publisher sends)."""
    import msgpack

    from appliance.bus.codec import _default
    from appliance.bus.schemas import get

    mt = get("feedback_masks")
    return msgpack.packb({"type": mt.name, "v": mt.version, "body": body}, default=_default, use_bin_type=True)


def _message(masks, ids, names, frame=0):
    return {"frame": frame, "timestamp_ns": 5, "scale": masks.scale, "falloff_px": 24.0,
            "views": masks_to_views(masks, ids, names)}


def test_message_round_trip_and_malformed_masks_are_refused(rig):
    r = MeshMaskRenderer(rig, 0.25, 24.0)
    masks = r.render([box_mesh([0.3, 0, 1.0], [0.4, 0.4, 1.6]), box_mesh([-0.3, 0, 1.0], [0.4, 0.4, 1.6])])
    body = decode(encode("feedback_masks", _message(masks, [11, 4], rig.names)), "feedback_masks")
    back, found = masks_from_views(body["views"], body["scale"], [4, 99, 11])   # another slot order
    assert found.tolist() == [True, False, True]
    for v in range(len(rig)):
        assert back.tau[v][1] is None
        for slot, row in ((0, 1), (2, 0)):
            a, b = back.tau[v][slot], masks.tau[v][row]
            assert (a is None) == (b is None)
            if a is not None:
                assert np.abs(a.dense(back.shapes[v]) - b.dense(masks.shapes[v])).max() <= 0.5 / 255 + 1e-6
    bad = _message(masks, [11, 4], rig.names)
    p = bad["views"][0]["people"][0]
    p["x0"] = bad["views"][0]["width"] - 2                    # the box sticks out of the mask
    with pytest.raises(MessageError, match="outside"):
        decode(unvalidated(bad), "feedback_masks")
    bad = _message(masks, [11, 4], rig.names)
    bad["views"][1]["people"][0]["tau"] = bad["views"][1]["people"][0]["tau"].astype(np.float32)
    with pytest.raises(MessageError, match="dtype"):
        decode(unvalidated(bad), "feedback_masks")


def test_reweighting_matches_eqn_4_on_a_hand_made_case():
    # one view, 8 x 8 mask at scale 1; track 0 covers columns 0-3 with tau 1, track 1 has
    # tau 0.5 on columns 2-7: candidates at x = 1, 3, 6 and one in nobody's mask (row 7 only 0)
    t0 = np.zeros((7, 4), np.uint8) + 255
    t1 = np.zeros((7, 6), np.uint8) + 128
    views = [{"camera": "0", "height": 8, "width": 8,
              "people": [{"id": 20, "y0": 0, "x0": 0, "tau": t0}, {"id": 30, "y0": 0, "x0": 2, "tau": t1}]}]
    masks, _ = masks_from_views(views, 1.0, [20, 30])
    uv = np.array([[1.0, 2.0], [3.0, 2.0], [6.0, 2.0], [1.0, 7.0]])
    temp = np.array([[0.8, 0.6, 0.4, 0.9], [0.5, -1.0, 0.7, 0.3]])
    got = temp.copy()
    reweight_temporal_edges(got, np.zeros(4, np.int64), uv, masks)
    a, b = 1.0, 128 / 255
    want = np.array([[0.8 * 1.0, 0.6 * a / (a + b), 0.4 * 0.0, 0.9],
                     [0.5 * 0.0, -1.0, 0.7 * 1.0, 0.3]])
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_inbox_late_missing_and_fallback_never_block(rig):
    r = MeshMaskRenderer(rig, 0.25, 24.0)
    masks = r.render([box_mesh([0.3, 0, 1.0], [0.4, 0.4, 1.6])])
    inbox = FeedbackInbox(rig.names, max_age=2, fallback="capsule")
    assert inbox.for_frame(10, [4]) is None                  # nothing received yet
    assert inbox.counts["missing"] == 1
    inbox.add(decode(encode("feedback_masks", _message(masks, [4], rig.names, frame=5)), "feedback_masks"))
    assert inbox.for_frame(10, [4]) is None                  # 5 frames old > max_age
    assert inbox.counts["late"] == 1
    assert inbox.for_frame(5, [4]) is None                   # never masks of the frame itself
    with pytest.raises(ValueError, match="cameras"):
        inbox.add({"frame": 9, "views": [{"camera": "x"}]})
    got = inbox.for_frame(7, [4])
    assert got is not None and inbox.counts["used"] == 1
    # a track the masks do not name gets its skeleton's capsule proxy
    from _synthetic_scene import person_pose

    joints = person_pose((-0.4, 0.0), 0.0)[None]
    got = inbox.for_frame(6, [4, 8], rig, joints.repeat(2, 0), np.ones((2, 25), bool))
    assert inbox.counts["fallback"] == 1
    assert any(got.tau[v][1] is not None for v in range(len(rig)))
    none = FeedbackInbox(rig.names, 2, "none")
    none.add(decode(encode("feedback_masks", _message(masks, [4], rig.names, frame=5)), "feedback_masks"))
    got = none.for_frame(6, [4, 8], rig, joints.repeat(2, 0), np.ones((2, 25), bool))
    assert all(got.tau[v][1] is None for v in range(len(rig)))
