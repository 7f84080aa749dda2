"""``appliance bench clients``: how much N concurrent stream clients slow the live pipeline.

Runs the live simulated studio of ``appliance bench pipeline`` (appliance.commands.bench_pipeline
.LiveStudio: sim grabbers at 30 Hz or ``--fps``, sim detector, association, bootstrap, fitting, on a private
loopback router) and measures it in alternating windows of ``--seconds`` without and with
``--subscribers`` client processes: each is a separate OS process running
:class:`appliance.client.StudioClient` (decodes every ``smplx`` message into frames), connected
to the studio's router over loopback TCP, as remote clients are. Windows go in ABBA order
(without, with, with, without, ...; ``--pairs`` of each), and a window starts ``--settle``
seconds after the clients were started (all of them receiving) or stopped, so start-up is not
measured. Medians over the windows of each kind give:

- ``fps_without`` / ``fps_with``: smplx messages per second at the bench's own subscriber;
- ``latency_ms_p50_without`` / ``_with`` (and p99): trigger to smplx arrival, ms;
- ``cpu_pipeline_pct_without`` / ``_with``: CPU of the studio's processes (router included), %
  of one core; ``cpu_router_pct_*`` the router's alone (it does the fan-out);
- ``publish_latency_ms_p50_without`` / ``_with``: trigger to the smplx publication (the
  message's ``publish_ns``): the pipeline's own latency;
- ``fps_slowdown_pct`` = 100 (1 - fps_with / fps_without); ``publish_latency_slowdown_pct`` =
  100 (publish latency with / without - 1) on the p50; ``slowdown_pct`` = the larger of the two
  (0 or more: the target is <= 5): how much the clients slow the pipeline;
  ``latency_slowdown_pct``: the same on the delivery latency at the bench's own subscriber
  (which wakes with the clients on the same cores: on a host with fewer idle cores than
  clients it rises with the clients' own work, not the pipeline's);
- per client (in the "with" windows): ``subscriber_fps`` (frames received per second),
  ``subscriber_latency_ms_p50``, ``subscriber_cpu_pct`` (% of one core),
  ``subscribers_cpu_pct_of_host`` (all of them, % of the host's cores: what they take from the
  pipeline on a host without idle cores), ``subscriber_frames`` (frames each received from its
  start to the last window), ``every_subscriber_received`` (each of them > 0);
- ``windows``: every window's raw figures, in order; ``load_avg``: the host's 1-minute load
  average at the start and the end (figures on a busy host are noisy).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("clients", help="pipeline slowdown from N concurrent smplx client processes",
                                   description=__doc__)
    p.add_argument("--subscribers", type=int, default=8, help="client processes (default 8)")
    p.add_argument("--seconds", type=float, default=10.0, help="seconds per measured window (default 10)")
    p.add_argument("--pairs", type=int, default=3, help="windows of each kind, ABBA order (default 3)")
    p.add_argument("--warmup", type=float, default=10.0, help="seconds after the first 10 smplx messages (default 10)")
    p.add_argument("--settle", type=float, default=2.0, help="seconds after clients start or stop (default 2)")
    p.add_argument("--cameras", type=int, default=6, help="cameras of the generated studio (default 6)")
    p.add_argument("--detector", choices=("sim", "onnx"), default="sim", help="sim detector or the real networks")
    p.add_argument("--fps", type=float, default=None,
                   help="cameras' frame rate (default the config's, 30): below what the host sustains, the "
                   "clients' effect is not hidden by a saturated pipeline")
    p.add_argument("--config", default=None, help="base config (default configs/studio.toml)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


class Subscribers:
    """``n`` client processes (this module run as ``__main__``) on ``endpoint``/``rig``.

    Protocol on their pipes: a client prints ``ready`` once it has a frame; for each ``mark``
    line on its stdin it prints one JSON line ``{"received", "rejected", "latency_ms_p50"
    (since the last mark), "cpu_s" (its CPU time), "t"}``; stdin closed: it exits."""

    def __init__(self, n: int, endpoint: str, rig: str):
        self.n, self.endpoint, self.rig = n, endpoint, rig
        self.procs: list[subprocess.Popen] = []
        self._errs: list = []

    def start(self, timeout_s: float = 180.0) -> float:
        """Start the processes and wait until every one has received a frame; returns seconds."""
        from appliance.errors import ApplianceError

        root = Path(__file__).resolve().parents[2]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
        t0 = time.monotonic()
        self._errs = [tempfile.TemporaryFile("w+") for _ in range(self.n)]   # a full pipe would block a client
        self.procs = [subprocess.Popen([sys.executable, "-m", "appliance.commands.bench_clients", self.endpoint,
                                        self.rig], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       stderr=err, text=True, bufsize=1)
                      for err in self._errs]
        for i, p in enumerate(self.procs):
            line = _readline(p, max(1.0, timeout_s - (time.monotonic() - t0)))
            if line != "ready":
                self._errs[i].seek(0)
                err = self._errs[i].read()[-1500:]
                self.stop()
                raise ApplianceError(f"client process {i} did not receive a frame within {timeout_s:g} s: "
                                     f"{line!r} {err}")
        return time.monotonic() - t0

    def mark(self) -> list[dict]:
        """Every client's counters now."""
        from appliance.errors import ApplianceError

        for p in self.procs:
            p.stdin.write("mark\n")
            p.stdin.flush()
        out = []
        for i, p in enumerate(self.procs):
            line = _readline(p, 30.0)
            try:
                out.append(json.loads(line))
            except (TypeError, ValueError):
                raise ApplianceError(f"client process {i} stopped answering ({line!r})") from None
        return out

    def stop(self) -> None:
        for p in self.procs:
            try:
                p.stdin.close()
            except OSError:
                pass
        for p in self.procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=15)
        for f in self._errs:
            f.close()
        self.procs, self._errs = [], []


