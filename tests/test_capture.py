"""Capture: OpenCV sources on video files (the V4L2 code path without a device), trigger
sequence numbers, and the grabber service (frames, end of stream, a dead camera)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from appliance.bus.codec import decode, encode
from appliance.capture.opencv_source import CaptureError, OpenCVSource
from appliance.capture.trigger import TriggerClock

N = 6
COLORS = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (0, 255, 255), (255, 0, 255)]  # RGB


@pytest.fixture
def video(tmp_path):
    """An MJPG AVI of N frames 64 x 48: frame k is a flat RGB colour COLORS[k]."""
    path = tmp_path / "cam.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    assert w.isOpened()
    for rgb in COLORS:
        w.write(np.full((48, 64, 3), rgb[::-1], np.uint8))        # OpenCV writes BGR
    w.release()
    return path


def test_file_source_reads_rgb_frames_then_ends(video):
    src = OpenCVSource(str(video))
    assert not src.is_device
    src.open()
    assert src.file_fps() == pytest.approx(25.0)
    for rgb in COLORS:
        img = src.read()
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        np.testing.assert_allclose(img.reshape(-1, 3).mean(axis=0), rgb, atol=12)
    assert src.read() is None
    src.close()
    with pytest.raises(CaptureError, match="not open"):
        src.read()


def test_missing_sources_are_named():
    with pytest.raises(CaptureError, match="nope.avi: cannot open the video"):
        OpenCVSource("/tmp/nope.avi").open()
    dev = OpenCVSource("/dev/video57")
    assert dev.is_device and dev.device_index == 57 and OpenCVSource("3").device_index == 3
    with pytest.raises(CaptureError, match="/dev/video57: cannot open the V4L2 device"):
        dev.open()


def test_trigger_clock_gives_two_cameras_the_same_seq():
    period = 1e9 / 30
    rng = np.random.default_rng(0)
    phase = 0.37 * period
    a, b = TriggerClock(30.0, latency_ns=5_000_000), TriggerClock(30.0, latency_ns=9_000_000)
    seqs_a, seqs_b = [], []
    for k in range(1000, 1060):
        t = k * period + phase
        seqs_a.append(a.stamp(int(t + 5e6 + rng.normal(0, 2e6)))[0])
        seqs_b.append(b.stamp(int(t + 9e6 + rng.normal(0, 2e6)))[0])
    assert seqs_a == seqs_b
    assert np.all(np.diff(seqs_a) == 1)
    seq, t_trig = a.stamp(int(1100 * period + phase + 5e6))
    assert abs(t_trig - (1100 * period + phase)) < 3e6 and seq == seqs_a[0] + 100
    with pytest.raises(ValueError):
        TriggerClock(0.0)


class _Capture:
    def __init__(self, type_name):
        self.type_name, self.bodies, self.key = type_name, [], f"test/{type_name}"

    def put(self, body):
        self.bodies.append(decode(encode(self.type_name, body), self.type_name))


def _grabber(source, mode="replay", **extra):
    from services.grabber import Grabber

    g = Grabber({"mode": mode, "services": {"g": {"module": "grabber", "camera": "c0", "source": str(source),
                                                  "reopen_s": 0.0, **extra}}}, "g")
    g.pub, g.pub_eos = _Capture("camera_frame"), _Capture("end_of_stream")
    g._phase = "publishing"
    return g


def test_grabber_replays_a_file_losslessly_then_ends(video):
    g = _grabber(video, fps=30.0)
    for _ in range(N + 3):
        g.tick()
    frames = g.pub.bodies
    assert [f["seq"] for f in frames] == list(range(N))
    assert [f["t_trigger_ns"] for f in frames] == [k * round(1e9 / 30) for k in range(N)]
    assert all(f["camera"] == "c0" and f["encoding"] == "rgb8" and f["image"].shape == (48, 64, 3) for f in frames)
    np.testing.assert_allclose(frames[2]["image"].reshape(-1, 3).mean(axis=0), COLORS[2], atol=12)
    assert g.pub_eos.bodies == [{"source": "g", "stream": g.pub.key, "frames": N}]


def test_a_dead_camera_is_reported_and_retried_without_dying():
    g = _grabber("/dev/video57", mode="live")
    for _ in range(3):
        assert g.tick() is False
    assert g.errors == 3 and "cannot open the V4L2 device" in g.last_error
    assert g.pub.bodies == [] and not g.stopping


def test_grabber_settings_are_checked(video):
    from appliance.errors import ConfigError

    with pytest.raises(ConfigError, match="camera and source"):
        _grabber("")
    with pytest.raises(ConfigError, match="replay mode needs a video file"):
        _grabber("/dev/video0")


def test_a_file_plays_as_a_live_camera_on_the_trigger_grid(video):
    g = _grabber(video, mode="live", fps=200.0)
    g._ensure_open()
    for _ in range(500):
        g.tick()
        if len(g.pub.bodies) >= N + 4:
            break
    seqs = [f["seq"] for f in g.pub.bodies]
    assert len(seqs) >= N + 4 and np.all(np.diff(seqs) >= 1)          # looped past the end
    period = round(1e9 / 200)
    assert all(f["t_trigger_ns"] == f["seq"] * period for f in g.pub.bodies)
    np.testing.assert_allclose(g.pub.bodies[N]["image"].reshape(-1, 3).mean(axis=0), COLORS[0], atol=12)


def test_source_kinds_from_the_camera_table_settings(video):
    """``source = "video"`` / ``"v4l2"`` with ``address`` (the rig table's form) take the same
    OpenCV code path as the older ``source = PATH``."""
    from appliance.errors import ConfigError

    g = _grabber("video", address=str(video), fps=30.0)
    assert g.kind == "video" and g.source.uri == str(video)
    for _ in range(N + 2):
        g.tick()
    assert [f["seq"] for f in g.pub.bodies] == list(range(N))
    dev = _grabber("v4l2", mode="live", address="/dev/video57")
    assert dev.kind == "v4l2" and dev.source.is_device
    assert dev.tick() is False and "cannot open the V4L2 device" in dev.last_error
    with pytest.raises(ConfigError, match="is not a V4L2 device"):
        _grabber("v4l2", mode="live", address=str(video))
