"""appliance.viz.rerun_log writes a valid .rrd (checked with `rerun rrd verify`) with the documented entities."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from appliance.datasets.detections import ViewDetections
from appliance.geometry import Camera, CameraGroup
from appliance.viz.rerun_log import BONES, RerunLog, track_color

RERUN = Path(sys.executable).with_name("rerun")


def test_rrd_file_verifies_and_has_rig_detections_and_skeletons(tmp_path):
    cams = CameraGroup(
        [Camera(str(i), np.diag([600.0, 600.0, 1.0]) + np.array([[0, 0, 320], [0, 0, 240], [0, 0, 0]]),
                np.eye(3), np.array([0.3 * i, 0.0, 4.0]), 640, 480) for i in range(2)]
    )
    rrd = tmp_path / "t.rrd"
    log = RerunLog(rrd_path=rrd)
    log.log_rig(cams)
    rng = np.random.default_rng(0)
    for f in range(3):
        log.set_frame(f)
        for cam in cams:
            view = ViewDetections([rng.random((2, 3)) * [640, 480, 1] for _ in range(25)],
                                  [rng.random((2, 2)) for _ in range(26)])
            if cam.name == "0":
                log.log_detections(cam.name, view)
            else:
                log.log_detections(cam.name, view, [np.array([1, -1]) if j % 2 else np.array([4, 1]) for j in range(25)])
        joints = np.hstack([rng.random((25, 3)), np.ones((25, 1))])
        joints[5] = [np.nan, np.nan, np.nan, 0.0]
        log.log_skeletons([(1, joints), (4, joints + [1, 0, 0, 0])])
        box = np.array([10.0, 20.0, 60.0, 70.0])
        log.log_parts("hands", cams.names, [(1, "0", "1 L 1.80", box, rng.random((21, 3)) * 50)])
        log.log_parts("faces", cams.names, [(4, "1", "4", box, rng.random((68, 3)) * 50)] if f else [])
    log.log_skeletons([])  # a frame with nobody is fine
    log.close()
    res = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    printed = subprocess.run([str(RERUN), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120).stdout
    for entity, archetype in [
        ("/world/cams/0", "Pinhole"),
        ("/world/cams/1", "Transform3D"),
        ("/world/cams/1/detections", "Points2D"),
        ("/world/cams/0/detections", "Points2D"),
        ("/world/cams/1/bones", "LineStrips2D"),
        ("/world/skeletons/joints", "Points3D"),
        ("/world/skeletons/bones", "LineStrips3D"),
        ("/world", "AnnotationContext"),
        ("/world/cams/0/hands", "Boxes2D"),
        ("/world/cams/0/hand_keypoints", "Points2D"),
        ("/world/cams/1/faces", "Boxes2D"),
        ("/world/cams/1/face_landmarks", "Points2D"),
    ]:
        assert any(f"- {entity} -" in line and archetype in line for line in printed.splitlines()), (entity, archetype)


def test_track_colours_are_stable_and_distinct():
    assert track_color(3) == track_color(3)
    assert len({track_color(i) for i in range(10)}) == 10
    assert len(BONES) == 24 and all(0 <= a < 25 and 0 <= b < 25 for a, b in BONES)
