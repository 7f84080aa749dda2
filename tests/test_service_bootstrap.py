"""The bootstrap service (services/bootstrap.py) in-process on a simulated close interaction:
association -> sim hand detector answering the tracked skeletons' RoIs -> double-check NMS."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.bus.codec import decode, encode
from appliance.bus.schemas import MessageError

pytestmark = pytest.mark.slow
T = 20


class _Capture:
    """Stands in for a Publisher: validates like the real one (encode) and keeps the bodies."""

    def __init__(self, type_name):
        self.type_name, self.bodies, self.key = type_name, [], f"test/{type_name}"

    def put(self, body):
        self.bodies.append(decode(encode(self.type_name, body), self.type_name))


@pytest.fixture(scope="module")
def pipeline(sim_dataset):
    """Messages of T frames of duo_close: calibration, body detections, skeletons (+ assignment)
    of the real Associator, and the sim detector's answers to their hand RoIs."""
    from appliance.association import Associator
    from appliance.bus.convert import calibration_body, skeletons_body
    from appliance.sim.export import load_sim_dataset
    from services.sim_detector import SimDetector

    root = sim_dataset("duo_close", 40)
    data = load_sim_dataset(root)
    det = SimDetector({"mode": "replay", "services": {"sim_detector": {"dataset": str(root), "grabbers": ["g"]}}},
                      "sim_detector")
    det.pub_body, det.pub_face, det.pub_hand = _Capture("body_detections"), _Capture("face_detections"), \
        _Capture("hand_detections")
    det.calib_source = None
    for t in range(T):
        for cam in data.cameras:
            det._on_frame({"camera": cam.name, "seq": t, "t_trigger_ns": 1000 * t}, "k")
    assoc = Associator(data.cameras)
    skeletons = []
    for t, body in enumerate(det.pub_body.bodies):
        people = assoc.step(data.body[t])
        skel = decode(encode("skeletons", skeletons_body(t, body["timestamp_ns"], people, assoc.last_assignment)),
                      "skeletons")
        skeletons.append(skel)
        det._on_skeletons(skel, "k")
    assert len(det.pub_hand.bodies) == T
    calib = decode(encode("calibration", calibration_body(data.cameras)), "calibration")
    return data, calib, det.pub_body.bodies, skeletons, det.pub_hand.bodies, det.pub_face.bodies


def _service(mode="replay", **settings):
    from services.bootstrap import BootstrapService

    svc = BootstrapService({"mode": mode, "services": {"bootstrap": settings}}, "bootstrap")
    svc.pub = _Capture("hand_associations")
    svc.pub_faces = _Capture("face_associations")
    svc.pub_eos = _Capture("end_of_stream")
    return svc


def _track_to_gt(skel, truth25):
    out = {}
    for p in skel["people"]:
        err = np.nanmean(np.linalg.norm(truth25 - p["joints"][None, :, :3], axis=2), axis=1)
        out[p["id"]] = int(np.argmin(err))
    return out


def test_hand_boxes_go_to_the_right_person_and_side(pipeline):
    data, calib, bodies, skeletons, hands, faces = pipeline
    svc = _service()
    svc.on_calibration(calib, "k")
    for b, f, s, h in zip(bodies, faces, skeletons, hands):
        svc.on_body(b, "k")
        svc.on_faces(f, "k")          # faces come with the body detections, before the skeletons
        svc.on_skeletons(s, "k")
        svc.on_hands(h, "k")
    out = svc.pub.bodies
    assert [o["frame"] for o in out] == list(range(T))
    gt = data.groundtruth
    right = wrong = 0
    for t, (o, skel) in enumerate(zip(out, skeletons)):
        track_to_gt = _track_to_gt(skel, np.asarray(gt["joints_body25"][t], float))
        hands3 = np.asarray(gt["hands"][t], float)
        assert len({(h["id"], h["side"]) for h in o["hands"]}) == len(o["hands"])
        for h in o["hands"]:
            side = ("left", "right").index(h["side"])
            assert "pose" in h and len(h["views"]) >= 1
            for view in h["views"]:
                cam = data.cameras[data.cameras.names.index(view["camera"])]
                uv = cam.project(hands3.reshape(-1, 3)).reshape(hands3.shape[:-1] + (2,))
                d = np.linalg.norm(uv - view["keypoints"][None, None, :, :2], axis=-1).mean(-1)
                p, s = np.unravel_index(int(np.argmin(d)), d.shape)
                if (p, s) == (track_to_gt[h["id"]], side):
                    right += 1
                else:
                    wrong += 1
                assert 0.0 <= view["zeta"] <= 1.0 and 0.0 <= view["xi"] <= 1.0
    assert right >= 200
    assert wrong <= 0.05 * right
    # faces: every published face is its person's (projected ground-truth landmarks nearest)
    assert [o["frame"] for o in svc.pub_faces.bodies] == list(range(T))
    n_faces = 0
    for t, (o, skel) in enumerate(zip(svc.pub_faces.bodies, skeletons)):
        track_to_gt = _track_to_gt(skel, np.asarray(gt["joints_body25"][t], float))
        face3 = np.asarray(gt["face68"][t], float)
        for f in o["faces"]:
            for view in f["views"]:
                cam = data.cameras[data.cameras.names.index(view["camera"])]
                uv = cam.project(face3.reshape(-1, 3)).reshape(face3.shape[:-1] + (2,))
                d = np.linalg.norm(uv - view["keypoints"][None, :, :2], axis=-1).mean(-1)
                assert int(np.argmin(d)) == track_to_gt[f["id"]]
                assert 0.0 < view["xi"] <= 1.0
                n_faces += 1
    assert n_faces >= T


