"""``appliance listen``: watch a running appliance's output streams from another process.

Connects a Zenoh client to the appliance's router (``[bus]`` of ``--config``, or
``--endpoint`` / ``--rig``), subscribes to the skeletons, hand and face associations, SMPL-X
parameters and heartbeats (appliance.bus.listener), and prints once a second::

    listen: skeletons 30.0 fps 2.0/msg 41 ms | hands 30.0 fps 4.0/msg | faces ... | 11 services: 0 errors,
            3 rejected, 1 restarts (association rej0 err0 restarts1, ...); 0 rejected here

(rates over the last 5 s; the services' rejects, errors and restarts -- process id changes --
from their heartbeats; "rejected here": messages this client could not decode.)

``--out FILE.jsonl`` writes the skeleton stream in the replay format (joint names first).
``--seconds N`` stops after N seconds (default: Ctrl-C); with ``--json`` the last line is
``{"seconds", "streams": {name: {messages, fps, fps_window, epoch, epochs, latency_ms_mean,
items_per_message, last_frame}}, "rejected", "services": {name: {state, fps, errors, rejected,
dropped, restarts, capture?, frame_sets?}}}`` (``capture``: a grabber's camera figures -- open,
frames, reconnects, skipped; ``frame_sets``: a frame-set synchronizer's complete / partial /
dropped sets, late frames, gaps).
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

from appliance.errors import ApplianceError


def register(sub, groups) -> None:
    p = sub.add_parser("listen", help="watch a running appliance's output streams (a Zenoh client)",
                       description=__doc__)
    p.add_argument("--config", default=None, help="the appliance's config (its [bus] rig and endpoint)")
    p.add_argument("--endpoint", default=None, help="router endpoint, e.g. tcp/127.0.0.1:7447 (overrides)")
    p.add_argument("--rig", default=None, help="rig name (overrides)")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after N seconds (0: until Ctrl-C)")
    p.add_argument("--out", default=None, help="write the skeletons stream here (JSON lines, replay format)")
    p.add_argument("--quiet", action="store_true", help="no per-second lines")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def _line(summary: dict) -> str:
    parts = []
    for name, f in summary["streams"].items():
        if f["messages"]:
            lat = f" {f['latency_ms_mean']:.0f} ms" if name == "skeletons" else ""
            parts.append(f"{name} {f['fps_window']:.1f} fps {f['items_per_message']:.1f}/msg{lat}")
        else:
            parts.append(f"{name} -")
    svc = summary["services"]
    errors = sum(s["errors"] for s in svc.values())
    cams = [s["capture"] for s in svc.values() if "capture" in s]     # grabbers' heartbeats
    if cams:
        down = sum(1 for c in cams if not c.get("open", True))
        parts.append(f"cameras {len(cams) - down}/{len(cams)} up, {sum(c.get('skipped', 0) for c in cams)} "
                     f"skipped, {sum(c.get('reconnects', 0) for c in cams)} reconnects")
    for name, sv in svc.items():                                      # frame-set synchronizers
        fs = sv.get("frame_sets")
        if fs:
            parts.append(f"{name} sets {fs.get('complete', 0)} complete / {fs.get('partial', 0)} partial / "
                         f"{fs.get('dropped', 0)} dropped, {fs.get('gaps', 0)} gaps")
    rejected = sum(s["rejected"] for s in svc.values())
    restarts = sum(s["restarts"] for s in svc.values())
    worst = sorted(((s["errors"] + s["rejected"] + 10 * s["restarts"], n) for n, s in svc.items()), reverse=True)
    detail = ", ".join(f"{n} rej{svc[n]['rejected']} err{svc[n]['errors']} restarts{svc[n]['restarts']}"
                       for score, n in worst[:3] if score)
    return ("listen: " + " | ".join(parts) + f" | {len(svc)} services: {errors} errors, {rejected} rejected, "
            f"{restarts} restarts" + (f" ({detail})" if detail else "") + f"; {summary['rejected']} rejected here")


class _Entered:
    """Context manager around an already-entered Listener (so opening errors are reported first)."""

    def __init__(self, listener):
        self.listener = listener

    def __enter__(self):
        return self.listener

    def __exit__(self, *exc):
        self.listener.__exit__(*exc)


def run(args) -> int:
    from appliance.bus.listener import Listener
    from appliance.bus.session import BusSettings
    from appliance.commands._common import print_figures
    from appliance.service.config import load_config
    from appliance.skeletons import body25

    bus = dict(load_config(args.config).get("bus", {})) if args.config else {}
    if args.endpoint:
        bus["endpoint"] = args.endpoint
    if args.rig:
        bus["rig"] = args.rig
    settings = BusSettings.from_dict(bus)
    out = None
    lock = threading.Lock()
    if args.out:
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            out = path.open("w")
        except OSError as exc:
            raise ApplianceError(f"{path}: cannot write ({exc.strerror})") from None
        out.write(json.dumps({"joint_names": list(body25.JOINT_NAMES)}) + "\n")

    def on_message(name: str, body: dict) -> None:
        if out is not None and name == "skeletons":
            from appliance.bus.convert import skeletons_record

            with lock:
                out.write(json.dumps(skeletons_record(body), separators=(",", ":")) + "\n")

    stop = threading.Event()
    old = signal.signal(signal.SIGINT, lambda *_: stop.set()) if threading.current_thread() is threading.main_thread() else None
    t0 = time.monotonic()
    from appliance.bus.session import BusError

    try:
        listener_ctx = Listener(settings, on_message=on_message).__enter__()
    except BusError as exc:
        if out is not None:
            out.close()
        raise ApplianceError(f"{exc}\n  is the appliance running (appliance up --config ...) on that endpoint?") from None
    try:
        with _Entered(listener_ctx) as listener:
            next_print = t0 + 1.0
            while not stop.is_set():
                now = time.monotonic()
                if args.seconds and now - t0 >= args.seconds:
                    break
                if now >= next_print:
                    if not args.quiet:
                        print(_line(listener.summary()), flush=True)
                    next_print += 1.0
                stop.wait(0.05)
            summary = listener.summary()
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
        if out is not None:
            with lock:
                out.close()
    summary = {"seconds": round(time.monotonic() - t0, 3), **summary}
    if args.json:
        print_figures(summary, True)
    elif args.quiet:
        print(_line(summary))
    return 0
