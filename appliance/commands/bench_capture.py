"""``appliance bench capture``: synthetic cameras -> grabber processes -> frame sets over the bus.

Starts a router and ``--cameras`` grabber processes (services/grabber.py, ``source = "fake"``:
``--size`` frames in ``--format`` on the host clock's shared trigger at ``--fps``, the rig
written as a ``[[rig.cameras]]`` table), subscribes to every camera's frames from this process
(a Zenoh client, like the inference service), groups them with the frame-set synchronizer
(appliance.capture.sync, ``--deadline-ms``) and, after ``--warmup`` seconds, measures for
``--seconds`` seconds. Raw frames go through Zenoh shared memory (``--transport raw``, the
default) or as JPEG (``--transport jpeg``).

Figures (one JSON object with ``--json``): ``cameras``, ``fps`` (complete sets per second),
``sets_complete``, ``sets_partial`` (emitted with a view missing), ``sets_dropped``, ``gaps``
(triggers no camera delivered), ``frames_late``, ``latency_ms_p50`` / ``latency_ms_p99`` /
``latency_ms_max`` (grab to complete set: from the earliest ``t_host_ns`` of a set's frames,
when its grabber had the frame, to the set's completion in this process, host clock),
``grabber_skipped`` (triggers the grabbers missed, from their heartbeats),
``cameras_box_tagged`` (cameras whose frames carry the trigger box's count, ``--trigger-box``:
an emulated box, services/trigger_box.py ``fake = true``, gives the pulse numbers),
``cpu_cores_grabbers`` / ``cpu_cores_consumer`` / ``cpu_cores_total`` (CPU seconds per measured
second of the grabber processes, this consumer, and all of them with the router and box: what
the capture path costs, whatever else the machine runs), ``size``,
``format``, ``transport``, ``seconds``.
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from appliance.commands._common import print_figures
from appliance.errors import ConfigError


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("capture", help="synthetic cameras -> grabbers -> frame-set synchronizer over the bus")
    p.add_argument("--cameras", type=int, default=4, help="cameras (default 4)")
    p.add_argument("--size", default="2048x2048", help="frame size WxH (default 2048x2048)")
    p.add_argument("--format", default="mono8", choices=("mono8", "rgb8", "bayer_rggb8"), help="pixel format (default mono8)")
    p.add_argument("--fps", type=float, default=30.0, help="trigger rate, Hz (default 30)")
    p.add_argument("--seconds", type=float, default=10.0, help="measured seconds (default 10)")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring (default 3)")
    p.add_argument("--deadline-ms", type=float, default=100.0, help="synchronizer deadline, ms (default 100)")
    p.add_argument("--transport", choices=("raw", "jpeg"), default="raw", help="raw (shared memory) or jpeg")
    p.add_argument("--trigger-box", action="store_true",
                   help="tag frames with an emulated USB trigger box's count (services/trigger_box.py, fake = true)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size {text!r}: expected WxH, e.g. 2048x2048") from None
    if w < 8 or h < 1:
        raise ConfigError(f"--size {text!r}: too small")
    return w, h


def bench_config(cameras: int, width: int, height: int, fmt: str, fps: float, transport: str, port: int,
                 trigger_box: bool = False) -> dict:
    """The benchmark's appliance config: a rig table of fake cameras (and an emulated trigger box)."""
    cfg = {
        "mode": "live",
        "bus": {"rig": "bench", "endpoint": f"tcp/127.0.0.1:{port}", "shm": True},
        "supervisor": {"status": False},
        "rig": {"grabber": {"source": "fake", "width": width, "height": height, "pixel_format": fmt, "fps": fps,
                            "transport": transport, "heartbeat_s": 0.5},
                "cameras": [{"id": f"c{i}"} for i in range(cameras)]},
        "services": {},
    }
    if trigger_box:
        cfg["services"]["trigger_box"] = {"module": "trigger_box", "fake": True, "rate_hz": fps}
        cfg["rig"]["grabber"]["trigger_box"] = True
    return cfg


