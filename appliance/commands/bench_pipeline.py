"""``appliance bench pipeline``: the live studio, end to end, timed from the trigger.

Runs the live (not lossless) simulated studio -- ``configs/studio.toml`` with
``--detector sim``, ``configs/studio_onnx.toml`` (rendered frames, real networks) with
``--detector onnx`` -- on a private loopback port for ``--seconds`` after a warm-up, and
listens to the last stage's stream: ``smplx`` when the config runs a fitting service, else
``hand_associations`` (the bootstrap, the last stage without fitting; the figures say which).
The warm-up starts once 10 messages of that stream have arrived (up to 300 s: the fitting
service loads its body model and compiles on its first frames).
Latency of a message = host time when it arrives here minus its ``timestamp_ns`` (the trigger
time of its frame set), so it covers grab, detection, association, bootstrap (and fitting).

Prints ``fps`` (last-stage messages per second), ``latency_ms_p50`` / ``latency_ms_p99``,
``publish_latency_ms_p50`` / ``_p99`` (smplx only: the message's ``publish_ns`` minus its
trigger time: the pipeline's own latency, without the delivery to this subscriber), ``dropped_pct`` (triggers in the measured window with no last-stage message, percent),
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
    p.add_argument("--warmup", type=float, default=15.0,
                   help="seconds before measuring, after the first 10 last-stage messages (default 15)")
    p.add_argument("--data", default=None, help="studio dataset (default: generated, 60 frames)")
    p.add_argument("--config", default=None, help="base config (default configs/studio.toml or studio_onnx.toml)")
    p.add_argument("--stream", choices=("auto", "smplx", "hand_associations", "skeletons"), default="auto",
                   help="the stream timed (auto: smplx when the config fits, else hand_associations)")
    p.add_argument("--fps", type=float, default=None,
                   help="the cameras' trigger rate (frames/s; default the config's, 30)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_config(base: dict, data: str, cameras: list[str], port: int, detector: str, fps: float | None = None) -> dict:
    """The live studio config on ``data`` with one sim grabber per camera, no recorders or rerun
    logger; ``fps``: the grabbers' frame rate (frames/s; default the base config's)."""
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
        if fps is not None:
            g["fps"] = float(fps)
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


class LiveStudio:
    """The live simulated studio of ``bench pipeline``, running, with a subscriber timing its last stage.

    ``with LiveStudio(detector="sim", cameras=6) as studio:`` generates the dataset (unless
    ``data``), starts ``appliance up`` on a private loopback port and subscribes to the last
    stage's stream (``stream``: auto = smplx when the config fits) and the heartbeats.
    :meth:`wait` lets it run; :meth:`measure` times one window. ``endpoint`` / ``rig``: where
    other clients connect (its router, ``tcp/127.0.0.1:PORT``).
    """

    def __init__(self, detector: str = "sim", cameras: int = 6, data: str | None = None, config: str | None = None,
                 stream: str = "auto", fps: float | None = None):
        self.detector, self.cameras_wanted, self.data, self.config, self.stream_arg = detector, cameras, data, config, stream
        self.fps = fps  # the grabbers' rate (frames/s; None: the config's)
        self._window: tuple[list, list] | None = None
        self.received = 0                  # last-stage messages since the start
        self.pids: dict[str, int] = {}
        #: the inference service's last heartbeat figures (batches, crops_per_frame_set, frame_sets)
        self.inference_hb: dict | None = None
        self._tmp = self._proc = self._z = None

    def __enter__(self) -> "LiveStudio":
        from appliance.bus import keys
        from appliance.bus.session import BusSettings, open_session
        from appliance.errors import ApplianceError
        from appliance.geometry import CameraGroup
        from appliance.service.config import load_config
        from appliance.sim.playback import rendered_images

        root = Path(__file__).resolve().parents[2]
        base_path = Path(self.config) if self.config else root / "configs" / (
            "studio.toml" if self.detector == "sim" else "studio_onnx.toml")
        base = load_config(base_path)
        self._tmp = tempfile.TemporaryDirectory(prefix="appliance-bench-pipeline-")
        try:
            data = self.data
            if data is None:
                from appliance.commands.sim import generate

                data = str(Path(self._tmp.name) / "studio")
                generate("studio", data, frames=60, seed=0, images=self.detector == "onnx", cameras=self.cameras_wanted)
            self.cams = CameraGroup.load(Path(data) / "calibration.json").names
            if self.detector == "onnx" and rendered_images(data) is None:
                raise ApplianceError(f"{data}: no rendered images (the onnx detector needs `appliance sim --images`)")
            cfg = bench_config(base, data, self.cams, _free_port(), self.detector, self.fps)
            fitting = any(s.get("module", n) == "fitting" for n, s in cfg["services"].items())
            self.stream = self.stream_arg if self.stream_arg != "auto" else ("smplx" if fitting else "hand_associations")
            self.fps_trigger = float(next(s for s in cfg["services"].values()
                                          if s.get("module") == "sim_grabber").get("fps", 30.0))
            cfg_path = Path(self._tmp.name) / "bench.json"
            cfg_path.write_text(json.dumps(cfg))
            env = dict(os.environ)
            env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
            self._proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg_path)],
                                          env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                          start_new_session=True)
            bus = BusSettings.from_dict(cfg["bus"])
            self.endpoint, self.rig = bus.endpoint, bus.rig
            key = {"smplx": keys.smplx, "hand_associations": keys.hand_associations,
                   "skeletons": keys.skeletons}[self.stream](bus.rig)
            deadline = time.monotonic() + 180.0
            while self._z is None:               # the router comes up with the others (slow on a loaded machine)
                time.sleep(2.0)
                self._check_alive("did not start")
                try:
                    self._z = open_session(bus, connect_timeout_s=10.0)
                except ApplianceError:
                    if time.monotonic() > deadline:
                        raise
            self._z.declare_subscriber(key, self._on_last)
            self._z.declare_subscriber(keys.heartbeats(bus.rig), self._on_heartbeat)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self._z is not None:
            self._z.close()
            self._z = None
        if self._proc is not None:
            try:
                os.killpg(self._proc.pid, signal.SIGINT)
                self._proc.wait(timeout=30)
            except ProcessLookupError:
                pass
            except subprocess.TimeoutExpired:
                os.killpg(self._proc.pid, signal.SIGKILL)
                self._proc.wait(timeout=30)
            self._proc = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def _check_alive(self, what: str) -> None:
        from appliance.errors import ApplianceError

        if self._proc.poll() is not None:
            raise ApplianceError(f"the pipeline {what}: {self._proc.stderr.read()[-2000:]}")

    def _on_last(self, sample) -> None:
        from appliance.bus.codec import decode

        now = time.time_ns()
        self.received += 1
        window = self._window
        if window is None:
            return
        try:
            body = decode(bytes(sample.payload.to_bytes()), self.stream)
        except Exception:  # noqa: BLE001 - a bad message is just not counted
            return
        window[0].append((now - int(body["timestamp_ns"])) / 1e6)
        window[1].append(int(body["frame"]))
        if "publish_ns" in body:  # smplx: when the last stage published it (its own latency)
            window[2].append((int(body["publish_ns"]) - int(body["timestamp_ns"])) / 1e6)

    def _on_heartbeat(self, sample) -> None:
        from appliance.bus.codec import decode

        try:
            hb = decode(bytes(sample.payload.to_bytes()), "heartbeat")
        except Exception:  # noqa: BLE001
            return
        self.pids[hb["service"]] = int(hb["pid"])
        if "batches" in hb:                  # the inference service: where its time goes
            self.inference_hb = {k: hb.get(k) for k in ("batches", "crops_per_frame_set", "frame_sets")}

    def wait(self, seconds: float, what: str = "stopped") -> None:
        """Let the studio run ``seconds`` (ApplianceError if it stops meanwhile)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._check_alive(what)
            time.sleep(min(0.2, max(0.0, end - time.monotonic())))

    def wait_flowing(self, messages: int = 10, timeout_s: float = 300.0) -> float:
        """Wait until ``messages`` last-stage messages have arrived (the fitting service loads
        its body model and compiles on its first frames: slow on a loaded machine); returns the
        seconds waited, ApplianceError after ``timeout_s``."""
        from appliance.errors import ApplianceError

        t0 = time.monotonic()
        while self.received < messages:
            if time.monotonic() - t0 > timeout_s:
                raise ApplianceError(f"{self.received} {self.stream} messages within {timeout_s:g} s of the start "
                                     f"(waited for {messages})")
            self.wait(0.2, "stopped before its first outputs")
        return time.monotonic() - t0

    def measure(self, seconds: float) -> dict:
        """One window of ``seconds``: ``fps``, ``latency_ms_p50`` / ``_p99``, ``dropped_pct``,
        ``cpu_pct_per_service`` (percent of one core), ``seconds`` (see the module docstring)."""
        pids = dict(self.pids)
        cpu0 = {s: _cpu_seconds(p) for s, p in pids.items()}
        lat, frames, pub = [], [], []
        t0 = time.monotonic()
        self._window = (lat, frames, pub)
        try:
            self.wait(seconds, "stopped while measuring")
        finally:
            self._window = None
        span = time.monotonic() - t0
        cpu1 = {s: _cpu_seconds(p) for s, p in pids.items()}
        expected = max(1, int(round(span * self.fps_trigger)))
        cpu = {s: round(100.0 * (cpu1[s] - cpu0[s]) / span, 1) for s in cpu1
               if cpu1.get(s) is not None and cpu0.get(s) is not None}
        return {"detector": self.detector, "stream": self.stream, "cameras": len(self.cams),
                "fps": round(len(lat) / span, 2),
                "latency_ms_p50": round(float(np.percentile(lat, 50)), 1) if lat else None,
                "latency_ms_p99": round(float(np.percentile(lat, 99)), 1) if lat else None,
                "publish_latency_ms_p50": round(float(np.percentile(pub, 50)), 1) if pub else None,
                "publish_latency_ms_p99": round(float(np.percentile(pub, 99)), 1) if pub else None,
                "dropped_pct": round(100.0 * max(0.0, 1.0 - len(set(frames)) / expected), 1),
                "cpu_pct_per_service": dict(sorted(cpu.items())), "seconds": round(span, 1),
                "trigger_fps": self.fps_trigger,
                **({"inference": self.inference_hb} if self.inference_hb else {})}


def run(args) -> int:
    from appliance.commands._common import print_figures

    if args.fps is not None and not 0 < args.fps <= 1000:
        from appliance.errors import ApplianceError

        raise ApplianceError(f"--fps {args.fps}: must be in (0, 1000]")
    with LiveStudio(args.detector, args.cameras, args.data, args.config, args.stream, fps=args.fps) as studio:
        studio.wait_flowing()
        studio.wait(args.warmup, "stopped during the warm-up")
        res = studio.measure(args.seconds)
    print_figures(res, args.json, title=None if args.json else "bench pipeline")
    return 0
