"""Fault injection on a live appliance: ``appliance soak`` (appliance/commands/soak.py).

:func:`soak` starts ``appliance up`` on a copy of a live config (a fresh loopback port, its own
rig name, outputs in a temporary folder, no rerun logger) and, while the stream runs,

- kills a random service or the router (SIGKILL) every ``kill_every_s`` seconds and measures
  how long until it is back (a new process heartbeating) and the output stream flows again;
- sends malformed messages (random bytes, truncated and wrong-type messages, calibrations that
  do not fit the rig or hold NaN) at ``garbage_rate`` per second and an oversized one (more
  than the services' ``max_message_mb``) every ``oversized_every_s`` seconds on the services'
  input keys, and every ``burst_every_s`` seconds a burst of ``burst`` at once on the body
  detections, after 1.5 s of quiet, measuring how many the association rejected
  (``burst_rejected_pct_min``) and its output frames in the second after the burst against
  the second before (``burst_frames_pct_min``) -- all on the loopback endpoint only, at these
  bounded rates;
- watches the track ids: an id that was gone for more than a second and comes back more than
  a metre away is counted in ``ids_reused`` (per session ``epoch``);
- samples the services' resident memory (RSS, /proc).

It returns ``{"kills", "recovered", "max_recovery_s", "frames_lost_pct", "rejected",
"rss_growth_pct", "stuck", ...}``: kills done and recovered (within ``recover_timeout_s``), the
longest recovery, the output frames missing (gaps in the skeletons' frame numbers, over the
whole run, kills included; a looping source's wrap is no gap), messages the services rejected, the growth of the services' total
RSS from the first to the last quarter of the run, and ``stuck``: services whose process is up
but silent, plus 1 if the output stream has stopped, plus processes left after the stop.
"""

from __future__ import annotations

import copy
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from appliance.bus import keys
from appliance.bus.codec import decode, encode
from appliance.bus.session import BusSettings, free_local_port, open_session
from appliance.errors import ApplianceError

REPO = Path(__file__).resolve().parents[2]
#: modules left out of a soak run (heavy outputs that need no fault test of their own)
SKIP_MODULES = ("rerun_logger",)


