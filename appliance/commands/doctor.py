"""``appliance doctor [--config FILE]``: check this host for running the appliance and say what to fix.

Checks (each ``ok``, ``warn`` or ``FAIL`` with the fix):

- python: version >= 3.10.
- packages: the appliance's dependencies import (numpy, scipy, zenoh, msgpack, onnxruntime,
  torch, anny, cv2, rerun, pythonosc).
- providers: the inference engine's execution providers (ONNX Runtime's, then PyTorch's; warn
  without CUDA / TensorRT / torch_cuda: CPU inference).
- models: installed networks (``appliance models install``; APPLIANCE_MODELS_DIR).
- cameras: each ``[[rig.cameras]]`` of the config: a V4L2 ``device`` path exists; an
  ``address`` (GigE Vision) answers a unicast GVCP register read (UDP 3956, one packet, 0.5 s;
  no discovery broadcast) -- only the configured addresses are contacted.
- zenoh port: the ``[bus] endpoint`` port is free, or the appliance's router is already there.
- disk: free space where the stream recorder writes (warn under ``--min-disk-gb``, default 20).
- disk budget: each file writer of the config (stream recorder, skeleton recorder, rerun
  logger: appliance.service.output_files) has a ``keep_mb`` budget (warn: it grows until
  ``min_free_mb``), and the budgets on each disk, with its ``min_free_mb``, fit its free space.
- clock: NTP / PTP synchronized (``timedatectl``; warn when unknown).
- telemetry: the rerun viewer's analytics off (RERUN_ANALYTICS=0 where the appliance starts it).

``--json``: the last line is ``{"checks": [{"name", "status", "detail", "fix"}], "failed"}``.
Exit 1 if any check failed.
"""

from __future__ import annotations

import importlib
import os
import shutil
import socket
import struct
import subprocess
import sys
from pathlib import Path

PACKAGES = ("numpy", "scipy", "zenoh", "msgpack", "onnxruntime", "torch", "anny", "cv2", "rerun", "pythonosc")


def register(sub, groups) -> None:
    p = sub.add_parser("doctor", help="check this host for the appliance and say what to fix", description=__doc__)
    p.add_argument("--config", default=None, help="the appliance's config (cameras, bus, recorder)")
    p.add_argument("--min-disk-gb", type=float, default=20.0, help="warn below this free space (default 20)")
    p.add_argument("--gvcp-port", type=int, default=3956, help=argparse_hidden())
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


def _check(name, status, detail, fix=""):
    return {"name": name, "status": status, "detail": detail, "fix": fix}


#: modules that write growing files, and the setting naming each one's file
FILE_WRITERS = {"stream_recorder": ("out", "out/recording.msgpack"), "recorder": ("out", "out/skeletons.jsonl"),
                "rerun_logger": ("rrd", "")}


def _disk_budget(cfg: dict) -> dict:
    """The ``disk budget`` check (module doc) over the config's ``[services.*]`` tables."""
    unbounded, disks = [], {}  # disk (st_dev) -> {"bytes": budgets + the largest min_free, folder, names}
    for name, sec in (cfg.get("services", {}) or {}).items():
        sec = sec or {}
        key, default = FILE_WRITERS.get(sec.get("module", name), (None, ""))
        path = sec.get(key, default) if key else ""
        if not path:
            continue
        folder = Path(path).parent
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        keep = float(sec.get("keep_mb", 0.0)) * 1e6
        if not keep:
            unbounded.append(name)
        d = disks.setdefault(os.stat(folder).st_dev, {"keep": 0.0, "min_free": 0.0, "folder": folder, "names": []})
        d["keep"] += keep
        d["min_free"] = max(d["min_free"], float(sec.get("min_free_mb", 500.0)) * 1e6)
        d["names"].append(name)
    if not disks:
        return _check("disk budget", "ok", "no file writers in the config")
    lines, short = [], None
    for d in disks.values():
        need, free = d["keep"] + d["min_free"], shutil.disk_usage(d["folder"]).free
        lines.append(f"{', '.join(d['names'])}: {need / 1e9:.1f} GB of {free / 1e9:.1f} GB free at {d['folder'].resolve()}")
        if free < need and short is None:
            short = lines[-1]
    if short:
        return _check("disk budget", "warn", f"keep_mb + min_free_mb over the free space ({short})",
                      "lower keep_mb, or point their files at a larger disk")
    if unbounded:
        return _check("disk budget", "warn", f"{', '.join(unbounded)}: no keep_mb, the files grow until the disk is "
                      "down to min_free_mb", "set segment_mb and keep_mb in their [services.*] tables "
                      "(configs/studio.toml has an example)")
    return _check("disk budget", "ok", "; ".join(lines))


def gvcp_read_version(host: str, port: int = 3956, timeout_s: float = 0.5) -> int | None:
    """One unicast GVCP READREG of the GigE Vision version register (0x0000); None if no answer."""
    req = struct.pack(">BBHHHI", 0x42, 0x01, 0x0080, 4, 0x4D43, 0x0000)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout_s)
        try:
            s.sendto(req, (host, port))
            data, _ = s.recvfrom(1024)
        except OSError:
            return None
    if len(data) < 12:
        return None
    status, answer, _, req_id = struct.unpack(">HHHH", data[:8])
    if status != 0 or answer != 0x0081 or req_id != 0x4D43:
        return None
    return struct.unpack(">I", data[8:12])[0]


