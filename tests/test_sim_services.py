"""Sim services: grabber frames, detector answers (schemas, reproducibility), and the whole
simulated studio pipeline run losslessly (grabbers -> sim detector -> association -> recorder)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from appliance.bus.codec import decode, encode
from appliance.sim.config import SimConfig
from appliance.sim.export import export_sequence, load_sim_dataset
from appliance.sim.rig import make_rig
from test_sim_standin import StandInSequence, standin_gt_shelf

T = 4


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("simds")
    seq = StandInSequence([(-0.45, 0.0), (0.4, 0.25)], T=T, ids=[3, 7])
    rig = make_rig(num_cameras=3, width=200, height=160, seed=4)
    export_sequence(seq, rig, root, SimConfig(), seed=5, images=True, gt_frame=standin_gt_shelf)
    return root, seq, rig


class _Capture:
    """Stands in for a Publisher: validates like the real one (encode) and keeps the bodies."""

    def __init__(self, type_name):
        self.type_name, self.bodies, self.key = type_name, [], f"test/{type_name}"

    def put(self, body):
        self.bodies.append(decode(encode(self.type_name, body), self.type_name))


def _serve_calibration(service, cameras) -> _Capture:
    """The service's calibration source as its setup makes it (no bus: the queryable is not
    declared, the publisher is a _Capture, returned), nothing published yet."""
    cap = _Capture("calibration")
    service.session = SimpleNamespace(declare_queryable=lambda key, handler: None)
    service.publisher = lambda key, type_name, control=False: cap
    service.calib_source = service.serve_calibration(cameras, publish_now=False)
    return cap


def _config(root, **detector):
    return {"mode": "replay", "services": {
        "sim_detector": {"dataset": str(root), "grabbers": ["g0", "g1", "g2"], **detector},
        "g0": {"module": "sim_grabber", "dataset": str(root), "camera": "0"}}}


def test_grabber_frames_are_camera_frame_messages(dataset):
    from services.sim_grabber import SimGrabber

    root, _, rig = dataset
    g = SimGrabber(_config(root), "g0")
    g.pub = _Capture("camera_frame")
    g._publish(2, 2, 2 * g.period_ns)
    body = g.pub.bodies[0]
    assert body["camera"] == "0" and body["seq"] == 2 and body["encoding"] == "rgb8"
    assert body["t_trigger_ns"] == 2 * round(1e9 / 30.0)
    assert body["image"].shape == (160, 200, 3)
    assert body["image"].std() > 5  # a rendered scene, not a blank frame


def test_grabber_cache_keeps_decoded_frames_within_its_budget(dataset):
    """``cache_mb``: frames decoded once are published again from memory (read-only), up to the
    budget; frames beyond it are decoded each time; 0 (the default) caches nothing."""
    from services.sim_grabber import SimGrabber

    root, _, rig = dataset
    frame_bytes = 160 * 200 * 3
    cfg = _config(root)
    cfg["services"]["g0"]["cache_mb"] = 2.5 * frame_bytes / (1 << 20)      # room for two frames
    g = SimGrabber(cfg, "g0")
    a0, a1, a2 = (g.load_image(k) for k in range(3))
    assert g.load_image(0) is a0 and g.load_image(1) is a1 and not a0.flags.writeable
    assert g.load_image(2) is not a2 and a2.flags.writeable                  # over the budget
    np.testing.assert_array_equal(g.load_image(2), a2)
    plain = SimGrabber(_config(root), "g0")
    assert plain.load_image(0) is not plain.load_image(0)
    np.testing.assert_array_equal(plain.load_image(0), a0)


def test_bounce_playback_moves_on_without_a_jump_and_the_detector_follows_frame_id(dataset):
    """``loop = "bounce"``: a live grabber plays 0..T-1, then T-2..0, ...; every frame says
    which dataset frame it is (``frame_id``), and the sim detector answers that frame."""
    from appliance.sim.playback import scene_frame
    from services.sim_detector import SimDetector
    from services.sim_grabber import SimGrabber

    assert [scene_frame(s, 4, "bounce") for s in range(10)] == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3]
    assert [scene_frame(s, 4, "wrap") for s in range(6)] == [0, 1, 2, 3, 0, 1]
    assert scene_frame(7, 1, "bounce") == 0
    with pytest.raises(ValueError, match="loop"):
        scene_frame(1, 4, "pingpong")
    root, _, rig = dataset
    cfg = _config(root)
    cfg["mode"] = "live"
    cfg["services"]["g0"].update(loop="bounce", fps=1000.0)
    g = SimGrabber(cfg, "g0")
    g.pub, g._phase = _Capture("camera_frame"), "publishing"
    g._last_tick = None
    while len(g.pub.bodies) < 2 * T:
        g.tick()
    seqs = [b["seq"] for b in g.pub.bodies]
    assert [b["frame_id"] for b in g.pub.bodies] == [scene_frame(s, T, "bounce") for s in seqs]
    steps = np.abs(np.diff([b["frame_id"] for b in g.pub.bodies]))
    assert steps.max() <= max(1, np.diff(seqs).max())       # never a jump back to the start
    det = SimDetector(_config(root), "sim_detector")
    det.pub_body, det.pub_face, det.pub_hand = _Capture("body_detections"), _Capture("face_detections"), \
        _Capture("hand_detections")
    det.calib_source = None
    data = load_sim_dataset(root)
    for cam in rig:   # trigger 4 played dataset frame 2 (bounce; "wrap" would have played 0)
        det._on_frame({"camera": cam.name, "seq": 4, "t_trigger_ns": 4000, "frame_id": 2}, "k")
    got = det.pub_body.bodies[0]["views"][0]["joints"][1]
    np.testing.assert_array_equal(got, data.body[2][0].joints[1])
    assert not np.array_equal(got, data.body[0][0].joints[1])
    with pytest.raises(Exception, match="frame_id 99"):
        det._on_frame({"camera": "0", "seq": 6, "t_trigger_ns": 6000, "frame_id": 99}, "k")


def test_replay_detector_waits_for_a_grabber_that_starts_hundreds_of_frames_late(dataset):
    """Lossless: one camera's frames all arrive before the others' (a grabber that started
    late); every frame set still completes, none is dropped."""
    from services.sim_detector import SimDetector

    root, _, rig = dataset
    det = SimDetector(_config(root), "sim_detector")
    det.pub_body, det.pub_face, det.pub_hand = _Capture("body_detections"), _Capture("face_detections"), \
        _Capture("hand_detections")
    det.calib_source = None
    n = 200
    for cam in rig:
        for seq_no in range(n):
            det._on_frame({"camera": cam.name, "seq": seq_no, "t_trigger_ns": 1000 * seq_no}, "k")
    assert [b["seq"] for b in det.pub_body.bodies] == list(range(n))
    assert det.dropped == 0 and det.sync.stats.dropped == 0 and det.sync.stats.late == 0


def test_detector_answers_like_the_dataset(dataset):
    from services.sim_detector import SimDetector

    root, seq, rig = dataset
    det = SimDetector(_config(root), "sim_detector")
    det.pub_body, det.pub_face, det.pub_hand = _Capture("body_detections"), _Capture("face_detections"), \
        _Capture("hand_detections")
    data = load_sim_dataset(root)
    calib = _serve_calibration(det, data.cameras)
    for seq_no in range(T):
        for cam in rig:
            det._on_frame({"camera": cam.name, "seq": seq_no, "t_trigger_ns": 1000 * seq_no}, "k")
    assert [b["seq"] for b in det.pub_body.bodies] == list(range(T))
    assert len(calib.bodies) == 1 and len(calib.bodies[0]["cameras"]) == len(rig)    # before the first detections
    for t, b in enumerate(det.pub_body.bodies):
        for v in range(len(rig)):
            for j in range(25):
                np.testing.assert_array_equal(b["views"][v]["joints"][j], data.body[t][v].joints[j])
    assert len(det.pub_face.bodies) == T
    # skeletons at the ground truth: the answers reproduce the dataset's ground-truth-RoI hands
    for t in range(T):
        people = [{"id": int(pid), "joints": np.c_[seq.joints_body25[t, p], np.ones(25)]}
                  for p, pid in enumerate(seq.person_ids)]
        det._on_skeletons({"frame": t, "timestamp_ns": 1000 * t, "people": people}, "k")
    assert len(det.pub_hand.bodies) == T
    n_boxes = 0
    for t, body in enumerate(det.pub_hand.bodies):
        for v, view in enumerate(body["views"]):
            want = [(r["person"], r["side"], h) for r in data.hands[t][v]["rois"] for h in r["hands"]]
            assert len(view["hands"]) == len(want)
            for got, (pid, side, h) in zip(view["hands"], want):
                assert got["roi"]["person"] == pid and got["roi"]["side"] == side
                np.testing.assert_allclose(got["box"], h["box"], atol=0.006)
                np.testing.assert_allclose(got["keypoints"], h["keypoints"], atol=6e-4)
                np.testing.assert_allclose(got["pose"]["joints_2d"], h["joints_2d"], atol=6e-4)
                n_boxes += 1
    assert n_boxes > 0


def test_simulated_studio_pipeline_tracks_the_people(dataset, tmp_path):
    from appliance.commands.sim import run_sim_replay

    root, seq, _ = dataset
    out = tmp_path / "skeletons.jsonl"
    assert run_sim_replay(str(root), str(out), timeout_s=300) == 0
    lines = out.read_text().splitlines()
    records = [json.loads(line) for line in lines[1:]]
    assert [r["frame"] for r in records] == list(range(T))
    # people are tracked by the last frame, each close to a true person (tiny 200 x 160 views)
    last = records[-1]["people"]
    assert 1 <= len(last) <= 2
    truth = seq.joints_body25[T - 1]
    for person in last:
        found = [(j, xyz) for j, xyz in enumerate(person["joints"]) if xyz is not None]
        assert len(found) >= 8
        idx = [j for j, _ in found]
        pts = np.array([xyz[:3] for _, xyz in found])
        err = min(np.median(np.linalg.norm(truth[p, idx] - pts, axis=1)) for p in range(len(truth)))
        assert err < 0.1
