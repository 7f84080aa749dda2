"""Stream recorder under kill -9: the file is read while it grows, and after SIGKILL it holds
every frame published longer ago than the flush bound (flush_s plus the bus's delivery)."""

from __future__ import annotations

import json
import signal
import time

from _stream_people import smplx_message
from appliance.bus import keys
from appliance.bus.codec import encode
from appliance.bus.recording import read_recording
from appliance.bus.session import BusSettings, free_local_port
from appliance.service.testing import BusProbe, start_service

FLUSH_S = 0.2
#: delivery (router -> recorder queue -> write) allowance on a loaded machine, seconds
DELIVERY_S = 0.5


def test_kill_9_loses_nothing_older_than_the_flush_bound(tmp_path):
    settings = BusSettings(rig="t", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    out = tmp_path / "rec.msgpack"
    cfg = {"bus": {"rig": "t", "endpoint": settings.endpoint, "shm": False},
           "services": {"stream_recorder": {"out": str(out), "streams": ["smplx"], "flush_s": FLUSH_S,
                                            "heartbeat_s": 0.2, "queue_size": 10000}}}
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    sent: list[tuple[int, float]] = []
    growing = []
    with BusProbe(settings) as probe:
        proc = start_service("stream_recorder", cfg_path)
        try:
            probe.wait_heartbeat("stream_recorder", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
            time.sleep(0.3)
            t_end = time.monotonic() + 5.0
            k = 0
            while time.monotonic() < t_end:
                probe.put(keys.smplx("t"), encode("smplx", smplx_message([], frame=k, rig="t")))
                sent.append((k, time.monotonic()))
                k += 1
                if k % 10 == 0:  # a reader while the file grows
                    growing.append(len(list(read_recording(out, {"smplx"}))))
                time.sleep(0.1)  # 10 fps: the file's write buffer holds seconds of it; only the flush saves it
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert len(growing) >= 3 and growing[-1] > growing[0] > 0, f"reads while growing: {growing}"
    assert growing == sorted(growing)
    frames = [r.body["frame"] for r in read_recording(out, {"smplx"})]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    old = [f for f, t in sent if t < t_kill - FLUSH_S - DELIVERY_S]
    lost = sorted(set(old) - set(frames))
    assert len(old) > 30 and not lost, f"{len(lost)} frames older than the flush bound lost: {lost[:10]}"