def checks(config: dict | None, min_disk_gb: float = 20.0, gvcp_port: int = 3956) -> list[dict]:
    out = []
    v = sys.version_info
    out.append(_check("python", "ok" if v >= (3, 10) else "FAIL", f"{v.major}.{v.minor}.{v.micro}",
                      "" if v >= (3, 10) else "use Python 3.10 or newer, then make install"))
    missing = []
    for name in PACKAGES:
        try:
            importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - any import failure is the finding
            missing.append(f"{name} ({type(exc).__name__})")
    out.append(_check("packages", "FAIL" if missing else "ok", ", ".join(missing) or f"{len(PACKAGES)} import",
                      "run `make install`" if missing else ""))
    try:
        from appliance.inference.engine import available_providers

        prov = available_providers()
        gpu = any(p in prov for p in ("cuda", "tensorrt", "torch_cuda"))
        out.append(_check("providers", "ok" if gpu else "warn", ", ".join(prov),
                          "" if gpu else 'CPU inference only: pip install -e ".[gpu]" on the GPU PC (or PyTorch '
                          "with CUDA: the torch_cuda provider)"))
    except Exception as exc:  # noqa: BLE001
        out.append(_check("providers", "FAIL", str(exc), "run `make install`"))
    from appliance.inference.models import load_manifest, models_dir

    try:
        m = load_manifest()
    except Exception as exc:  # noqa: BLE001 - a corrupt manifest
        m, bad = {}, str(exc)
    else:
        bad = ""
    n = len(m.get("models", {})) if m else 0
    out.append(_check("models", "ok" if n else "warn", f"{n} installed in {models_dir()}{' ' + bad if bad else ''}",
                      "" if n else "run `appliance models install` (needed for live inference)"))
    cfg = config or {}
    for cam in (cfg.get("rig", {}) or {}).get("cameras", []) or []:
        cid = cam.get("id", "?")
        if cam.get("device"):
            ok = Path(str(cam["device"])).exists()
            out.append(_check(f"camera {cid}", "ok" if ok else "FAIL", str(cam["device"]),
                              "" if ok else "plug the camera in / check the device path (v4l2-ctl --list-devices)"))
        elif cam.get("address"):
            ver = gvcp_read_version(str(cam["address"]), gvcp_port)
            out.append(_check(f"camera {cid}", "ok" if ver is not None else "FAIL",
                              f"{cam['address']}: " + (f"GigE Vision {ver >> 16}.{ver & 0xFFFF}" if ver is not None
                                                       else "no GVCP answer"),
                              "" if ver is not None else "check the camera's power, cable, IP address and the "
                              "host NIC (same subnet, jumbo frames)"))
    from appliance.bus.session import BusSettings, endpoint_listening

    try:
        bus = BusSettings.from_dict(cfg.get("bus"))
        host, port = bus.host_port
        if endpoint_listening(bus):
            out.append(_check("zenoh port", "warn", f"{host}:{port} in use (the appliance, or another program)",
                              "stop what holds it, or set [bus] endpoint to a free port"))
        else:
            with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
                s.bind((host, port))
            out.append(_check("zenoh port", "ok", f"{host}:{port} free"))
    except Exception as exc:  # noqa: BLE001
        out.append(_check("zenoh port", "FAIL", str(exc), "set [bus] endpoint = tcp/127.0.0.1:PORT with a free port"))
    rec = Path(((cfg.get("services", {}) or {}).get("stream_recorder", {}) or {}).get("out", "out/recording.msgpack"))
    where = rec.parent if rec.parent.exists() else Path(".")
    free_gb = shutil.disk_usage(where).free / 1e9
    out.append(_check("disk", "ok" if free_gb >= min_disk_gb else "warn", f"{free_gb:.1f} GB free at {where.resolve()}",
                      "" if free_gb >= min_disk_gb else "free space or point [services.stream_recorder] out elsewhere"))
    out.append(_disk_budget(cfg))
    sync = None
    if shutil.which("timedatectl"):
        try:
            r = subprocess.run(["timedatectl", "show", "-p", "NTPSynchronized", "--value"], capture_output=True,
                               text=True, timeout=5)
            sync = {"yes": True, "no": False}.get(r.stdout.strip())
        except (OSError, subprocess.TimeoutExpired):
            sync = None
    out.append(_check("clock", {True: "ok", False: "warn", None: "warn"}[sync],
                      {True: "NTP synchronized", False: "not synchronized", None: "unknown (no timedatectl answer)"}[sync],
                      "" if sync else "enable NTP or PTP (timedatectl set-ntp true; linuxptp for camera PTP)"))
    analytics = os.environ.get("RERUN_ANALYTICS", "")
    off = analytics.lower() in ("0", "false")
    out.append(_check("telemetry", "ok" if off else "warn", "the appliance sends none; rerun analytics "
                      + ("off (RERUN_ANALYTICS)" if off else "not switched off in this environment"),
                      "" if off else "export RERUN_ANALYTICS=0 (deploy/appliance.env)"))
    return out


def run(args) -> int:
    from appliance.commands._common import print_figures

    config = None
    if args.config:
        from appliance.service.config import load_config

        config = load_config(args.config)
    res = checks(config, args.min_disk_gb, args.gvcp_port)
    failed = sum(c["status"] == "FAIL" for c in res)
    if args.json:
        print_figures({"checks": res, "failed": failed}, True)
    else:
        for c in res:
            fix = f"  -> {c['fix']}" if c["fix"] else ""
            print(f"{c['status']:4s}  {c['name']:12s} {c['detail']}{fix}")
        print("doctor: " + (f"{failed} check(s) failed" if failed else "no failures"))
    return 1 if failed else 0
