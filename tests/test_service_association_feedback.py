"""A real association service with ``feedback = "rendered"``: missing, late and malformed
feedback masks never block it (counted in its heartbeat), fresh masks reach the Associator.

The stand-in Associator (loaded by the service via ``associator``) reports in its output
whether it was given masks and their occupancy at a known pixel, so the test checks the
service's feedback plumbing, not the algorithm.
"""

from __future__ import annotations

import json
import signal
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from appliance.bus import keys
from appliance.bus.codec import decode, encode
from appliance.bus.convert import calibration_body
from appliance.bus.session import BusSettings, free_local_port
from appliance.service.testing import BusProbe, start_service
from test_feedback_rendered import unvalidated
from test_service_association import AssociationConfig, detections, rig  # noqa: F401 (the service loads them)

TESTS = Path(__file__).resolve().parent


@dataclass
class Person3D:
    id: int
    joints: np.ndarray


class Tracker:
    """One track, id 7."""

    def __init__(self):
        self.ids = np.array([7])

    def __len__(self):
        return 1

    def previous(self):
        return np.zeros((1, 25, 4)), np.ones((1, 25), bool)


class Associator:
    """joints[0] = (1 if masks were given else 0, tau of track 7 at pixel (100, 200) of view 0, 0, 1)."""

    def __init__(self, cameras, config=None):
        self.cameras = cameras
        self.tracker = Tracker()

    def step(self, frame, visibility=None):
        joints = np.zeros((25, 4))
        joints[:, 3] = 1.0
        if visibility is not None:
            joints[0, 0] = 1.0
            joints[0, 1] = visibility.at(0, np.array([[100.0, 200.0]]))[0, 0]
        return [Person3D(7, joints)]


def masks(frame: int, tau: int = 255, x0: int = 0, width: int = 80) -> dict:
    """Masks at scale 0.125 of the 640 x 480 rig: track 7 covers the box (x0.., 0..60) in view 0."""
    views = [{"camera": str(v), "height": 60, "width": 80,
              "people": [{"id": 7, "y0": 0, "x0": x0, "tau": np.full((60, width), tau, np.uint8)}] if v == 0 else []}
             for v in range(2)]
    return {"frame": frame, "timestamp_ns": 1, "scale": 0.125, "falloff_px": 40.0, "views": views}


def test_association_with_rendered_feedback_never_blocks(tmp_path):
    settings = BusSettings(rig="t", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg = {
        "bus": {"rig": settings.rig, "endpoint": settings.endpoint},
        "services": {"association": {"associator": "test_service_association_feedback", "heartbeat_s": 0.2,
                                     "feedback": "rendered", "feedback_max_age": 2, "state_file": "none"}},
    }
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    det_key, skel_key, fb_key = (keys.body_detections(settings.rig), keys.skeletons(settings.rig),
                                 keys.feedback_masks(settings.rig))
    with BusProbe(settings) as probe:
        probe.collect(skel_key)
        proc = start_service("association", cfg_path, env={"PYTHONPATH": str(TESTS)})
        try:
            probe.wait_heartbeat("association", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
            probe.put(keys.calibration(settings.rig), encode("calibration", calibration_body(rig(2))))
            probe.wait_heartbeat("association", lambda hb: "feedback" in hb, timeout=30)

            def solve(frame):
                done = len(probe.received.get(skel_key, []))
                probe.put(det_key, encode("body_detections", detections(2, frame)))
                body = decode(probe.wait_messages(skel_key, done + 1, timeout=30)[done], "skeletons")
                assert body["frame"] == frame
                return body["people"][0]["joints"][0]

            j = solve(0)                                      # nothing received yet: solved without
            assert j[0] == 0
            probe.put(fb_key, unvalidated(masks(0, x0=30)))  # box runs past the mask's width
            probe.put(fb_key, b"garbage")
            seen = probe.wait_heartbeat("association", lambda hb: hb["rejected"] >= 2, timeout=30)["msgs_in"]
            probe.put(fb_key, encode("feedback_masks", masks(0, tau=128)))
            probe.wait_heartbeat("association", lambda hb: hb["msgs_in"] > seen, timeout=30)
            j = solve(1)                                      # masks of frame 0: used
            assert j[0] == 1 and abs(j[1] - 128 / 255) < 1e-3
            j = solve(5)                                      # only 5-frame-old masks: late, solved without
            assert j[0] == 0
            hb = probe.wait_heartbeat("association", lambda hb: hb["msgs_out"] >= 3, timeout=30)
            assert hb["feedback"] == {"used": 1, "late": 1, "missing": 1, "fallback": 0}
            assert hb["rejected"] == 2 and hb["errors"] == 0
            assert proc.poll() is None
        finally:
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert f"on {fb_key}" in err


def test_replay_waits_for_the_previous_frames_masks(tmp_path):
    """Replay: frame 1 is solved only once frame 0's masks are in (the same result every run,
    however the processes are scheduled); after the end of the detections a frame whose masks
    never come is solved without them."""
    settings = BusSettings(rig="t", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg = {
        "bus": {"rig": settings.rig, "endpoint": settings.endpoint},
        "services": {"association": {"associator": "test_service_association_feedback", "heartbeat_s": 0.2,
                                     "mode": "replay", "feedback": "rendered", "feedback_max_age": 1,
                                     "state_file": "none"}},
    }
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    det_key, skel_key, fb_key = (keys.body_detections(settings.rig), keys.skeletons(settings.rig),
                                 keys.feedback_masks(settings.rig))
    eos_key = keys.end_of_stream(settings.rig)
    with BusProbe(settings) as probe:
        probe.collect(skel_key)
        probe.collect(eos_key)
        proc = start_service("association", cfg_path, env={"PYTHONPATH": str(TESTS)})
        try:
            probe.wait_heartbeat("association", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
            probe.put(keys.calibration(settings.rig), encode("calibration", calibration_body(rig(2))))
            probe.put(det_key, encode("body_detections", detections(2, 0)))
            probe.wait_messages(skel_key, 1, timeout=30)
            probe.put(det_key, encode("body_detections", detections(2, 1)))   # before frame 0's masks
            seen = probe.wait_heartbeat("association", lambda hb: hb["msgs_in"] >= 3, timeout=30)
            assert seen["msgs_out"] == 1                                      # held
            probe.put(fb_key, encode("feedback_masks", masks(0, tau=200)))
            out = probe.wait_messages(skel_key, 2, timeout=30)
            j = decode(out[1], "skeletons")["people"][0]["joints"][0]
            assert j[0] == 1 and abs(j[1] - 200 / 255) < 1e-3                # solved with frame 0's masks
            probe.put(det_key, encode("body_detections", detections(2, 2)))   # frame 1's masks never come
            probe.put(eos_key, encode("end_of_stream", {"source": "replay_source", "stream": det_key, "frames": 3}))
            out = probe.wait_messages(skel_key, 3, timeout=30)
            assert decode(out[2], "skeletons")["people"][0]["joints"][0][0] == 0
            eos = [decode(m, "end_of_stream") for m in probe.wait_messages(eos_key, 2, timeout=30)]
            assert {"source": "association", "stream": skel_key, "frames": 3} in eos
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
