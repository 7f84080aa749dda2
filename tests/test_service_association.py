"""A real association service process: malformed messages are rejected and counted, it keeps serving.

Uses a trivial stand-in Associator defined in this file (the service loads it through its
``associator`` setting), so the test checks the service shell, not the algorithm.
"""

from __future__ import annotations

import json
import signal
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from appliance.bus import keys
from appliance.bus.codec import decode, encode
from appliance.bus.convert import calibration_body
from appliance.bus.session import BusSettings, free_local_port
from appliance.geometry import Camera, CameraGroup
from appliance.service.testing import BusProbe, start_service

TESTS = Path(__file__).resolve().parent


# -- stand-in association library (loaded by the service process via associator = "test_service_association")
@dataclass
class Person3D:
    id: int
    joints: np.ndarray


class AssociationConfig:
    def __init__(self, table: dict):
        self.table = table

    @classmethod
    def from_dict(cls, d: dict) -> "AssociationConfig":
        return cls(dict(d))


class Associator:
    """One person per frame: joint j at (number of views, j, mean score)."""

    def __init__(self, cameras, config=None):
        self.cameras = cameras

    def step(self, frame, visibility=None):
        joints = np.zeros((25, 4))
        for j in range(25):
            scores = [v.joints[j][:, 2].mean() for v in frame if len(v.joints[j])]
            joints[j] = [len(frame), j, float(np.mean(scores)) if scores else 0.0, 1.0 if scores else 0.0]
        return [Person3D(7, joints)]


def rig(n: int = 2) -> CameraGroup:
    cams = []
    for i in range(n):
        K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        cams.append(Camera(str(i), K, np.eye(3), np.array([i * 0.5, 0, 3.0]), 640, 480))
    return CameraGroup(cams)


def detections(n_views: int, frame: int = 0) -> dict:
    views = []
    for v in range(n_views):
        joints = [np.array([[100.0 + j, 200.0, 0.5]]) for j in range(25)]
        pafs = [np.ones((1, 1)) for _ in range(26)]
        views.append({"camera": str(v), "joints": joints, "pafs": pafs})
    return {"frame": frame, "seq": frame, "timestamp_ns": 1, "views": views}


def test_association_service_rejects_bad_messages_and_keeps_serving(tmp_path):
    settings = BusSettings(rig="t", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg = {
        "bus": {"rig": settings.rig, "endpoint": settings.endpoint},
        "services": {"association": {"associator": "test_service_association", "queue_size": 50, "heartbeat_s": 0.2}},
        "association": {"anything": 1},
    }
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    det_key = keys.body_detections(settings.rig)
    skel_key = keys.skeletons(settings.rig)
    with BusProbe(settings) as probe:
        probe.collect(skel_key)
        proc = start_service("association", cfg_path, env={"PYTHONPATH": str(TESTS)})
        try:
            probe.wait_heartbeat("association", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
            probe.put(keys.calibration(settings.rig), encode("calibration", calibration_body(rig(2))))
            valid = encode("body_detections", detections(2))
            env = msgpack.unpackb(valid, raw=False)
            env["v"] = 99
            wrong_version = msgpack.packb(env, use_bin_type=True)
            bad = [
                b"\x00\x01 not msgpack",
                valid[: len(valid) // 2],  # truncated
                wrong_version,
                encode("heartbeat", {"service": "x", "pid": 1, "state": "ready", "mode": "live", "uptime_s": 0.0,
                                     "msgs_in": 0, "msgs_out": 0, "dropped": 0, "rejected": 0, "errors": 0,
                                     "latency_ms": 0.0, "latency_ms_max": 0.0, "fps": 0.0, "last_error": ""}),
                encode("body_detections", detections(3)),  # 3 views, the rig has 2
            ]
            for payload in bad:
                probe.put(det_key, payload)
            hb = probe.wait_heartbeat("association", lambda hb: hb["rejected"] >= len(bad), timeout=30)
            assert hb["rejected"] == len(bad)
            assert hb["msgs_out"] == 0
            assert proc.poll() is None, "the service died from a bad message"

            probe.put(det_key, valid)
            (out,) = probe.wait_messages(skel_key, 1, timeout=30)
            body = decode(out, "skeletons")
            assert body["frame"] == 0
            (person,) = body["people"]
            assert person["id"] == 7
            np.testing.assert_allclose(person["joints"][:, 0], 2.0)  # 2 views reached the Associator
            np.testing.assert_allclose(person["joints"][:, 1], np.arange(25))
            hb = probe.wait_heartbeat("association", lambda hb: hb["msgs_out"] >= 1, timeout=30)
            assert hb["rejected"] == len(bad) and hb["errors"] == 0
            assert "association" in hb["service"]
        finally:
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert f"rejected message #1 on {det_key}" in err
        assert "schema version 99" in err