def run(args) -> int:
    from appliance.bus import keys
    from appliance.bus.codec import decode
    from appliance.bus.session import BusSettings, free_local_port, open_session
    from appliance.capture.rig import expand_rig_cameras
    from appliance.capture.sync import FrameSetSynchronizer
    from appliance.service.supervisor import Supervisor

    if args.cameras < 1 or args.seconds <= 0 or args.fps <= 0:
        raise ConfigError("--cameras >= 1, --seconds > 0 and --fps > 0 required")
    w, h = _size(args.size)
    cfg = bench_config(args.cameras, w, h, args.format, args.fps, args.transport, free_local_port(), args.trigger_box)
    names = [f"c{i}" for i in range(args.cameras)]
    with tempfile.TemporaryDirectory(prefix="bench_capture_") as tmp:
        path = Path(tmp) / "bench_capture.json"
        path.write_text(json.dumps(cfg))
        sup = Supervisor(expand_rig_cameras(cfg, path), path)
        bus = BusSettings.from_dict(cfg["bus"])
        inbox: deque = deque()
        cond = threading.Condition()
        heartbeats: dict[str, dict] = {}

        def on_frame(sample):
            with cond:
                inbox.append(sample.payload.to_bytes())
                cond.notify()

        def on_heartbeat(sample):
            try:
                hb = decode(sample.payload.to_bytes(), "heartbeat")
            except Exception:  # noqa: BLE001 - not ours to judge here
                return
            heartbeats[hb["service"]] = hb

        sup.start_all()
        try:
            with open_session(bus, "client", connect_timeout_s=30.0) as session:
                subs = [session.declare_subscriber(keys.camera_frames("bench"), on_frame),
                        session.declare_subscriber(keys.heartbeats("bench"), on_heartbeat)]
                figures = _measure(args, names, inbox, cond, heartbeats, FrameSetSynchronizer, decode, sup.cpu_seconds)
                for s in subs:
                    s.undeclare()
        finally:
            sup.stop_all()
    figures.update({"size": f"{w}x{h}", "format": args.format, "transport": args.transport})
    print_figures(figures, args.json, title="bench capture")
    return 0


def _cpu_self() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _measure(args, names, inbox, cond, heartbeats, Sync, decode, cpu_of) -> dict:
    from appliance.capture.transport import decode_camera_frame as decode_frame  # frame_refs too
    sync = Sync(names, deadline_s=args.deadline_ms / 1000.0, incomplete="partial")
    t_start = time.monotonic()
    t_measure = t_end = None
    base = None                          # sync stats when measuring starts
    latencies: list[float] = []
    complete = 0
    bad = 0
    tagged_by: dict[str, bool] = {}
    while True:
        now = time.monotonic()
        if t_measure is None and now - t_start >= args.warmup and len(heartbeats) >= len(names) + args.trigger_box:
            t_measure, t_end = now, now + args.seconds
            base = sync.stats.as_dict()
            cpu0, cpu_self0 = cpu_of(), _cpu_self()
            skipped0 = {n: hb.get("capture", {}).get("skipped", 0) for n, hb in heartbeats.items()}
        if t_end is not None and now >= t_end:
            break
        if now - t_start > args.warmup + args.seconds + 60:
            raise ConfigError("bench capture: the grabbers never came up (see their log lines above)")
        with cond:
            if not inbox:
                cond.wait(0.01)
            items = list(inbox)
            inbox.clear()
        sets = []
        for data in items:
            try:
                body = decode_frame(data)
            except Exception as exc:  # noqa: BLE001 - counted
                if bad == 0:
                    print(f"bench capture: first rejected frame: {exc}", file=sys.stderr)
                bad += 1
                continue
            sets += sync.add(body["camera"], body["t_host_ns"], body["seq"], body["t_trigger_ns"])
            tagged_by[body["camera"]] = "trigger_count" in body
        sets += sync.poll()
        t_now = time.time_ns()
        if t_measure is None:
            continue
        for s in sets:
            if s.complete:
                complete += 1
                latencies.append((t_now - min(s.frames.values())) / 1e6)
    cpu1, cpu_self1 = cpu_of(), _cpu_self()
    cpu = {n: cpu1.get(n, 0.0) - cpu0.get(n, 0.0) for n in cpu1}
    cpu_grabbers = sum(v for n, v in cpu.items() if n.startswith("grabber_"))
    cpu_consumer = cpu_self1 - cpu_self0
    stats = sync.stats.as_dict()
    d = {k: stats[k] - base[k] for k in ("complete", "partial", "dropped", "gaps", "late")}
    skipped = sum(hb.get("capture", {}).get("skipped", 0) - skipped0.get(n, 0) for n, hb in heartbeats.items())
    tagged = sum(1 for c in tagged_by.values() if c)
    lat = np.asarray(latencies) if latencies else np.zeros(1)
    return {
        "cameras": len(names),
        "fps": complete / args.seconds,
        "sets_complete": d["complete"],
        "sets_partial": d["partial"],
        "sets_dropped": d["dropped"],
        "gaps": d["gaps"],
        "frames_late": d["late"],
        "frames_rejected": bad,
        "latency_ms_p50": float(np.percentile(lat, 50)),
        "latency_ms_p99": float(np.percentile(lat, 99)),
        "latency_ms_max": float(lat.max()),
        "grabber_skipped": int(skipped),
        "cameras_box_tagged": tagged,
        "cpu_cores_grabbers": cpu_grabbers / args.seconds,
        "cpu_cores_consumer": cpu_consumer / args.seconds,
        "cpu_cores_total": (sum(cpu.values()) + cpu_consumer) / args.seconds,
        "seconds": args.seconds,
    }