def test_hands_wait_for_their_skeletons_and_bad_views_are_rejected(pipeline):
    data, calib, bodies, skeletons, hands, faces = pipeline
    svc = _service()
    svc.on_calibration(calib, "k")
    svc.on_hands(hands[0], "k")                # hands overtook their skeletons: kept
    assert svc.pub.bodies == []
    svc.on_body(bodies[0], "k")
    svc.on_skeletons(skeletons[0], "k")        # now associated
    assert [o["frame"] for o in svc.pub.bodies] == [0]
    svc.on_skeletons(skeletons[1], "k")
    bad = dict(hands[1])
    bad["views"] = list(reversed(hands[1]["views"]))
    with pytest.raises(MessageError, match="do not match the calibration"):
        svc.on_hands(bad, "k")
    svc.on_hands(hands[1], "k")                # the service goes on
    assert [o["frame"] for o in svc.pub.bodies] == [0, 1]
    from appliance.bus import keys

    # faces end first, with hands of frame 2 still waiting for their skeletons
    svc.on_hands(hands[2], "k")
    svc.on_end_of_stream({"source": "sim_detector", "stream": keys.face_detections(svc.rig), "frames": 0})
    svc.on_end_of_stream({"source": "sim_detector", "stream": keys.hand_detections(svc.rig), "frames": 3})
    assert svc.pub_eos.bodies == []
    svc.on_body(bodies[2], "k")
    svc.on_skeletons(skeletons[2], "k")        # the last hands are associated, then both streams end
    assert [o["frame"] for o in svc.pub.bodies] == [0, 1, 2]
    assert svc.pub_eos.bodies == [{"source": "bootstrap", "stream": svc.pub_faces.key, "frames": 0},
                                  {"source": "bootstrap", "stream": svc.pub.key, "frames": 3}]


def test_replay_keeps_every_frame_however_late_its_hands_come(pipeline):
    """Replay is lossless: hands that come long after their skeletons are still associated,
    and a frame's buffers are released once its hands and faces are done. Live mode keeps the
    newest ``buffer_frames`` and counts the rest as dropped."""
    data, calib, bodies, skeletons, hands, faces = pipeline
    for mode, want in (("replay", T), ("live", 5)):
        svc = _service(mode, buffer_frames=5)
        svc.on_calibration(calib, "k")
        for b, f, s in zip(bodies, faces, skeletons):   # every skeleton first, the hands much later
            svc.on_body(b, "k")
            svc.on_faces(f, "k")
            svc.on_skeletons(s, "k")
        for h in hands:
            svc.on_hands(h, "k")
        assert len(svc.pub_faces.bodies) == T
        assert [o["frame"] for o in svc.pub.bodies] == list(range(T - want, T))
        if mode == "replay":
            assert svc._skeletons == {} and svc._body == {} and svc.dropped == 0
        else:
            assert svc.dropped > 0


def test_a_restarted_trigger_numbering_pairs_nothing_across_the_two(pipeline):
    """Frames 0-9, the association skipping frame 5 (its faces are left waiting), then the
    trigger box restarts: scene frames 10-19 come as frames 0-9 again, 10 s later. Each new
    frame's faces are its own -- before, new frame 5's skeletons took the old frame 5's faces."""
    data, calib, bodies, skeletons, hands, faces = pipeline
    svc = _service("live")
    svc.on_calibration(calib, "k")

    def again(msg, k):
        return dict(msg, frame=k - 10, timestamp_ns=msg["timestamp_ns"] + 10_000_000_000,
                    **({"seq": k - 10} if "seq" in msg else {}))

    for k in range(10):
        svc.on_body(bodies[k], "k")
        svc.on_faces(faces[k], "k")
        if k != 5:
            svc.on_skeletons(skeletons[k], "k")
            svc.on_hands(hands[k], "k")
    assert len(svc.pub_faces.bodies) == 9 and 5 in svc._waiting["faces"]
    for k in range(10, 20):                    # the faces come after the skeletons this time
        svc.on_body(again(bodies[k], k), "k")
        svc.on_skeletons(again(skeletons[k], k), "k")
        svc.on_faces(again(faces[k], k), "k")
        svc.on_hands(again(hands[k], k), "k")
    new = svc.pub_faces.bodies[9:]
    assert [b["frame"] for b in new] == list(range(10))
    assert all(b["timestamp_ns"] >= 10_000_000_000 for b in new), "a new frame took the old numbering's faces"
    assert svc._waiting["faces"] == {} and svc._order.restarts == 1
