"""appliance.viz.rerun_log writes a valid .rrd (checked with `rerun rrd verify`) with the
documented entities, a saved layout, joint names on hover and no line joining two people."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from appliance.datasets.detections import ViewDetections
from appliance.geometry import Camera, CameraGroup
from appliance.skeletons import body25
from appliance.viz.rerun_log import BONES, CLASS_BODY25, RerunLog, person_label, track_color

RERUN = Path(sys.executable).with_name("rerun")


def _rig(n=2):
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    return CameraGroup([Camera(str(i), K, np.eye(3), np.array([0.3 * i, 0.0, 4.0]), 640, 480) for i in range(n)])


class _Capture:
    """Wraps a RecordingStream and keeps what was logged: [(path, archetype, static)]."""

    def __init__(self, rec):
        self._rec, self.logged = rec, []

    def log(self, path, arch, static=False):
        self.logged.append((path, arch, static))
        self._rec.log(path, arch, static=static)

    def __getattr__(self, name):
        return getattr(self._rec, name)

    def last(self, path):
        return [a for p, a, _ in self.logged if p == path][-1]


def _values(batch):
    return batch.as_arrow_array().to_pylist()


def test_rrd_file_verifies_and_has_rig_frames_detections_skeletons_meshes_and_layout(tmp_path):
    cams = _rig()
    rrd = tmp_path / "t.rrd"
    log = RerunLog(rrd_path=rrd)
    log.log_rig(cams)
    rng = np.random.default_rng(0)
    faces = np.array([[0, 1, 2], [0, 2, 3], [1, 2, 3]])
    for f in range(3):
        log.set_frame(f)
        for cam in cams:
            view = ViewDetections([rng.random((2, 3)) * [640, 480, 1] for _ in range(25)],
                                  [rng.random((2, 2)) for _ in range(26)])
            if cam.name == "0":
                log.log_detections(cam.name, view)
            else:
                log.log_detections(cam.name, view, [np.array([1, -1]) if j % 2 else np.array([4, 1]) for j in range(25)])
            log.log_image(cam.name, _jpeg(rng))
        joints = np.hstack([rng.random((25, 3)), np.ones((25, 1))])
        joints[5] = [np.nan, np.nan, np.nan, 0.0]
        log.log_skeletons([(1, joints), (4, joints + [1, 0, 0, 0])])
        box = np.array([10.0, 20.0, 60.0, 70.0])
        log.log_parts("hands", cams.names, [(1, "0", "person 1 left hand", box, rng.random((21, 3)) * 50)])
        log.log_parts("faces", cams.names, [(4, "1", "person 4 face", box, rng.random((68, 3)) * 50)] if f else [])
        log.log_meshes([(1, rng.random((4, 3))), (4, rng.random((4, 3)))][: 2 - (f == 2)], faces)
    log.log_skeletons([])  # a frame with nobody is fine
    log.close()
    res = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    printed = subprocess.run([str(RERUN), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120).stdout
    for entity, archetype in [
        ("/world/cams/0", "Pinhole"),
        ("/world/cams/1", "Transform3D"),
        ("/world/cams/0/image", "EncodedImage"),
        ("/world/cams/1/detections", "Points2D"),
        ("/world/cams/0/detections", "Points2D"),
        ("/world/cams/1/skeletons", "LineStrips2D"),
        ("/world/cams/1/people", "Points2D"),
        ("/world/skeletons/joints", "Points3D"),
        ("/world/skeletons/bones", "LineStrips3D"),
        ("/world/skeletons/people", "Points3D"),
        ("/world", "AnnotationContext"),
        ("/world/cams/0/hands", "Boxes2D"),
        ("/world/cams/0/hand_keypoints", "Points2D"),
        ("/world/cams/1/faces", "Boxes2D"),
        ("/world/cams/1/face_landmarks", "Points2D"),
        ("/world/fitted/person_1", "Mesh3D"),
        ("/world/fitted/person_4", "Clear"),
        # the layout travels with the recording
        ("/viewport", "ViewportBlueprint"),
    ]:
        assert any(f"- {entity} -" in line and archetype in line for line in printed.splitlines()), (entity, archetype)
    verbose = subprocess.run([str(RERUN), "rrd", "print", "-vvv", str(rrd)], capture_output=True, text=True,
                             timeout=120).stdout
    assert "[camera 0]" in verbose and "[camera 1]" in verbose and "[3D]" in verbose


def _jpeg(rng):
    import cv2

    ok, buf = cv2.imencode(".jpg", (rng.random((48, 64, 3)) * 255).astype(np.uint8))
    assert ok
    return buf


def test_joint_names_on_hover_and_no_keypoint_connections():
    log = RerunLog(rrd_path=None)
    cap = log.rec = _Capture(log.rec)
    log._log_annotation()
    classes = _values(cap.last("world").context)[0]
    assert {c["class_id"] for c in classes} == {1, 2, 3}
    for c in classes:
        d = c["class_description"]
        assert d["keypoint_connections"] == [], "keypoint connections would join candidates of different people"
        assert len(d["keypoint_annotations"]) in (25, 21, 68)
    body = next(c for c in classes if c["class_id"] == CLASS_BODY25)["class_description"]
    assert [a["label"] for a in body["keypoint_annotations"]] == list(body25.JOINT_NAMES)
    # candidates carry their joint's keypoint id
    view = ViewDetections([np.array([[10.0 + j, 20.0, 0.9]] * (j % 3)).reshape(-1, 3) for j in range(25)],
                          [np.zeros((0, 0))] * 26)
    log.log_detections("0", view)
    pts = cap.last("world/cams/0/detections")
    want = [j for j in range(25) for _ in range(j % 3)]
    assert _values(pts.keypoint_ids) == want and set(_values(pts.class_ids)) == {CLASS_BODY25}
    log.close()


def test_reprojected_skeletons_join_only_one_persons_joints():
    cams = _rig(1)
    cam = cams.cameras[0]
    log = RerunLog(rrd_path=None, blueprint=False)
    cap = log.rec = _Capture(log.rec)
    log.log_rig(cams)
    rng = np.random.default_rng(3)
    people = []
    for pid, dx in ((2, -0.6), (7, 0.6)):
        j = np.hstack([rng.normal(0, 0.2, (25, 3)) + [dx, 0, 0], np.ones((25, 1))])
        people.append((pid, j))
    people[1][1][4] = [np.nan, np.nan, np.nan, 0.0]  # a missing wrist: its bone is not drawn
    log.log_skeletons(people)
    strips = np.array(_values(cap.last("world/cams/0/skeletons").strips))
    colors = _values(cap.last("world/cams/0/skeletons").colors)
    proj = {pid: cam.project(j[:, :3]) for pid, j in people}
    owners = []
    for strip in strips:
        who = [pid for pid, uv in proj.items()
               if any(np.allclose(strip, uv[[a, b]], atol=1e-3) for a, b in BONES)]
        assert len(who) == 1, "a 2D line joins joints of different people"
        owners.append(who[0])
    assert owners.count(2) == len(BONES) and owners.count(7) == len(BONES) - sum(4 in bone for bone in BONES)
    packed = {pid: (r << 24) | (g << 16) | (b << 8) | 255 for pid, (r, g, b) in ((p, track_color(p)) for p in (2, 7))}
    assert colors == [packed[o] for o in owners]
    labels = _values(cap.last("world/cams/0/people").labels)
    assert labels == ["person 2", "person 7"] == [person_label(2), person_label(7)]
    assert _values(cap.last("world/skeletons/people").labels) == ["person 2", "person 7"]
    log.close()


def test_meshes_are_decimated_static_triangles_and_cleared_when_gone():
    log = RerunLog(rrd_path=None, blueprint=False)
    cap = log.rec = _Capture(log.rec)
    g = np.linspace(0, 1, 21)
    x, y = np.meshgrid(g, g)
    verts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    idx = np.arange(x.size).reshape(21, 21)
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    for f in range(3):
        log.set_frame(f)
        log.log_meshes([(5, verts + f), (6, verts - f)][: 1 if f == 2 else 2], faces, decimate_m=0.12)
    static = [(p, a) for p, a, s in cap.logged if s and p.startswith("world/fitted")]
    assert [p for p, _ in static] == ["world/fitted/person_5", "world/fitted/person_6"]  # triangles once
    frames = [a for p, a, s in cap.logged if not s and p == "world/fitted/person_5"]
    assert len(frames) == 3
    n = len(_values(frames[0].vertex_positions))
    assert 0 < n < len(verts) / 4, "decimation keeps a fraction of the vertices"
    tri = np.array(_values(static[0][1].triangle_indices))
    assert tri.max() < n
    normals = np.array(_values(frames[0].vertex_normals))
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-5)  # a flat sheet in z = 0
    cleared = [p for p, a, s in cap.logged if type(a).__name__ == "Clear"]
    assert cleared == ["world/fitted/person_6"]
    # the kept vertices posed alone (the rerun logger poses only those) log the same mesh
    keep, tri2 = log.mesh_topology(faces, 0.12)
    log.log_meshes([(5, (verts + 2)[keep])], faces, decimate_m=0.12, kept=True)
    last = [a for p, a, s in cap.logged if not s and p == "world/fitted/person_5"][-1]
    np.testing.assert_array_equal(_values(last.vertex_positions), _values(frames[2].vertex_positions))
    assert tri2 is not None and len(keep) == n
    log.close()


def test_track_colours_are_stable_and_distinct():
    assert track_color(3) == track_color(3)
    assert len({track_color(i) for i in range(10)}) == 10
    assert len(BONES) == 24 and all(0 <= a < 25 and 0 <= b < 25 for a, b in BONES)


def test_bench_rerun_times_each_message_type_of_a_recording(tmp_path, capsys):
    import json
    import sys
    import time as _time

    sys.path.insert(0, str(Path(__file__).parent))
    from _stream_people import smplx_message, stream_people

    from appliance.bus.codec import encode
    from appliance.bus.recording import write_record
    from appliance.cli import main
    from appliance.fitting.posing import Poser

    layout = Poser().layout
    people = stream_people(layout, frames=4)
    rec = tmp_path / "rec.msgpack"
    with rec.open("wb") as fh:
        for k, p in enumerate(people):
            write_record(fh, "k", "smplx", _time.time_ns(), encode("smplx", smplx_message([p], frame=k)))
            joints = np.hstack([np.random.default_rng(k).normal(0, 1, (25, 3)), np.ones((25, 1))])
            write_record(fh, "k", "skeletons", _time.time_ns(),
                         encode("skeletons", {"frame": k, "timestamp_ns": 1, "people": [{"id": 1, "joints": joints}]}))
    assert main(["bench", "rerun", "--recording", str(rec), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {k: v["count"] for k, v in out["messages"].items()} == {"skeletons": 4, "smplx": 4}
    assert all(v["cpu_ms_mean"] > 0 for v in out["messages"].values()) and out["cpu_s"] > 0
