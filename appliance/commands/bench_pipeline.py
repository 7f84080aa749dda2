"""``appliance bench pipeline``: the live studio, end to end, timed from the trigger.

Runs the live (not lossless) simulated studio -- ``configs/studio.toml`` with
``--detector sim``, ``configs/studio_onnx.toml`` (rendered frames, real networks) with
``--detector onnx`` -- on a private loopback port for ``--seconds`` after a warm-up, and
listens to the last stage's stream: ``smplx`` when the config runs a fitting service, else
``hand_associations`` (the bootstrap, the last stage without fitting; the figures say which).
Latency of a message = host time when it arrives here minus its ``timestamp_ns`` (the trigger
time of its frame set), so it covers grab, detection, association, bootstrap (and fitting).

Prints ``fps`` (last-stage messages per second), ``latency_ms_p50`` / ``latency_ms_p99``,
``dropped_pct`` (triggers in the measured window with no last-stage message, percent),
``cpu_pct_per_service`` (CPU time / wall time of each process over the window, percent of
one core, from /proc), ``stream`` and ``detector``. The dataset (``--data``, else a 60-frame
studio with ``--cameras`` cameras made in a temporary folder, with images for onnx) is played
in a loop by the sim grabbers at 30 Hz.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("pipeline", help="live studio end to end: fps, latency from the trigger, drops, CPU",
                                   description=__doc__)
    p.add_argument("--detector", choices=("sim", "onnx"), default="sim", help="sim detector or the real networks")
    p.add_argument("--cameras", type=int, default=6, help="cameras of the generated studio (default 6)")
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds (default 20)")
    p.add_argument("--warmup", type=float, default=15.0, help="seconds before measuring (default 15)")
    p.add_argument("--data", default=None, help="studio dataset (default: generated, 60 frames)")
    p.add_argument("--config", default=None, help="base config (default configs/studio.toml or studio_onnx.toml)")
    p.add_argument("--stream", choices=("auto", "smplx", "hand_associations", "skeletons"), default="auto",
                   help="the stream timed (auto: smplx when the config fits, else hand_associations)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_config(base: dict, data: str, cameras: list[str], port: int, detector: str) -> dict:
    """The live studio config on ``data`` with one sim grabber per camera, no recorders or rerun logger."""
    import copy

    cfg = copy.deepcopy(base)
    cfg["mode"] = "live"
    cfg.setdefault("bus", {})["endpoint"] = f"tcp/127.0.0.1:{port}"
    cfg.setdefault("supervisor", {})["status"] = False
    services = cfg["services"]
    template = next(s for s in services.values() if s.get("module") == "sim_grabber")
    for name in [n for n, s in services.items() if s.get("module", n) in ("sim_grabber", "recorder", "stream_recorder", "rerun_logger")]:
        del services[name]
    grabbers = []
    for cam in cameras:
        g = dict(template, dataset=data, camera=cam)
        services[f"grabber_{cam}"] = g
        grabbers.append(f"grabber_{cam}")
    for name, s in services.items():
        mod = s.get("module", name)
        if mod == "sim_detector":
            s.update(dataset=data, grabbers=grabbers)
        elif mod == "inference":
            s.update(calibration=str(Path(data) / "calibration.json"), grabbers=grabbers)
    return cfg


def _cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def run(args) -> int:
    from appliance.bus import keys
    from appliance.bus.codec import decode
    from appliance.bus.session import BusSettings, open_session
    from appliance.commands._common import print_figures
    from appliance.errors import ApplianceError
    from appliance.service.config import load_config

    root = Path(__file__).resolve().parents[2]
    base_path = Path(args.config) if args.config else root / "configs" / (
        "studio.toml" if args.detector == "sim" else "studio_onnx.toml")
    base = load_config(base_path)
    tmp = tempfile.TemporaryDirectory(prefix="appliance-bench-pipeline-")
    data = args.data
    if data is None:
        from appliance.commands.sim import generate

        data = str(Path(tmp.name) / "studio")
        generate("studio", data, frames=60, seed=0, images=args.detector == "onnx", cameras=args.cameras)
    from appliance.geometry import CameraGroup

    cams = CameraGroup.load(Path(data) / "calibration.json").names
    if args.detector == "onnx" and not (Path(data) / "images").is_dir():
        raise ApplianceError(f"{data}: no rendered images (the onnx detector needs `appliance sim --images`)")
    port = _free_port()
    cfg = bench_config(base, data, cams, port, args.detector)
    fitting = any(s.get("module", n) == "fitting" for n, s in cfg["services"].items())
    stream = args.stream if args.stream != "auto" else ("smplx" if fitting else "hand_associations")
    cfg_path = Path(tmp.name) / "bench.json"
    cfg_path.write_text(json.dumps(cfg))
    lat, frames, pids = [], [], {}
    t_measure = [None, None]

    def on_last(sample):
        now = time.time_ns()
        if t_measure[0] is None or time.monotonic() < t_measure[0] or t_measure[1] is not None:
            return
        try:
            body = decode(bytes(sample.payload.to_bytes()), stream)
        except Exception:  # noqa: BLE001 - a bad message is just not counted
            return
        lat.append((now - int(body["timestamp_ns"])) / 1e6)
        frames.append(int(body["frame"]))

    def on_heartbeat(sample):
        try:
            hb = decode(bytes(sample.payload.to_bytes()), "heartbeat")
        except Exception:  # noqa: BLE001
            return
        pids[hb["service"]] = int(hb["pid"])

    env = dict(os.environ)
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg_path)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    bus = BusSettings.from_dict(cfg["bus"])
    key = {"smplx": keys.smplx, "hand_associations": keys.hand_associations, "skeletons": keys.skeletons}[stream](bus.rig)
    cpu0, cpu1 = {}, {}
    try:
        z = None
        deadline = time.monotonic() + 180.0
        while z is None:                     # the router comes up with the others (slow on a loaded machine)
            time.sleep(2.0)
            if proc.poll() is not None:
                raise ApplianceError(f"the pipeline did not start: {proc.stderr.read()[-2000:]}")
            try:
                z = open_session(bus, connect_timeout_s=10.0)
            except ApplianceError:
                if time.monotonic() > deadline:
                    raise
        with z:
            z.declare_subscriber(key, on_last)
            z.declare_subscriber(keys.heartbeats(bus.rig), on_heartbeat)
            t_measure[0] = time.monotonic() + args.warmup
            while time.monotonic() < t_measure[0]:
                if proc.poll() is not None:
                    raise ApplianceError(f"the pipeline stopped during the warm-up: {proc.stderr.read()[-2000:]}")
                time.sleep(0.2)
            cpu0 = {s: _cpu_seconds(p) for s, p in pids.items()}
            t0 = time.monotonic()
            time.sleep(args.seconds)
            t_measure[1] = time.monotonic()
            cpu1 = {s: _cpu_seconds(p) for s, p in pids.items()}
    finally:
        try:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=30)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        tmp.cleanup()
    span = t_measure[1] - t0
    fps_trigger = float(next(s for s in cfg["services"].values() if s.get("module") == "sim_grabber").get("fps", 30.0))
    expected = max(1, int(round(span * fps_trigger)))
    cpu = {s: round(100.0 * (cpu1[s] - cpu0[s]) / span, 1) for s in cpu1
           if cpu1.get(s) is not None and cpu0.get(s) is not None}
    res = {"detector": args.detector, "stream": stream, "cameras": len(cams),
           "fps": round(len(lat) / span, 2),
           "latency_ms_p50": round(float(np.percentile(lat, 50)), 1) if lat else None,
           "latency_ms_p99": round(float(np.percentile(lat, 99)), 1) if lat else None,
           "dropped_pct": round(100.0 * max(0.0, 1.0 - len(set(frames)) / expected), 1),
           "cpu_pct_per_service": dict(sorted(cpu.items())), "seconds": round(span, 1)}
    print_figures(res, args.json, title=None if args.json else "bench pipeline")
    return 0
