"""The rig's camera table (one grabber per [[rig.cameras]] row), frame encodings and JPEG
transport, the zero-copy frame message, and `appliance bench capture` end to end."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from appliance.bus.codec import decode, encode
from appliance.capture.frame import to_rgb
from appliance.capture.rig import expand_rig_cameras, rig_grabbers
from appliance.capture.transport import frame_message_parts, jpeg_encode
from appliance.errors import ConfigError
from appliance.service.config import load_config

RIG_TOML = """
mode = "live"
[rig]
grabber = { fps = 30.0, trigger = "software", pixel_format = "Mono8" }
[[rig.cameras]]
id = "left"
source = "aravis"
address = "127.0.0.1"
exposure_us = 4000.0
[[rig.cameras]]
id = "right"
source = "fake"
pixel_format = "rgb8"
[services.association]
"""


def test_the_camera_table_expands_into_one_grabber_per_camera(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML)
    cfg = load_config(path)
    assert list(cfg["services"]) == ["grabber_left", "grabber_right", "association"]
    assert cfg["services"]["grabber_left"] == {"module": "grabber", "fps": 30.0, "trigger": "software",
                                               "pixel_format": "Mono8", "camera": "left", "source": "aravis",
                                               "address": "127.0.0.1", "exposure_us": 4000.0}
    assert cfg["services"]["grabber_right"]["pixel_format"] == "rgb8"       # the row wins over [rig] grabber
    assert rig_grabbers(cfg) == ["grabber_left", "grabber_right"]
    # the grabber service reads its expanded section
    from services.grabber import Grabber

    g = Grabber(cfg, "grabber_left", path)
    assert g.kind == "aravis" and g.source.exposure_us == 4000.0 and g.source.trigger == "software"
    # and the supervisor starts one process per row
    from appliance.service.supervisor import Supervisor

    names = [m.name for m in Supervisor(cfg, path).services]
    assert names == ["router", "grabber_left", "grabber_right", "association"]


def test_bad_camera_tables_are_named():
    with pytest.raises(ConfigError, match="row 1: id"):
        expand_rig_cameras({"rig": {"cameras": [{"source": "fake"}]}})
    with pytest.raises(ConfigError, match=r"\[services.grabber_a\] is defined twice"):
        expand_rig_cameras({"rig": {"cameras": [{"id": "a"}]}, "services": {"grabber_a": {}}})
    with pytest.raises(ConfigError, match="unknown setting"):
        expand_rig_cameras({"rig": {"camera": []}})
    assert expand_rig_cameras({"services": {"x": {}}}) == {"services": {"x": {}}}


def _frame_body(image, encoding):
    return {"camera": "c0", "seq": 7, "t_trigger_ns": 1, "t_host_ns": 2, "encoding": encoding,
            "t_device_ns": 3, "frame_id": 4, "image": image}


def test_the_zero_copy_frame_message_is_the_codec_message():
    img = (np.arange(512 * 640) % 251).astype(np.uint8).reshape(512, 640)
    head, data = frame_message_parts(_frame_body(img, "mono8"))
    assert head + bytes(data) == encode("camera_frame", _frame_body(img, "mono8"))
    got = decode(head + bytes(data), "camera_frame")
    np.testing.assert_array_equal(got["image"], img)
    assert got["frame_id"] == 4 and got["t_device_ns"] == 3
    assert got["image"].base is not None and not got["image"].flags.writeable   # a view, not a copy
    from appliance.bus.schemas import MessageError

    with pytest.raises(MessageError, match="truncated"):
        decode(head + bytes(data)[:-1], "camera_frame")
    bad_head, _ = frame_message_parts(dict(_frame_body(img, "mono8"), camera="c0"))
    bad = bad_head.replace(b"mono8", b"mono9") + bytes(data)
    with pytest.raises(MessageError, match="encoding"):
        decode(bad, "camera_frame")


def test_jpeg_transport_and_every_encoding_decode_to_rgb():
    rgb = np.zeros((64, 96, 3), np.uint8)
    rgb[:, :48] = (200, 30, 30)
    rgb[:, 48:] = (30, 30, 200)
    jpg = jpeg_encode(rgb, "rgb8", 95)
    assert jpg.ndim == 1 and jpg.nbytes < rgb.nbytes
    body = decode(encode("camera_frame", _frame_body(jpg, "jpeg")), "camera_frame")
    back = to_rgb(body["image"], "jpeg")
    assert back.shape == rgb.shape and np.abs(back.astype(int) - rgb).mean() < 6
    mosaic = np.zeros((8, 8), np.uint8)
    mosaic[0::2, 0::2] = 255                                  # RGGB: red sites only
    assert tuple(to_rgb(mosaic, "bayer_rggb8")[3, 3]) == (255, 0, 0)
    assert to_rgb(mosaic, "mono8").shape == (8, 8, 3)
    with pytest.raises(ValueError, match="do not decode"):
        to_rgb(np.zeros(10, np.uint8), "jpeg")


def test_bench_capture_runs_end_to_end():
    out = subprocess.run([sys.executable, "-m", "appliance.cli", "bench", "capture", "--cameras", "2",
                          "--size", "320x240", "--seconds", "1.5", "--warmup", "1.5", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    fig = json.loads(out.stdout.strip().splitlines()[-1])
    assert {"cameras", "fps", "sets_complete", "sets_partial", "sets_dropped", "latency_ms_p99"} <= set(fig)
    assert fig["cameras"] == 2 and fig["sets_complete"] > 0 and fig["fps"] > 0
    assert fig["frames_rejected"] == 0 and fig["latency_ms_p99"] > 0


def test_bench_capture_with_the_trigger_box_tags_every_camera():
    # the bench's default warm-up (3 s): with 2 s, about 1 run in 10 measured no complete set at
    # all although both cameras' frames arrived tagged (the trigger box's first seconds; open)
    out = subprocess.run([sys.executable, "-m", "appliance.cli", "bench", "capture", "--cameras", "2",
                          "--size", "320x240", "--seconds", "2", "--warmup", "3", "--trigger-box", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    fig = json.loads(out.stdout.strip().splitlines()[-1])
    assert fig["cameras_box_tagged"] == 2 and fig["sets_complete"] > 0
    assert fig["sets_complete"] >= fig["sets_partial"] + fig["sets_dropped"]    # (a loaded machine skips some)


def test_grabber_heartbeats_show_in_appliance_listen():
    from appliance.bus.listener import Listener
    from appliance.bus.session import BusSettings
    from appliance.commands.listen import _line

    def sample(body):
        data = encode("heartbeat", body)
        return type("S", (), {"payload": type("P", (), {"to_bytes": lambda self: data})()})()

    hb = {"service": "grabber_c0", "pid": 1, "state": "running", "mode": "live", "uptime_s": 3.0, "msgs_in": 0,
          "msgs_out": 90, "dropped": 4, "rejected": 0, "errors": 2, "latency_ms": 0.0, "latency_ms_max": 0.0,
          "fps": 30.0, "last_error": "camera c0: gone",
          "capture": {"camera": "c0", "source": "fake://c0", "open": False, "frames": 90, "reconnects": 1,
                      "skipped": 4, "incomplete": 0, "untagged": 0}}
    li = Listener(BusSettings())
    li._on_heartbeat(sample(hb))
    li._on_heartbeat(sample(dict(hb, service="grabber_c1", capture=dict(hb["capture"], open=True, skipped=1))))
    summary = li.summary()
    assert summary["services"]["grabber_c0"]["capture"]["reconnects"] == 1
    assert summary["services"]["grabber_c0"]["dropped"] == 4
    assert "cameras 1/2 up, 5 skipped, 2 reconnects" in _line(summary)
    det = dict(hb, service="sim_detector", frame_sets={"complete": 90, "partial": 3, "dropped": 1, "late": 0,
                                                       "gaps": 2})
    del det["capture"]
    li._on_heartbeat(sample(det))
    assert "sim_detector sets 90 complete / 3 partial / 1 dropped, 2 gaps" in _line(li.summary())


@pytest.mark.parametrize("name", ["capture.toml", "rig_gige.toml"])
def test_the_shipped_rig_configs_load_and_configure(name):
    from pathlib import Path

    from appliance.service.supervisor import Supervisor
    from services.grabber import Grabber

    path = Path(__file__).resolve().parents[1] / "configs" / name
    cfg = load_config(path)
    sup = Supervisor(cfg, path)
    grabbers = rig_grabbers(cfg)
    assert len(grabbers) == 4 and all(g in [m.name for m in sup.services] for g in grabbers)
    for g in grabbers:
        svc = Grabber(cfg, g, path)
        assert svc.use_box
