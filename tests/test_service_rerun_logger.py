"""A real rerun_logger process: camera frames become images (blank ones skipped, bad ones
rejected), skeletons are reprojected into each view, labels say "person N", fitted bodies
(smplx stream) become meshes, the layout is saved."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from appliance.bus import keys
from appliance.bus.codec import encode
from appliance.bus.convert import calibration_body
from appliance.bus.session import BusSettings, free_local_port
from appliance.geometry import Camera, CameraGroup
from appliance.service.testing import BusProbe, start_service

RERUN = Path(sys.executable).with_name("rerun")


def _rig() -> CameraGroup:
    K = np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]])
    return CameraGroup([Camera(str(i), K, np.eye(3), np.array([0.4 * i, -1.0, 3.0]), 320, 240) for i in range(2)])


def _frame(camera: str, seq: int, image: np.ndarray) -> dict:
    return {"camera": camera, "seq": seq, "t_trigger_ns": seq, "t_host_ns": seq, "encoding": "rgb8", "image": image}


def _smplx_message(rig: str) -> dict:
    """One anny-backend smplx message: person 7 standing at (0, 0, 1) in the rest pose."""
    f2, f4 = np.float16, np.float32
    person = {"id": 7, "transl": np.array([0.0, 0.0, 1.0], f4), "global_orient": np.zeros(3, f4),
              "body_pose": np.zeros((21, 3), f2), "jaw_pose": np.zeros(3, f2), "leye_pose": np.zeros(3, f2),
              "reye_pose": np.zeros(3, f2), "left_hand_pose": np.zeros((15, 3), f2),
              "right_hand_pose": np.zeros((15, 3), f2), "shape": np.full(6, 0.5, f2),
              "expression": np.zeros(52, f2), "confidence": np.ones(4, f2)}
    return {"frame": 0, "timestamp_ns": 0, "publish_ns": 0, "rig": rig, "backend": "anny",
            "shape_labels": "anny_phenotype", "expression_labels": "arkit52", "people": [person]}


def test_rerun_logger_logs_frames_reprojected_skeletons_and_labels(tmp_path):
    settings = BusSettings(rig="t", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    rrd = tmp_path / "t.rrd"
    cfg = {"bus": {"rig": settings.rig, "endpoint": settings.endpoint, "shm": False},
           "services": {"rerun_logger": {"rrd": str(rrd), "heartbeat_s": 0.2}}}
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    rig = settings.rig
    rng = np.random.default_rng(0)
    joints = np.hstack([rng.normal(0, 0.3, (25, 3)) + [0, 0, 1.0], np.ones((25, 1))])
    with BusProbe(settings) as probe:
        proc = start_service("rerun_logger", cfg_path)
        try:
            probe.wait_heartbeat("rerun_logger", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
            # the camera-frame session subscribes too: wait until both keys have a subscriber
            # (a fixed sleep lost the frames on a loaded machine)
            for key in (keys.camera_frame(rig, "1"), keys.smplx(rig)):
                pub = probe.session.declare_publisher(key)
                probe.wait(lambda p=pub: p.matching_status.matching, 60, f"a subscriber of {key}")
                pub.undeclare()
            probe.put(keys.calibration(rig), encode("calibration", calibration_body(_rig())))
            image = (rng.random((240, 320, 3)) * 255).astype(np.uint8)
            probe.put(keys.camera_frame(rig, "0"), encode("camera_frame", _frame("0", 0, image)))
            probe.put(keys.camera_frame(rig, "1"), encode("camera_frame", _frame("1", 0, np.full((240, 320, 3), 128, np.uint8))))
            probe.put(keys.camera_frame(rig, "1"), b"\x00 not a camera frame")
            probe.put(keys.skeletons(rig), encode("skeletons", {"frame": 0, "timestamp_ns": 0,
                                                                "people": [{"id": 7, "joints": joints}]}))
            probe.put(keys.hand_associations(rig), encode("hand_associations", {"frame": 0, "timestamp_ns": 0, "hands": [
                {"id": 7, "side": "left", "views": [{"camera": "0", "box": np.array([10.0, 10, 40, 40]),
                                                    "keypoints": rng.random((21, 3)) * 30, "zeta": 0.9, "xi": 0.6}]}]}))
            probe.put(keys.smplx(rig), encode("smplx", _smplx_message(rig)))
            probe.wait_heartbeat("rerun_logger", lambda hb: hb["msgs_in"] >= 4 and hb["rejected"] >= 1, timeout=60)
            time.sleep(0.5)
        finally:
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "rejected camera frame" in err
    res = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    printed = subprocess.run([str(RERUN), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120).stdout
    lines = printed.splitlines()

    def has(entity, archetype):
        return any(f"- {entity} -" in line and archetype in line for line in lines)

    assert has("/world/cams/0/image", "EncodedImage")
    assert not has("/world/cams/1/image", "EncodedImage"), "a blank (uniform) frame was logged"
    assert has("/world/cams/0/skeletons", "LineStrips2D") and has("/world/cams/1/skeletons", "LineStrips2D")
    assert has("/viewport", "ViewportBlueprint")
    assert has("/world/fitted/person_7", "Mesh3D"), "the fitted body was not logged as a mesh"
    verbose = subprocess.run([str(RERUN), "rrd", "print", "-vvv", str(rrd)], capture_output=True, text=True,
                             timeout=120).stdout
    assert "person 7 left hand (zeta+xi 1.50)" in verbose
    assert "[person 7]" in verbose
    assert "index_name: capture_time" in verbose and "index_name: frame" in verbose   # both timelines


def test_the_body_model_is_built_before_the_stream_when_a_fitting_service_runs(tmp_path):
    from services.rerun_logger import RerunLogger

    rrd = str(tmp_path / "x.rrd")
    alone = RerunLogger({"services": {"rerun_logger": {"rrd": rrd}}}, "rerun_logger")
    alone.ensure_prepared()
    assert alone._posers == {}  # no fitting in the config: no smplx stream to pose
    with_fit = RerunLogger({"services": {"fit": {"module": "fitting"}, "rerun_logger": {"rrd": rrd}}}, "rerun_logger")
    with_fit.ensure_prepared()
    assert with_fit._posers["anny"] is not None  # not at the first smplx message, mid-stream
    no_meshes = RerunLogger({"services": {"fitting": {}, "rerun_logger": {"rrd": rrd, "log_meshes": False}}},
                            "rerun_logger")
    no_meshes.ensure_prepared()
    assert no_meshes._posers == {}
