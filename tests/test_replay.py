"""`appliance replay`: the multi-process pipeline over a 4D Association dataset.

A tiny synthetic dataset (written in the 4DA layout in tmp) goes through a stand-in
Associator defined here (top candidate per joint, triangulated), loaded by the association
service through ``[services.association] associator = "test_replay"``. Corrupt files must stop
the replay with a message naming the file. The first 30 Shelf frames go through the real
library Associator and a rerun recording checked with ``rerun rrd verify``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from appliance.datasets.detections import ViewDetections, write_detection_file
from appliance.geometry import Camera, CameraGroup
from appliance.skeletons import body25

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
RERUN = Path(sys.executable).with_name("rerun")


# -- stand-in association library ------------------------------------------------------------
@dataclass
class Person3D:
    id: int
    joints: np.ndarray


class AssociationConfig:
    @classmethod
    def from_dict(cls, d):
        return cls()


class Associator:
    """One person (id 3): the best candidate of each joint, triangulated over all views."""

    def __init__(self, cameras, config=None):
        self.cameras = cameras

    def step(self, frame, visibility=None):
        pts = np.full((len(self.cameras), 25, 2), np.nan)
        w = np.zeros((len(self.cameras), 25))
        for c, view in enumerate(frame):
            for j, cand in enumerate(view.joints):
                if len(cand):
                    i = int(np.argmax(cand[:, 2]))
                    pts[c, j], w[c, j] = cand[i, :2], 1.0
        X = self.cameras.triangulate(pts, w)
        conf = np.isfinite(X[:, 0]).astype(float)
        return [Person3D(3, np.hstack([X, conf[:, None]]))]


class FlakyAssociator(Associator):
    """Fails on frame 4 (a bug in the library must not silently lose a frame)."""

    calls = 0

    def step(self, frame, visibility=None):
        FlakyAssociator.calls += 1
        if FlakyAssociator.calls == 5:
            raise RuntimeError("stand-in failure")
        return super().step(frame, visibility)


# -- a tiny 4DA dataset ------------------------------------------------------------------------
def look_at(center, target=np.array([0.0, 0.0, 1.0])):
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def make_dataset(root: Path, n_frames: int = 12, width: int = 800, height: int = 600) -> np.ndarray:
    """Write calibration.json + detection/<cam>.txt for 3 cameras; returns truth (F, 25, 3) metres."""
    cams = []
    for i, ang in enumerate((0.0, 2.1, 4.2)):
        R, t = look_at(np.array([4 * np.cos(ang), 4 * np.sin(ang), 2.0]))
        K = np.array([[700.0, 0, width / 2], [0, 700.0, height / 2], [0, 0, 1]])
        cams.append(Camera(str(i), K, R, t, width, height))
    rig = CameraGroup(cams)
    (root / "detection").mkdir(parents=True)
    rig.save(root / "calibration.json")
    rng = np.random.default_rng(1)
    base = rng.uniform(-0.3, 0.3, (25, 3)) + [0.0, 0.0, 1.0]
    truth = np.stack([base + [0.02 * f, 0.0, 0.0] for f in range(n_frames)])
    for cam in rig:
        frames = []
        for f in range(n_frames):
            uv = cam.project(truth[f])
            joints = [np.array([[uv[j, 0], uv[j, 1], 0.9]]) for j in range(25)]
            pafs = [np.ones((1, 1)) for _ in body25.PAF_PAIRS]
            frames.append(ViewDetections(joints, pafs))
        write_detection_file(root / "detection" / f"{cam.name}.txt", frames, width, height)
    return truth


def replay(args, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(TESTS))
    return subprocess.run(
        [sys.executable, "-m", "appliance.cli", "replay", *map(str, args)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout,
    )


@pytest.fixture
def standin_config(tmp_path):
    p = tmp_path / "standin.toml"
    p.write_text('[services.association]\nassociator = "test_replay"\n')
    return p


def read_jsonl(path: Path):
    lines = path.read_text().splitlines()
    return json.loads(lines[0]), [json.loads(s) for s in lines[1:]]


def test_replay_small_dataset_writes_every_frame_in_order(tmp_path, standin_config):
    truth = make_dataset(tmp_path / "ds")
    out = tmp_path / "out.jsonl"
    res = replay(["--dataset", tmp_path / "ds", "--out", out, "--config", standin_config])
    assert res.returncode == 0, res.stderr
    header, frames = read_jsonl(out)
    assert header == {"joint_names": list(body25.JOINT_NAMES)}
    assert [r["frame"] for r in frames] == list(range(len(truth)))
    for rec, X in zip(frames, truth):
        (person,) = rec["people"]
        assert person["id"] == 3
        joints = np.array(person["joints"])
        assert joints.shape == (25, 4)
        np.testing.assert_allclose(joints[:, :3], X, atol=0.005)  # metres, dataset world frame
        np.testing.assert_allclose(joints[:, 3], 1.0)


def test_replay_max_frames(tmp_path, standin_config):
    make_dataset(tmp_path / "ds")
    out = tmp_path / "out.jsonl"
    res = replay(["--dataset", tmp_path / "ds", "--out", out, "--config", standin_config, "--max-frames", 5])
    assert res.returncode == 0, res.stderr
    assert [r["frame"] for r in read_jsonl(out)[1]] == [0, 1, 2, 3, 4]


def test_lost_frame_fails_the_replay(tmp_path):
    make_dataset(tmp_path / "ds", n_frames=8)
    cfg = tmp_path / "flaky.toml"
    cfg.write_text('[services.association]\nassociator = "test_replay:FlakyAssociator"\n')
    res = replay(["--dataset", tmp_path / "ds", "--out", tmp_path / "o.jsonl", "--config", cfg], timeout=120)
    assert res.returncode != 0
    assert "stand-in failure" in res.stderr and "only 7 of 8 frames" in res.stderr


def test_truncated_detection_file_fails_naming_it(tmp_path, standin_config):
    make_dataset(tmp_path / "ds")
    bad = tmp_path / "ds" / "detection" / "1.txt"
    text = bad.read_text()
    bad.write_text(text[: len(text) // 2])
    res = replay(["--dataset", tmp_path / "ds", "--out", tmp_path / "o.jsonl", "--config", standin_config], timeout=120)
    assert res.returncode != 0
    assert str(bad) in res.stderr and "truncated" in res.stderr


def test_corrupt_calibration_fails_naming_it(tmp_path, standin_config):
    make_dataset(tmp_path / "ds")
    calib = tmp_path / "ds" / "calibration.json"
    calib.write_text(calib.read_text()[:-40])
    res = replay(["--dataset", tmp_path / "ds", "--out", tmp_path / "o.jsonl", "--config", standin_config], timeout=120)
    assert res.returncode != 0
    assert str(calib) in res.stderr


def test_missing_dataset_fails(tmp_path, standin_config):
    res = replay(["--dataset", tmp_path / "nope", "--out", tmp_path / "o.jsonl", "--config", standin_config], timeout=120)
    assert res.returncode != 0
    assert "nope" in res.stderr and "not found" in res.stderr


def test_replay_shelf_30_frames_with_rerun_recording(tmp_path, shelf_dir):
    out, rrd = tmp_path / "shelf.jsonl", tmp_path / "shelf.rrd"
    res = replay(["--dataset", shelf_dir, "--out", out, "--rrd", rrd, "--max-frames", 30])
    assert res.returncode == 0, res.stderr
    header, frames = read_jsonl(out)
    assert len(header["joint_names"]) == 25
    assert [r["frame"] for r in frames] == list(range(30))
    counts = [len(r["people"]) for r in frames]
    # Shelf test frames show 2-4 actors (the tracker may need a frame or two to start tracks)
    assert sum(2 <= c <= 5 for c in counts) >= 25, counts
    for rec in frames:
        for person in rec["people"]:
            assert isinstance(person["id"], int) and len(person["joints"]) == 25
            pts = np.array([j[:3] for j in person["joints"] if j is not None])
            assert len(pts) >= 8
            assert np.all(np.abs(pts[:, :2]) < 6) and np.all((pts[:, 2] > -0.3) & (pts[:, 2] < 2.5))  # in the room
    assert rrd.stat().st_size > 10_000
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_demo_writes_jsonl_rrd_and_summary(tmp_path, shelf_dir):
    res = subprocess.run(
        [sys.executable, "-m", "appliance.cli", "demo", "--scene", "shelf", "--out", str(tmp_path), "--max-frames", "20", "--json"],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["scene"] == "shelf" and summary["frames"] == 20
    assert (tmp_path / "shelf.jsonl").exists() and (tmp_path / "shelf.rrd").stat().st_size > 0
    assert summary["people_per_frame"]["max"] >= 2 and summary["num_tracks"] >= 2
    assert summary["track_ids"] == sorted(summary["track_ids"])
    assert 0 < summary["pcp"]["average"] <= 100