def _readline(proc: subprocess.Popen, timeout_s: float) -> str | None:
    import select

    end = time.monotonic() + timeout_s
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return None
        ready, _, _ = select.select([proc.stdout], [], [], left)
        if ready:
            line = proc.stdout.readline()
            return line.strip() if line else None


def _median(values):
    values = [v for v in values if v is not None]
    return round(statistics.median(values), 2) if values else None


def run(args) -> int:
    from appliance.commands._common import print_figures
    from appliance.commands.bench_pipeline import LiveStudio
    from appliance.errors import ApplianceError

    if args.subscribers < 1 or args.pairs < 1 or args.seconds <= 0:
        raise ApplianceError("bench clients: --subscribers, --pairs and --seconds must be positive")
    load0 = os.getloadavg()[0]
    plan = []
    for k in range(args.pairs):        # ABBA: without, with, with, without, without, with ...
        plan += [0, args.subscribers] if k % 2 == 0 else [args.subscribers, 0]
    windows, per_client = [], [[] for _ in range(args.subscribers)]
    with LiveStudio(args.detector, args.cameras, None, args.config, "smplx", fps=args.fps) as studio:
        waited = studio.wait_flowing()
        studio.wait(args.warmup, "stopped during the warm-up")
        subs = Subscribers(args.subscribers, studio.endpoint, studio.rig)
        try:
            for n in plan:
                if n and not subs.procs:
                    subs.start()
                    studio.wait(args.settle)
                elif not n and subs.procs:
                    subs.stop()
                    studio.wait(args.settle)
                before = subs.mark() if n else None
                w = studio.measure(args.seconds)
                w["subscribers"] = n
                w["cpu_pipeline_pct"] = round(sum(w["cpu_pct_per_service"].values()), 1)
                w["cpu_router_pct"] = w["cpu_pct_per_service"].get("router")
                if n:
                    after = subs.mark()
                    for i, (a, b) in enumerate(zip(before, after)):
                        dt = max(1e-6, b["t"] - a["t"])
                        per_client[i].append({"fps": (b["received"] - a["received"]) / dt,
                                              "latency_ms_p50": b["latency_ms_p50"],
                                              "cpu_pct": 100.0 * (b["cpu_s"] - a["cpu_s"]) / dt,
                                              "rejected": b["rejected"], "received": b["received"]})
                    w["subscriber_fps_min"] = round(min(c[-1]["fps"] for c in per_client), 2)
                windows.append(w)
        finally:
            subs.stop()
    without = [w for w in windows if w["subscribers"] == 0]
    with_ = [w for w in windows if w["subscribers"]]
    fig = {"subscribers": args.subscribers}
    for name, ws in (("without", without), ("with", with_)):
        fig[f"fps_{name}"] = _median([w["fps"] for w in ws])
        fig[f"latency_ms_p50_{name}"] = _median([w["latency_ms_p50"] for w in ws])
        fig[f"latency_ms_p99_{name}"] = _median([w["latency_ms_p99"] for w in ws])
        fig[f"publish_latency_ms_p50_{name}"] = _median([w["publish_latency_ms_p50"] for w in ws
                                                         if w.get("publish_latency_ms_p50") is not None])
        fig[f"dropped_pct_{name}"] = _median([w["dropped_pct"] for w in ws])
        fig[f"cpu_pipeline_pct_{name}"] = _median([w["cpu_pipeline_pct"] for w in ws])
        fig[f"cpu_router_pct_{name}"] = _median([w["cpu_router_pct"] for w in ws])
    fps_slow = 100.0 * (1.0 - fig["fps_with"] / fig["fps_without"]) if fig["fps_without"] else None
    lat_a, lat_b = fig["latency_ms_p50_without"], fig["latency_ms_p50_with"]
    lat_slow = 100.0 * (lat_b / lat_a - 1.0) if lat_a and lat_b is not None else None
    pub_a, pub_b = fig["publish_latency_ms_p50_without"], fig["publish_latency_ms_p50_with"]
    pub_slow = 100.0 * (pub_b / pub_a - 1.0) if pub_a and pub_b is not None else None
    # the pipeline: its rate and its own latency (to the smplx publication); the delivery to the
    # bench's subscriber, which competes with the clients for the same cores at the same instant,
    # is reported apart (latency_slowdown_pct); without publish times, delivery it is
    pipeline_lat = pub_slow if pub_slow is not None else lat_slow
    known = [v for v in (fps_slow, pipeline_lat) if v is not None]
    fig["slowdown_pct"] = round(max(0.0, *known), 2) if known else None
    fig["fps_slowdown_pct"] = round(fps_slow, 2) if fps_slow is not None else None
    fig["publish_latency_slowdown_pct"] = round(pub_slow, 2) if pub_slow is not None else None
    fig["latency_slowdown_pct"] = round(lat_slow, 2) if lat_slow is not None else None
    fig["subscriber_fps"] = [_median([c["fps"] for c in cs]) for cs in per_client]
    fig["subscriber_latency_ms_p50"] = [_median([c["latency_ms_p50"] for c in cs]) for cs in per_client]
    fig["subscriber_cpu_pct"] = [_median([c["cpu_pct"] for c in cs]) for cs in per_client]
    cpus = [c for c in fig["subscriber_cpu_pct"] if c is not None]
    fig["subscribers_cpu_pct_of_host"] = round(sum(cpus) / (os.cpu_count() or 1), 2) if cpus else None
    fig["subscriber_rejected"] = sum(cs[-1]["rejected"] for cs in per_client if cs)
    fig["subscriber_frames"] = [cs[-1]["received"] if cs else 0 for cs in per_client]
    fig["every_subscriber_received"] = all(n > 0 for n in fig["subscriber_frames"])
    fig.update({"seconds_per_window": args.seconds, "pairs": args.pairs, "detector": args.detector,
                "cameras": args.cameras, "camera_fps": studio.fps_trigger, "first_output_after_s": round(waited, 1),
                "load_avg": [round(load0, 2), round(os.getloadavg()[0], 2)], "windows": windows})
    print_figures(fig, args.json, title=None if args.json else "bench clients")
    return 0


def _subscriber_main(endpoint: str, rig: str) -> int:
    """One client process of :class:`Subscribers` (the protocol is in its docstring)."""
    import threading

    from appliance.client import StudioClient

    lat: list[float] = []
    lock = threading.Lock()
    ready = threading.Event()

    def on_frame(frame):
        with lock:
            lat.append(frame.latency_ms)
        ready.set()

    with StudioClient(endpoint, rig, timeout_s=60.0, queue_size=4) as studio:
        studio.on_frame(on_frame)
        ready.wait()
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() != "mark":
                continue
            with lock:
                recent, lat[:] = list(lat), []
            cpu = os.times()
            print(json.dumps({"received": studio.received, "rejected": studio.rejected,
                              "latency_ms_p50": statistics.median(recent) if recent else None,
                              "cpu_s": cpu.user + cpu.system, "t": time.monotonic()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_subscriber_main(sys.argv[1], sys.argv[2]))
