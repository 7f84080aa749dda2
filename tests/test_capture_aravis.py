"""Aravis (GigE Vision) path against Aravis's own fake camera on 127.0.0.1: settings from the
config applied and read back, frames with device timestamps, software trigger, and a camera
killed mid-stream and started again (the grabber reconnects, the synchronizer marks the sets
partial meanwhile and counts the skipped triggers)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from appliance.bus.codec import decode, encode
from appliance.capture.sources import make_source
from appliance.capture.sync import FrameSetSynchronizer
from appliance.service.config import Settings
from tests._fake_gv import FakeGvCamera, skip_without_aravis


@pytest.fixture
def fake_gv():
    skip_without_aravis()
    with FakeGvCamera() as cam:
        yield cam


def _source(**settings):
    s = Settings({"camera": "gv0", "source": "aravis", "address": "127.0.0.1", **settings}, "services.g")
    return make_source(s, "services.g")[1]


def test_settings_from_the_config_are_applied_and_read_back(fake_gv):
    src = _source(pixel_format="RGB8", width=320, height=240, offset_x=16, offset_y=8, exposure_us=4000.0,
                  gain_db=2.0, fps=40.0, buffers=4)
    src.open()
    try:
        rb = src.readback()
        assert rb["pixel_format"] == "RGB8" and (rb["width"], rb["height"]) == (320, 240)
        assert (rb["offset_x"], rb["offset_y"]) == (16, 8)
        assert rb["exposure_us"] == pytest.approx(4000.0) and rb["gain_db"] == pytest.approx(2.0)
        assert rb["fps"] == pytest.approx(40.0, rel=1e-3) and rb["trigger_mode"] == "Off"
        assert rb["serial"] == "GV01" and rb["payload_bytes"] == 320 * 240 * 3
        frames = [f for f in (src.read() for _ in range(8)) if f is not None]
    finally:
        src.close()
    assert len(frames) >= 3
    assert all(f.image.shape == (240, 320, 3) and f.encoding == "rgb8" for f in frames)
    ids = [f.frame_id for f in frames]
    assert np.all(np.diff(ids) >= 1)
    dt = np.diff([f.t_device_ns for f in frames]) / np.diff(ids)
    assert np.median(dt) == pytest.approx(1e9 / 40, rel=0.1)   # device timestamps follow the frame rate


def test_mono8_and_bayer_frames_and_a_wrong_serial(fake_gv):
    for fmt, enc in (("Mono8", "mono8"), ("BayerRG8", "bayer_rggb8")):
        src = _source(pixel_format=fmt, width=64, height=48)
        src.open()
        try:
            frame = next(f for f in (src.read() for _ in range(20)) if f is not None)
        finally:
            src.close()
        assert frame.image.shape == (48, 64) and frame.encoding == enc and frame.t_device_ns > 0
    from appliance.capture.opencv_source import CaptureError

    with pytest.raises(CaptureError, match="has serial 'GV01', the config says 'X123'"):
        _source(serial="X123").open()


def test_software_trigger_gives_one_frame_per_trigger(fake_gv):
    src = _source(pixel_format="Mono8", width=64, height=48, trigger="software")
    src.open()
    try:
        assert src.readback()["trigger_mode"] == "On" and src.readback()["trigger_source"] == "Software"
        assert src.read() is None                        # no trigger, no frame
        src.software_trigger()
        got = next((f for f in (src.read() for _ in range(10)) if f is not None), None)
        assert got is not None and got.image.shape == (48, 64)
    finally:
        src.close()


def test_no_camera_at_the_address_is_a_clear_error():
    skip_without_aravis()
    from appliance.capture.opencv_source import CaptureError

    with pytest.raises(CaptureError, match=r"aravis://127\.0\.0\.1: cannot open the camera"):
        _source().open()
    from appliance.errors import ConfigError

    with pytest.raises(ConfigError, match="expected an IP address"):
        _source(address="my-camera")
    # a USB3 Vision camera by serial: USB enumeration only (the GigE interface is disabled first)
    with pytest.raises(CaptureError, match=r"aravis://usb#NOPE-123: cannot open the camera .*not found"):
        _source(address="", serial="NOPE-123").open()


class _Capture:
    def __init__(self, type_name):
        self.type_name, self.bodies, self.key = type_name, [], f"test/{type_name}"

    def put(self, body):
        self.bodies.append(decode(encode(self.type_name, body), self.type_name))


def _grabber(camera, **settings):
    from services.grabber import Grabber

    g = Grabber({"mode": "live", "services": {camera: {"module": "grabber", "camera": camera, **settings}}}, camera)
    g.pub, g.pub_eos = _Capture("camera_frame"), _Capture("end_of_stream")
    g._phase = "publishing"
    return g


def _run(g, stop: threading.Event):
    while not stop.is_set():
        if not g.tick():
            time.sleep(0.002)


def test_a_camera_killed_mid_stream_reconnects_and_the_sets_go_partial_meanwhile(fake_gv):
    fps = 10.0
    gv = _grabber("gv", source="aravis", address="127.0.0.1", pixel_format="Mono8", width=64, height=48,
                  trigger="software", fps=fps, lost_after_s=0.5, reopen_s=0.2, reopen_max_s=0.4)
    fk = _grabber("fk", source="fake", width=64, height=48, fps=fps)
    stop = threading.Event()
    threads = [threading.Thread(target=_run, args=(g, stop), daemon=True) for g in (gv, fk)]
    for t in threads:
        t.start()
    try:
        deadline = time.monotonic() + 40
        while len(gv.pub.bodies) < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(gv.pub.bodies) >= 10, "the aravis grabber delivered no frames"
        fake_gv.stop()                                   # the camera dies mid-stream
        deadline = time.monotonic() + 15
        while gv.errors == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        n_dead = len(gv.pub.bodies)
        assert gv.errors >= 1 and "aravis://127.0.0.1" in gv.last_error
        fake_gv.start()                                  # and comes back
        deadline = time.monotonic() + 25
        while len(gv.pub.bodies) < n_dead + 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        hb = gv.heartbeat_body()["capture"]
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        gv.teardown()
    assert len(gv.pub.bodies) >= n_dead + 10, "the grabber did not reconnect"
    assert gv.reconnects >= 1 and gv.skipped > 0 and gv.dropped == gv.skipped
    assert hb["reconnects"] == gv.reconnects and hb["skipped"] == gv.skipped and hb["open"]
    # both cameras' frames, in arrival order, through the synchronizer
    frames = sorted(gv.pub.bodies + fk.pub.bodies, key=lambda b: b["t_host_ns"])
    sync = FrameSetSynchronizer(["gv", "fk"], deadline_s=0.3)
    sets = []
    for b in frames:
        sets += sync.add(b["camera"], b, b["seq"], b["t_trigger_ns"], now=b["t_host_ns"] / 1e9)
    sets += sync.flush()
    partial = [s for s in sets if s.missing == ["gv"]]
    assert len(partial) >= 5                             # the outage: sets without the dead camera
    assert sync.stats.complete >= 15
    assert sync.stats.camera_gaps["gv"] == gv.skipped    # its skipped triggers, counted as gaps
    seqs = [s.seq for s in sets]
    assert seqs == sorted(seqs) and sync.stats.dropped == 0
    # after the reconnect the sets are complete again
    assert all(s.complete for s in sets[-5:-1])
