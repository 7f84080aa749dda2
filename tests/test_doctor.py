"""appliance doctor: a camera answering GVCP on loopback is ok, a missing V4L2 device fails
with a fix, the bus port is checked, --json gives one object, exit 1 on a failure."""

from __future__ import annotations

import json
import socket
import struct
import threading

from appliance.bus.session import free_local_port


def _gvcp_responder():
    """A GigE Vision control port on 127.0.0.1 answering one READREG with version 2.0."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(10)

    def serve():
        try:
            data, addr = s.recvfrom(1024)
            key, flags, cmd, length, req_id, reg = struct.unpack(">BBHHHI", data[:12])
            if key == 0x42 and cmd == 0x0080 and reg == 0:
                s.sendto(struct.pack(">HHHHI", 0, 0x0081, 4, req_id, 0x00020000), addr)
        except OSError:
            pass
        finally:
            s.close()

    threading.Thread(target=serve, daemon=True).start()
    return s.getsockname()[1]


def test_doctor_checks_cameras_bus_and_says_what_to_fix(tmp_path, capsys):
    from appliance.cli import main

    port = _gvcp_responder()
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[bus]\nrig = "t"\nendpoint = "tcp/127.0.0.1:{free_local_port()}"\n'
                   '[[rig.cameras]]\nid = "gige0"\naddress = "127.0.0.1"\n'
                   '[[rig.cameras]]\nid = "usb0"\ndevice = "/dev/video-not-here"\n')
    rc = main(["doctor", "--config", str(cfg), "--gvcp-port", str(port), "--min-disk-gb", "0", "--json"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    by = {c["name"]: c for c in out["checks"]}
    assert rc == 1 and out["failed"] == 1
    assert by["camera gige0"]["status"] == "ok" and "GigE Vision 2.0" in by["camera gige0"]["detail"]
    assert by["camera usb0"]["status"] == "FAIL" and by["camera usb0"]["fix"]
    assert by["zenoh port"]["status"] == "ok" and by["packages"]["status"] == "ok"
    assert by["python"]["status"] == "ok" and by["disk"]["status"] == "ok"
    assert {"providers", "models", "clock", "telemetry"} <= by.keys()


def test_doctor_weighs_the_file_writers_budgets_against_the_disk(tmp_path):
    import shutil

    from appliance.commands.doctor import _disk_budget

    free_mb = shutil.disk_usage(tmp_path).free / 1e6
    rec = {"module": "stream_recorder", "out": str(tmp_path / "a" / "rec.msgpack")}  # a folder not made yet
    rrd = {"module": "rerun_logger", "rrd": str(tmp_path / "live.rrd"), "keep_mb": 100.0}
    unbounded = _disk_budget({"services": {"rec": rec, "viz": rrd, "fit": {"module": "fitting"}}})
    assert unbounded["status"] == "warn" and unbounded["detail"].startswith("rec: no keep_mb") and unbounded["fix"]
    fits = _disk_budget({"services": {"rec": dict(rec, keep_mb=40.0), "viz": rrd}})
    assert fits["status"] == "ok" and "rec, viz: 0.6 GB" in fits["detail"]  # 40 + 100 + min_free 500 MB
    over = _disk_budget({"services": {"rec": dict(rec, keep_mb=free_mb + 1000.0), "viz": rrd}})
    assert over["status"] == "warn" and "over the free space" in over["detail"]
    assert _disk_budget({"services": {"fit": {}}})["detail"] == "no file writers in the config"