def soak_config(cfg: dict, workdir: Path, max_message_mb: float = 8.0) -> dict:
    """A copy of a live ``cfg`` for a soak run: fresh loopback port, rig ``soak``, outputs in
    ``workdir``, quick restarts and no crash-loop limit (the kills are deliberate)."""
    out = copy.deepcopy(cfg)
    out["mode"] = "live"
    out["bus"] = dict(out.get("bus", {}), rig="soak", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    out["supervisor"] = dict(out.get("supervisor", {}), status=False, restart_backoff_s=0.2,
                             restart_backoff_max_s=1.0, max_restarts=0, stop_timeout_s=3.0)
    services = out.get("services", {})
    for name in [n for n, s in services.items() if s.get("module", n) in SKIP_MODULES]:
        del services[name]
    for name, sec in services.items():
        module = sec.get("module", name)
        sec["mode"] = "live"
        sec.setdefault("log_level", "ERROR")
        sec["max_message_mb"] = max_message_mb
        sec.pop("eos_from", None)
        sec.pop("sink", None)
        if module == "recorder":
            sec["out"] = str(workdir / f"{name}.jsonl")
            sec.pop("stats_out", None)
        if module == "association":
            sec.pop("state_file", None)
    return out


class _Monitor:
    """The soak's bus client: heartbeats, output frames, garbage to send."""

    def __init__(self, bus: BusSettings):
        self.bus = bus
        self.lock = threading.Lock()
        self.hb: dict[str, dict] = {}          # service -> latest heartbeat (+ received)
        self.rejected: dict[tuple[str, int], int] = {}  # (service, pid) -> rejected count
        self.frames = 0          # output frames received
        self.lost = 0            # gaps in their frame numbers (a looping source wraps: no gap)
        self.last_frame: int | None = None
        self.last_frame_t = 0.0
        self.frame_times: deque = deque(maxlen=2000)
        self.tracks: dict[tuple, tuple[float, np.ndarray]] = {}   # (epoch, id) -> (last seen, position)
        self.ids_reused = 0
        self.epochs: set = set()

    def on_heartbeat(self, sample):
        try:
            hb = decode(sample.payload.to_bytes(), "heartbeat")
        except Exception:  # noqa: BLE001
            return
        with self.lock:
            self.hb[hb["service"]] = dict(hb, received=time.monotonic())
            self.rejected[(hb["service"], hb["pid"])] = hb["rejected"]

    def on_skeletons(self, sample):
        try:
            body = decode(sample.payload.to_bytes(), "skeletons")
        except Exception:  # noqa: BLE001
            return
        with self.lock:
            f = int(body["frame"])
            if self.last_frame is not None and f > self.last_frame:
                self.lost += f - self.last_frame - 1
            self.last_frame = f
            self.frames += 1
            now = time.monotonic()
            self.last_frame_t = now
            self.frame_times.append(now)
            epoch = body.get("epoch")
            self.epochs.add(epoch)
            for person in body["people"]:
                xyz = np.asarray(person["joints"])[:, :3]
                ok = np.isfinite(xyz).all(axis=1)
                if not ok.any():
                    continue
                pos = xyz[ok].mean(axis=0)
                key = (epoch, int(person["id"]))
                seen = self.tracks.get(key)
                # an id that was gone for a while and comes back far away names another person
                if seen is not None and now - seen[0] > 1.0 and np.linalg.norm(pos - seen[1]) > 1.0:
                    self.ids_reused += 1
                self.tracks[key] = (now, pos)

    def frames_between(self, t0: float, t1: float) -> int:
        with self.lock:
            return sum(1 for t in self.frame_times if t0 <= t < t1)


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            if (p / "stat").read_text().rsplit(")", 1)[1].split()[1] == str(pid):
                out.append(int(p.name))
        except (OSError, IndexError):
            pass
    return out


def _garbage(rng: random.Random, kind: str, valid: dict[str, bytes]) -> bytes:
    if kind == "random":
        return rng.randbytes(rng.randint(1, 2000))
    if kind == "truncated":
        data = rng.choice(list(valid.values()))
        return data[: rng.randint(1, max(1, len(data) - 1))]
    if kind == "wrong_type":
        return valid["heartbeat"]
    return valid[rng.choice(("calibration_bad", "calibration_small"))]


def soak(cfg: dict, minutes: float, seed: int = 0, kill_every_s: float = 20.0, garbage_rate: float = 20.0,
         burst: int = 500, burst_every_s: float = 30.0, oversized_every_s: float = 30.0,
         recover_timeout_s: float = 60.0, warmup_s: float = 240.0, log=print) -> dict:
    """Run the soak (see module docstring) for ``minutes``; returns its figures."""
    rng = random.Random(seed)
    workdir = Path(tempfile.mkdtemp(prefix="appliance-soak-"))
    run_cfg = soak_config(cfg, workdir)
    cfg_path = workdir / "soak-config.json"
    cfg_path.write_text(json.dumps(run_cfg, indent=2))
    bus = BusSettings.from_dict(run_cfg["bus"])
    services = [n for n in run_cfg["services"]]
    has_router = bool(run_cfg["supervisor"].get("router", True))
    names = services + (["router"] if has_router and "router" not in services else [])
    up = subprocess.Popen([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg_path)], cwd=str(REPO),
                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    threading.Thread(target=lambda: err_lines.extend(up.stderr), daemon=True).start()
    mon = _Monitor(bus)
    figures = {"kills": 0, "recovered": 0, "max_recovery_s": 0.0, "frames_lost_pct": 0.0, "rejected": 0,
               "rss_growth_pct": 0.0, "stuck": 0}
    recoveries: list[float] = []
    recovery_by: dict[str, float] = {}
    bursts: list[dict] = []
    kills_by: dict[str, int] = {}
    rss: list[tuple[float, int]] = []
    sent = {"garbage": 0, "burst": 0, "oversized": 0}
    try:
        t_start = time.monotonic()
        while True:  # the router first
            try:
                session = open_session(bus, "client", connect_timeout_s=2.0)
                break
            except ApplianceError:
                if up.poll() is not None or time.monotonic() - t_start > warmup_s:
                    raise ApplianceError("the appliance did not start:\n" + "".join(err_lines[-20:])) from None
        with session:
            session.declare_subscriber(keys.heartbeats(bus.rig), mon.on_heartbeat)
            session.declare_subscriber(keys.skeletons(bus.rig), mon.on_skeletons)
            calib_key = keys.calibration(bus.rig)
            targets = [keys.body_detections(bus.rig), keys.skeletons(bus.rig), calib_key]
            targets += [keys.camera_frame(bus.rig, sec["camera"]) for sec in run_cfg["services"].values()
                        if "camera" in sec][:2]
            valid = _valid_messages()
            # ready: every service heartbeating and the output flowing
            deadline = time.monotonic() + warmup_s
            while time.monotonic() < deadline:
                with mon.lock:
                    ready = all(n in mon.hb for n in names) and mon.frames
                if ready:
                    break
                if up.poll() is not None:
                    raise ApplianceError("appliance up exited:\n" + "".join(err_lines[-20:]))
                time.sleep(0.2)
            else:
                with mon.lock:
                    missing = [n for n in names if n not in mon.hb]
                raise ApplianceError(f"the appliance was not running after {warmup_s:.0f} s (silent: {missing}, "
                                     f"frames: {mon.frames})")
            log(f"soak: running {minutes:g} min on {bus.endpoint} ({len(names)} processes)")
            with mon.lock:
                mon.frames, mon.lost = 0, 0
            t0 = time.monotonic()
            t_end = t0 + 60.0 * minutes
            next_kill = t0 + kill_every_s * (0.5 + rng.random())
            next_burst = t0 + burst_every_s * rng.random()
            next_big = t0 + oversized_every_s * rng.random()
            next_rss = t0
            pending = None  # (name, old pid, t_kill)
            last_kill = t0
            probe = None    # a burst probe: quiet, burst, measure
            assoc = [n for n, sec in run_cfg["services"].items() if sec.get("module", n) == "association"]
            det_key = keys.body_detections(bus.rig)

            def assoc_rejected():
                with mon.lock:
                    return sum(v for (n, _), v in mon.rejected.items() if n in assoc)

            while time.monotonic() < t_end and up.poll() is None:
                now = time.monotonic()
                # burst probes: quiet 1.5 s, `burst` garbage messages on the detections at once, then
                # (2.5 s later) how many the association rejected and how many frames came out in the
                # second after the burst, against the second before it
                if probe is None and now >= next_burst and pending is None and now - last_kill > 4.0 and assoc:
                    probe = {"t": now + 1.5, "phase": "quiet"}
                if probe is not None and probe["phase"] == "quiet" and now >= probe["t"]:
                    probe.update(phase="sent", r0=assoc_rejected(), before=mon.frames_between(now - 1.0, now))
                    for _ in range(burst):
                        session.put(det_key, rng.randbytes(rng.randint(1, 200)))
                    sent["burst"] += burst
                    probe["t"] = now
                if probe is not None and probe["phase"] == "sent" and now >= probe["t"] + 2.5:
                    after = mon.frames_between(probe["t"], probe["t"] + 1.0)
                    bursts.append({"rejected_pct": round(100.0 * (assoc_rejected() - probe["r0"]) / burst, 1),
                                   "frames_pct": round(100.0 * after / probe["before"], 1) if probe["before"] else None,
                                   "frames_before": probe["before"], "frames_after": after})
                    probe = None
                    next_burst = now + burst_every_s
                if probe is not None:
                    time.sleep(0.05)
                    continue
                # garbage at a bounded rate
                for _ in range(rng.randint(0, max(1, int(2 * garbage_rate * 0.05)))):
                    kind = rng.choice(("random", "truncated", "wrong_type", "calibration"))
                    session.put(calib_key if kind == "calibration" else rng.choice(targets), _garbage(rng, kind, valid))
                    sent["garbage"] += 1
                if now >= next_burst and not assoc:
                    key = rng.choice(targets)
                    for _ in range(burst):
                        session.put(key, rng.randbytes(rng.randint(1, 200)))
                    sent["burst"] += burst
                    next_burst = now + burst_every_s
                if now >= next_big:
                    session.put(rng.choice(targets), bytes(int(run_cfg["services"][services[0]]["max_message_mb"]
                                                               * 2**20) + 1024))
                    sent["oversized"] += 1
                    next_big = now + oversized_every_s
                if now >= next_rss:
                    total = sum(_rss_kb(p) for p in _children(up.pid))
                    if total:
                        rss.append((now - t0, total))
                    next_rss = now + 2.0
                # kills, one at a time
                if pending is not None:
                    took = _recovered(mon, pending)
                    if took is not None:
                        recoveries.append(took)
                        recovery_by[pending["name"]] = max(recovery_by.get(pending["name"], 0.0), round(took, 3))
                        figures["recovered"] += 1
                        pending = None
                    elif now - pending["t_kill"] > recover_timeout_s:
                        log(f"soak: {pending['name']} did not recover within {recover_timeout_s:.0f} s")
                        pending = None
                elif now >= next_kill:
                    name = rng.choice(names)
                    with mon.lock:
                        pid = mon.hb.get(name, {}).get("pid")
                    if pid:
                        try:
                            os.kill(pid, signal.SIGKILL)
                            figures["kills"] += 1
                            kills_by[name] = kills_by.get(name, 0) + 1
                            pending = {"name": name, "pid": pid, "t_kill": time.monotonic(), "t_back": None}
                            last_kill = pending["t_kill"]
                        except ProcessLookupError:
                            pass
                    next_kill = now + kill_every_s * (0.5 + rng.random())
                time.sleep(0.05)
            if up.poll() is not None:
                raise ApplianceError("appliance up exited during the soak:\n" + "".join(err_lines[-20:]))
            while pending is not None and time.monotonic() - pending["t_kill"] < recover_timeout_s:
                took = _recovered(mon, pending)  # the last kill: give it its time
                if took is not None:
                    recoveries.append(took)
                    recovery_by[pending["name"]] = max(recovery_by.get(pending["name"], 0.0), round(took, 3))
                    figures["recovered"] += 1
                    break
                time.sleep(0.05)
            time.sleep(1.0)
            now = time.monotonic()
            with mon.lock:
                received, lost = mon.frames, mon.lost
                last_frame_t = mon.last_frame_t
                silent = [n for n in names if now - mon.hb.get(n, {}).get("received", 0.0) > 5.0]
                figures["rejected"] = sum(mon.rejected.values())
            figures["frames_lost_pct"] = 100.0 * lost / (received + lost) if received + lost else 100.0
            figures["frames"] = received
            figures["stuck"] = len(silent) + (1 if now - last_frame_t > 5.0 else 0)
            if silent:
                log(f"soak: silent services at the end: {silent}")
    finally:
        children = _children(up.pid) if up.poll() is None else []
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                up.kill()
                up.wait()
        time.sleep(0.5)
        left = [p for p in children if _alive(p)]
        for p in left:
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
        figures["stuck"] += len(left)
        import shutil

        shutil.rmtree(workdir, ignore_errors=True)
    figures["max_recovery_s"] = round(max(recoveries), 3) if recoveries else 0.0
    if len(rss) >= 4:
        q = max(1, len(rss) // 4)
        early = sorted(v for _, v in rss[:q])[q // 2]
        late = sorted(v for _, v in rss[-q:])[q // 2]
        figures["rss_growth_pct"] = round(100.0 * (late - early) / early, 2)
    figures["frames_lost_pct"] = round(figures["frames_lost_pct"], 2)
    figures.update({"ids_reused": mon.ids_reused, "epochs": len(mon.epochs - {None}),
                    "bursts": len(bursts),
                    "burst_rejected_pct_min": min((b["rejected_pct"] for b in bursts), default=None),
                    "burst_frames_pct_min": min((b["frames_pct"] for b in bursts if b["frames_pct"] is not None),
                                                default=None),
                    "burst_detail": bursts[:20], "max_recovery_s_by_service": recovery_by})
    figures.update({"minutes": minutes, "kills_by_service": kills_by, "sent": sent,
                    "rss_mb_end": round(rss[-1][1] / 1024, 1) if rss else 0.0})
    return figures


def _recovered(mon: _Monitor, pending: dict) -> float | None:
    """Seconds from the kill until the killed service was back (a new process heartbeating
    ready or running) and an output frame arrived after that; None while not yet."""
    with mon.lock:
        hb = mon.hb.get(pending["name"], {})
        if pending["t_back"] is None and hb.get("pid") not in (None, pending["pid"]) \
                and hb.get("state") in ("ready", "running"):
            pending["t_back"] = hb["received"]
        if pending["t_back"] is not None and mon.last_frame_t > pending["t_back"]:
            return mon.last_frame_t - pending["t_kill"]
    return None


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _valid_messages() -> dict[str, bytes]:
    import numpy as np

    hb = encode("heartbeat", {"service": "intruder", "pid": 1, "state": "ready", "mode": "live", "uptime_s": 0.0,
                              "msgs_in": 0, "msgs_out": 0, "dropped": 0, "rejected": 0, "errors": 0,
                              "latency_ms": 0.0, "latency_ms_max": 0.0, "fps": 0.0, "last_error": ""})
    cam = {"name": "intruder", "K": np.diag([500.0, 500.0, 1.0]), "R": np.eye(3), "t": np.zeros(3),
           "width": 640, "height": 480, "dist": np.zeros(5)}
    good_calib = encode("calibration", {"cameras": [cam]})  # a one-camera rig: does not fit
    import msgpack

    from appliance.bus.codec import _default

    nan_cam = dict(cam, K=np.full((3, 3), np.nan))
    bad_calib = msgpack.packb({"type": "calibration", "v": 1, "body": {"cameras": [nan_cam]}}, default=_default,
                              use_bin_type=True)
    return {"heartbeat": hb, "calibration_small": good_calib, "calibration_bad": bad_calib}
