"""Fault test over the bus: two grabber processes (Aravis's fake GigE camera, software-
triggered on the host grid, and a synthetic camera); the GigE camera process is killed mid-
stream and started again. The other camera keeps delivering, the synchronizer marks the sets
partial meanwhile, the grabber reconnects (its heartbeat says so) and its skipped triggers are
counted as gaps."""

from __future__ import annotations

import json
import subprocess
import time

from appliance.bus import keys
from appliance.bus.codec import decode
from appliance.bus.session import BusSettings, free_local_port
from appliance.capture.sync import FrameSetSynchronizer
from appliance.service.testing import BusProbe, start_service
from tests._fake_gv import FakeGvCamera, skip_without_aravis


def test_a_killed_camera_process_comes_back_and_the_sets_go_partial_meanwhile(tmp_path):
    skip_without_aravis()
    port = free_local_port()
    cfg = {"mode": "live", "bus": {"rig": "fault", "endpoint": f"tcp/127.0.0.1:{port}", "shm": True},
           "rig": {"grabber": {"fps": 10.0, "width": 64, "height": 48, "heartbeat_s": 0.3},
                   "cameras": [{"id": "gv", "source": "aravis", "address": "127.0.0.1", "pixel_format": "Mono8",
                                "trigger": "software", "lost_after_s": 0.5, "reopen_s": 0.2, "reopen_max_s": 0.5},
                               {"id": "fk", "source": "fake"}]}}
    path = tmp_path / "fault.json"
    path.write_text(json.dumps(cfg))
    settings = BusSettings.from_dict(cfg["bus"])
    k_gv, k_fk = keys.camera_frame("fault", "gv"), keys.camera_frame("fault", "fk")
    camera = FakeGvCamera()
    camera.start()
    procs = []
    try:
        with BusProbe(settings) as probe:
            probe.collect(k_gv)
            probe.collect(k_fk)
            procs = [start_service("grabber", path, f"grabber_{c}", stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL) for c in ("gv", "fk")]
            probe.wait_messages(k_gv, 10, timeout=60)
            camera.stop()                                           # the camera dies mid-stream
            probe.wait_heartbeat("grabber_gv", lambda hb: hb["errors"] >= 1, timeout=30)
            t_dead = time.monotonic()
            n_fk = len(probe.received[k_fk])
            time.sleep(1.5)
            assert len(probe.received[k_fk]) >= n_fk + 5            # the other camera goes on
            camera.start()                                          # and the camera comes back
            probe.wait_heartbeat("grabber_gv", lambda hb: hb["capture"]["reconnects"] >= 1
                                 and hb["capture"]["open"], timeout=40)
            n_gv = len(probe.received[k_gv])
            probe.wait_messages(k_gv, n_gv + 10, timeout=30)
            hb = probe.wait_heartbeat("grabber_gv", lambda hb: hb["capture"]["skipped"] > 0, timeout=10)
            assert time.monotonic() - t_dead < 120
            frames = [decode(b, "camera_frame") for k in (k_gv, k_fk) for b in probe.received[k]]
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        camera.stop()
    assert hb["dropped"] >= hb["capture"]["skipped"] > 0 and hb["errors"] >= 1
    frames.sort(key=lambda b: b["t_host_ns"])
    sync = FrameSetSynchronizer(["gv", "fk"], deadline_s=0.3)
    sets = []
    for b in frames:
        sets += sync.add(b["camera"], b, b["seq"], b["t_trigger_ns"], now=b["t_host_ns"] / 1e9)
    sets += sync.flush()
    outage = [s for s in sets if s.missing == ["gv"]]
    assert len(outage) >= 10                                        # partial sets while it was gone
    assert sync.stats.complete >= 15 and sync.stats.dropped == 0
    assert sync.stats.camera_gaps["gv"] >= 10                       # its skipped triggers: gaps
    assert all(s.complete for s in sets[-6:-1])                     # complete again after the reconnect
