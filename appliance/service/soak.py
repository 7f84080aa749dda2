"""Fault injection on a live appliance: ``appliance soak`` (appliance/commands/soak.py).

:func:`soak` starts ``appliance up`` on a copy of a live config (a fresh loopback port, its own
rig name, outputs in a temporary folder, no rerun logger) and, while the stream runs,

- kills a random service or the router (SIGKILL) every ``kill_every_s`` seconds and measures
  the recovery: seconds from the kill until *that service's output* flows again -- the first
  heartbeat of its new process counting a published message (services send one at their
  first output), for a service that publishes nothing (a recorder) one counting handled
  input, for the router the first skeletons frame after a new router came up
  (``max_recovery_s``, per service in ``max_recovery_s_by_service``);
- sends malformed messages (random bytes, truncated and wrong-type messages, calibrations that
  do not fit the rig or hold NaN) at ``garbage_rate`` per second and an oversized one (more
  than the services' ``max_message_mb``) every ``oversized_every_s`` seconds on the services'
  input keys, and every ``burst_every_s`` seconds a burst of ``burst`` at once on the body
  detections (sent blocking: Zenoh drops none on the way), after 1.5 s of quiet, measuring
  how many the association rejected (read once its heartbeats count them all, at most 6 s)
  (``burst_rejected_pct_min``) and, of the valid body detections that arrived in the second
  after the burst, how many came out as skeletons (matched by frame number:
  ``burst_frames_pct_min``; the same for the quiet second before the burst:
  ``burst_frames_pct_before_min``, what the machine does without garbage; and the skeletons
  count of the second after against the second before: ``burst_output_ratio_pct_min``,
  which also moves with the upstream rate) -- all on the loopback endpoint only, at these
  bounded rates; each burst is printed (``burst_detail`` in the figures);
- watches the track ids: with the simulator's ground truth (``groundtruth.npz`` of the sim
  grabbers' dataset; scene frame of a trigger as the grabbers play it, appliance.sim.playback) every published person is
  matched to the nearest true person (mean distance over its triangulated BODY25 joints, at
  most ``GT_MATCH_M``), and a track id (per session ``epoch``) matched to a second true
  person is counted once in ``ids_reused`` (an id that names another person; details in
  ``ids_reused_detail``, the share of published persons matched in ``gt_matched_pct``);
  without ground truth, an id that was gone for more than a second and comes back more than
  a metre away is counted (``ids_reused_source``: "ground_truth" or "jumps");
- watches the fitted shapes: a tracked person's ``shape`` in the smplx stream is held after its
  first ``shape_frames`` fits (the config's ``[fitting]``); ``shape_changes`` counts the times a held
  shape changed under the same (epoch, id) -- a restarted fitting service that estimated the
  shape again (``shapes_held``: the persons whose shape was held);
- samples the resident memory (RSS, /proc) of every service process (warm spares apart, as
  ``NAME~standby``) every 2 s;
- at the end reads what the skeleton recorder and a stream recorder of skeletons wrote (the
  file and its segments): ``recorded_pct``, per recorder, the share of the skeleton frames
  the soak received that its files hold (the kills' downtime is the only loss: a restart
  continues the file, appliance.service.output_files; see :func:`recorded_pct`).

It returns ``{"kills", "recovered", "max_recovery_s", "frames_lost_pct", "rejected",
"rss_growth_pct", "stuck", ...}``: kills done and recovered (within ``recover_timeout_s``), the
longest recovery, the output frames missing (gaps in the skeletons' frame numbers, over the
whole run, kills included; a looping source's wrap is no gap), messages the services rejected,
the growth of the services' RSS (``rss_growth_pct``: of processes past a warm-up window,
``rss_warmup_s``, last quarter against first quarter; the plain total in
``rss_growth_pct_total``; per service in ``rss_by_service``, see :func:`_rss_figures`), and
``stuck``: services whose process is up but silent, plus 1 if the output stream has stopped,
plus processes left after the stop.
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
from appliance.service.base import message_prefix
from appliance.sim.playback import scene_frame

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
        if module == "stream_recorder":
            sec["out"] = str(workdir / f"{name}.msgpack")
        if module == "association":
            sec.pop("state_file", None)
    return out


#: a published person is the true person whose BODY25 joints are this close on average (m)
GT_MATCH_M = 0.25


def load_ground_truth(run_cfg: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """``(joints (T, P, 25, 3) metres world, present (T, P))`` of the sim grabbers' dataset
    (its ``groundtruth.npz``), or None when the config has no simulated dataset with one."""
    for sec in run_cfg.get("services", {}).values():
        data = sec.get("dataset") if sec.get("module") in ("sim_grabber", "sim_detector") else None
        path = Path(str(data)) / "groundtruth.npz" if data else None
        if path is not None and path.is_file():
            try:
                with np.load(path) as gt:
                    return np.asarray(gt["joints_body25"], float), np.asarray(gt["present"], bool)
            except (OSError, KeyError, ValueError):
                return None
    return None


def sim_loop(run_cfg: dict) -> str:
    """The sim grabbers' ``loop`` setting (appliance.sim.playback; default "wrap")."""
    for sec in run_cfg.get("services", {}).values():
        if sec.get("module") == "sim_grabber":
            return str(sec.get("loop", "wrap"))
    return "wrap"


class _Monitor:
    """The soak's bus client: heartbeats, output frames, garbage to send."""

    def __init__(self, bus: BusSettings, ground_truth: tuple[np.ndarray, np.ndarray] | None = None,
                 loop: str = "wrap"):
        self.bus = bus
        self.gt = ground_truth
        self.loop = loop          # how the sim grabbers map a trigger to a scene frame
        self.gt_of: dict[tuple, int] = {}       # (epoch, id) -> the true person it was first matched to
        self.ids_reused_detail: list[dict] = []
        self._reuses: set[tuple] = set()       # (track key, true person) already counted
        self.gt_checked = 0                     # published persons compared with the ground truth
        self.gt_matched = 0                     # ... of them within GT_MATCH_M of a true person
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
        #: (service, pid) -> first time its heartbeat said ready / handled input / published output
        self.first: dict[tuple[str, int], dict[str, float]] = {}
        #: (arrival time, frame) of the valid body detections and of the skeletons (burst probes)
        self.det_times: deque = deque(maxlen=4000)
        self.skel_seen: deque = deque(maxlen=4000)
        self.skel_frames: list[int] = []  # every skeletons frame number received (recorded_pct)
        self._det_prefix = message_prefix("body_detections")
        #: (epoch, id) -> [fits seen, the held shape or None]; shape changes of held shapes
        self.shapes: dict[tuple, list] = {}
        self.shape_changes = 0
        self.shape_held_after = 11   # fits after which a shape is held (shape_frames + 1; see soak())

    def on_heartbeat(self, sample):
        try:
            hb = decode(sample.payload.to_bytes(), "heartbeat")
        except Exception:  # noqa: BLE001
            return
        now = time.monotonic()
        with self.lock:
            self.hb[hb["service"]] = dict(hb, received=now)
            self.rejected[(hb["service"], hb["pid"])] = hb["rejected"]
            first = self.first.setdefault((hb["service"], hb["pid"]), {})
            if hb["state"] in ("ready", "running"):
                first.setdefault("ready", now)
            if hb["msgs_in"] > 0:
                first.setdefault("in", now)
            if hb["msgs_out"] > 0:
                first.setdefault("out", now)

    def on_detections(self, sample):
        """Valid body detections as they arrive (the soak's own garbage is skipped cheaply)."""
        data = sample.payload.to_bytes()
        if not data.startswith(self._det_prefix):
            return
        try:
            frame = int(decode(data, "body_detections")["frame"])
        except Exception:  # noqa: BLE001 - garbage that starts like a message
            return
        with self.lock:
            self.det_times.append((time.monotonic(), frame))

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
            self.skel_seen.append((now, f))
            self.skel_frames.append(f)
            epoch = body.get("epoch")
            self.epochs.add(epoch)
            for person in body["people"]:
                xyz = np.asarray(person["joints"], float)[:, :3]
                ok = np.isfinite(xyz).all(axis=1)
                if not ok.any():
                    continue
                pos = xyz[ok].mean(axis=0)
                key = (epoch, int(person["id"]))
                if self.gt is not None:
                    self._check_identity(key, f, xyz, ok)
                    continue
                seen = self.tracks.get(key)
                # an id that was gone for a while and comes back far away names another person
                if seen is not None and now - seen[0] > 1.0 and np.linalg.norm(pos - seen[1]) > 1.0:
                    self.ids_reused += 1
                self.tracks[key] = (now, pos)

    def on_smplx(self, sample):
        """A person's shape, once held (after ``shape_held_after`` fits), must stay."""
        try:
            body = decode(sample.payload.to_bytes(), "smplx")
        except Exception:  # noqa: BLE001
            return
        with self.lock:
            for person in body["people"]:
                entry = self.shapes.setdefault((body.get("epoch"), int(person["id"])), [0, None])
                entry[0] += 1
                shape = np.asarray(person["shape"], np.float64)
                if entry[0] < self.shape_held_after:
                    continue
                if entry[1] is not None and not np.array_equal(shape, entry[1]):
                    self.shape_changes += 1
                entry[1] = shape

    def _check_identity(self, key: tuple, frame: int, xyz: np.ndarray, ok: np.ndarray) -> None:
        """Match one published person (joints ``xyz`` (J, 3), ``ok`` finite) of ``frame`` to the
        ground truth; count its id once if it names a second true person (caller holds the lock)."""
        joints, present = self.gt
        t = scene_frame(frame, len(joints), self.loop)
        n = min(len(xyz), joints.shape[2])
        sel = ok[:n]
        self.gt_checked += 1
        best, best_d = None, GT_MATCH_M
        for p in np.flatnonzero(present[t]):
            g = joints[t, p, :n]
            m = sel & np.isfinite(g).all(axis=1)
            if not m.any():
                continue
            d = float(np.linalg.norm(xyz[:n][m] - g[m], axis=1).mean())
            if d < best_d:
                best, best_d = int(p), d
        if best is None:
            return
        self.gt_matched += 1
        first = self.gt_of.setdefault(key, best)
        if first != best and (key, best) not in self._reuses:
            self._reuses.add((key, best))
            self.ids_reused += 1
            self.ids_reused_detail.append({"track": list(key), "was": first, "now": best, "frame": int(frame)})

    def frames_between(self, t0: float, t1: float) -> int:
        with self.lock:
            return sum(1 for t in self.frame_times if t0 <= t < t1)

    def processed_between(self, t0: float, t1: float) -> tuple[int, int]:
        """(valid detection frames that arrived in [t0, t1), how many of them came out as
        skeletons by now)."""
        with self.lock:
            arrived = {f for t, f in self.det_times if t0 <= t < t1}
            out = {f for _, f in self.skel_seen}
        return len(arrived), len(arrived & out)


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


def _age_s(pid: int) -> float:
    """Seconds since process ``pid`` started (Linux /proc), 0.0 if unknown."""
    try:
        start = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, IndexError, ValueError):
        return 0.0
    return max(0.0, uptime - start / os.sysconf("SC_CLK_TCK"))


def _service_of(pid: int, active: dict[str, int] | None = None) -> str:
    """The ``--section`` a service process runs (``NAME~standby`` for a warm spare), or "".
    A spare that took over keeps ``--standby`` in its command line: ``active`` (service ->
    pid of its latest heartbeat; spares do not heartbeat) names it the service again."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return ""
    args = [a.decode(errors="replace") for a in argv]
    if "--section" not in args or args.index("--section") + 1 >= len(args):
        return ""
    name = args[args.index("--section") + 1]
    if "--standby" in args and (active or {}).get(name) != pid:
        return name + "~standby"
    return name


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
         recover_timeout_s: float = 60.0, warmup_s: float = 240.0, rss_warmup_s: float | None = None,
         kill_only: list[str] | None = None, log=print) -> dict:
    """Run the soak (see module docstring) for ``minutes``; returns its figures. ``kill_only``:
    kill only these services (names of the config's services or "router"; default any)."""
    rng = random.Random(seed)
    workdir = Path(tempfile.mkdtemp(prefix="appliance-soak-"))
    run_cfg = soak_config(cfg, workdir)
    cfg_path = workdir / "soak-config.json"
    cfg_path.write_text(json.dumps(run_cfg, indent=2))
    bus = BusSettings.from_dict(run_cfg["bus"])
    services = [n for n in run_cfg["services"]]
    has_router = bool(run_cfg["supervisor"].get("router", True))
    names = services + (["router"] if has_router and "router" not in services else [])
    if kill_only:
        unknown = [n for n in kill_only if n not in names]
        if unknown:
            import shutil

            shutil.rmtree(workdir, ignore_errors=True)
            raise ApplianceError(f"soak: cannot kill {', '.join(unknown)}: not a service of this config "
                              f"(services: {', '.join(names)})")
        names = list(dict.fromkeys(kill_only))
    up = subprocess.Popen([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg_path)], cwd=str(REPO),
                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    threading.Thread(target=lambda: err_lines.extend(up.stderr), daemon=True).start()
    mon = _Monitor(bus, load_ground_truth(run_cfg), sim_loop(run_cfg))
    from appliance.fitting.config import FittingConfig

    mon.shape_held_after = FittingConfig.from_table(run_cfg.get("fitting")).shape_frames + 1
    figures = {"kills": 0, "recovered": 0, "max_recovery_s": 0.0, "frames_lost_pct": 0.0, "rejected": 0,
               "rss_growth_pct": 0.0, "stuck": 0}
    recoveries: list[float] = []
    recovery_by: dict[str, float] = {}
    bursts: list[dict] = []
    kills_by: dict[str, int] = {}
    kill_log: list[dict] = []  # every kill: service, seconds into the run, recovery (s; None: not recovered)
    rss: list[tuple[float, int]] = []
    rss_by: dict[str, list[tuple[float, int, int, float]]] = {}   # service -> (t, pid, kB, process age s)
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
            session.declare_subscriber(keys.smplx(bus.rig), mon.on_smplx)
            session.declare_subscriber(keys.body_detections(bus.rig), mon.on_detections)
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
                                     f"frames: {mon.frames}); its last log lines:\n" + "".join(err_lines[-20:]))
            log(f"soak: running {minutes:g} min on {bus.endpoint} ({len(names)} processes)")
            with mon.lock:
                mon.frames, mon.lost = 0, 0
            t0 = time.monotonic()
            t_end = t0 + 60.0 * minutes
            next_kill = t0 + kill_every_s * (0.5 + rng.random())
            next_burst = t0 + burst_every_s * rng.random()
            # one oversized message on every target first: a process's first one raises its RSS
            # once (Zenoh reassembles it before the size check; ~20 MB that stays, flat after), so
            # that step falls in the RSS warm-up window instead of anywhere in the run
            big = bytes(int(run_cfg["services"][services[0]]["max_message_mb"] * 2**20) + 1024)
            for key in targets:
                session.put(key, big)
                sent["oversized"] += 1
            next_big = t0 + oversized_every_s * rng.random()
            next_rss = t0
            pending = None  # (name, old pid, t_kill)
            last_kill = t0
            probe = None    # a burst probe: quiet, burst, measure
            assoc = [n for n, sec in run_cfg["services"].items() if sec.get("module", n) == "association"]
            det_key = keys.body_detections(bus.rig)
            import zenoh

            # bursts go out blocking: a put that Zenoh dropped on a full queue would never reach
            # the services and would look like a message they failed to count
            burst_pub = session.declare_publisher(det_key, congestion_control=zenoh.CongestionControl.BLOCK)

            def assoc_rejected():
                with mon.lock:
                    return sum(v for (n, _), v in mon.rejected.items() if n in assoc)

            def assoc_dropped():
                with mon.lock:
                    return sum(int(mon.hb.get(n, {}).get("dropped", 0)) for n in assoc)

            def record_recovery(pending: dict, took: float) -> None:
                recoveries.append(took)
                recovery_by[pending["name"]] = max(recovery_by.get(pending["name"], 0.0), round(took, 3))
                kill_log.append({"service": pending["name"], "at_s": round(pending["t_kill"] - t0, 1),
                                 "recovery_s": round(took, 3)})
                figures["recovered"] += 1

            def record_unrecovered(pending: dict, now: float) -> None:
                with mon.lock:  # what the service said last, to tell why
                    hb = dict(mon.hb.get(pending["name"], {}))
                    first = dict(mon.first.get((pending["name"], hb.get("pid")), {}))
                kill_log.append({"service": pending["name"], "at_s": round(pending["t_kill"] - t0, 1),
                                 "recovery_s": None, "killed_pid": pending["pid"], "need": pending["need"],
                                 "last_heartbeat": {k: hb.get(k) for k in ("pid", "state", "msgs_in", "msgs_out",
                                                                           "last_error")},
                                 "heartbeat_age_s": round(now - hb["received"], 1) if "received" in hb else None,
                                 "new_process_first_s": {k: round(v - pending["t_kill"], 2) for k, v in first.items()}})

            while time.monotonic() < t_end and up.poll() is None:
                now = time.monotonic()
                # burst probes: quiet 1.5 s, `burst` garbage messages on the detections at once, then
                # (2.5 s later) how many the association rejected and how many frames came out in the
                # second after the burst, against the second before it
                if probe is None and now >= next_burst and pending is None and now - last_kill > 4.0 and assoc:
                    probe = {"t": now + 1.5, "phase": "quiet"}
                if probe is not None and probe["phase"] == "quiet" and now >= probe["t"]:
                    probe.update(phase="sent", r0=assoc_rejected(), d0=assoc_dropped(),
                                 before=mon.frames_between(now - 1.0, now),
                                 t_quiet=now - 1.0)
                    garbage = [rng.randbytes(rng.randint(1, 200)) for _ in range(burst)]
                    probe["t"] = time.monotonic()
                    for data in garbage:
                        burst_pub.put(data)
                    sent["burst"] += burst
                if probe is not None and probe["phase"] == "sent" and now >= probe["t"] + 3.0 \
                        and (assoc_rejected() - probe["r0"] >= burst or now >= probe["t"] + 6.0):
                    after = mon.frames_between(probe["t"], probe["t"] + 1.0)
                    n_valid, done = mon.processed_between(probe["t"], probe["t"] + 1.0)
                    valid0, done0 = mon.processed_between(probe["t_quiet"], probe["t"])
                    b = {"rejected_pct": round(100.0 * (assoc_rejected() - probe["r0"]) / burst, 1),
                         "frames_pct": round(100.0 * done / n_valid, 1) if n_valid else None,
                         "valid_frames": n_valid, "processed": done,
                         "frames_pct_before": round(100.0 * done0 / valid0, 1) if valid0 else None,
                         "output_ratio_pct": round(100.0 * after / probe["before"], 1) if probe["before"] else None,
                         "frames_before": probe["before"], "frames_after": after,
                         # the association's own live-mode drops from the burst to now (its heartbeat)
                         "association_dropped": assoc_dropped() - probe["d0"]}
                    bursts.append(b)
                    log(f"soak: burst {len(bursts)}: {burst} garbage messages, {b['rejected_pct']} % rejected; "
                        f"valid frames of that second processed {b['frames_pct']} % ({done} of {n_valid}; the "
                        f"second before: {b['frames_pct_before']} %)")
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
                    session.put(rng.choice(targets), big)
                    sent["oversized"] += 1
                    next_big = now + oversized_every_s
                if now >= next_rss:
                    total = 0
                    with mon.lock:
                        active = {n: h.get("pid") for n, h in mon.hb.items()}
                    for p in _children(up.pid):
                        kb, name = _rss_kb(p), _service_of(p, active)
                        total += kb
                        if kb and name:
                            rss_by.setdefault(name, []).append((now - t0, p, kb, _age_s(p)))
                    if total:
                        rss.append((now - t0, total))
                    next_rss = now + 2.0
                # kills, one at a time
                if pending is not None:
                    took = _recovered(mon, pending)
                    if took is not None:
                        record_recovery(pending, took)
                        pending = None
                    elif now - pending["t_kill"] > recover_timeout_s:
                        log(f"soak: {pending['name']} did not recover within {recover_timeout_s:.0f} s")
                        record_unrecovered(pending, now)
                        pending = None
                elif now >= next_kill:
                    name = rng.choice(names)
                    with mon.lock:
                        hb = mon.hb.get(name, {})
                    pid = hb.get("pid")
                    # back = its own output flowing again (or its input handled, for a sink; the
                    # skeletons stream, for the router)
                    need = "router" if name == "router" and name not in run_cfg["services"] else \
                        "out" if hb.get("msgs_out") else "in" if hb.get("msgs_in") else "ready"
                    if pid:
                        try:
                            os.kill(pid, signal.SIGKILL)
                            figures["kills"] += 1
                            kills_by[name] = kills_by.get(name, 0) + 1
                            pending = {"name": name, "pid": pid, "t_kill": time.monotonic(), "t_back": None,
                                       "need": need}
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
                    record_recovery(pending, took)
                    break
                time.sleep(0.05)
            else:
                if pending is not None:
                    record_unrecovered(pending, time.monotonic())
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
        with mon.lock:
            seen = list(mon.skel_frames)
        figures["recorded_pct"] = recorded_pct(run_cfg, seen, log)
        import shutil

        shutil.rmtree(workdir, ignore_errors=True)
        # the appliance's own log of the run (its last 20000 lines), for a kill that did not recover
        log_path = Path(tempfile.gettempdir()) / f"appliance-soak-{os.getpid()}.log"
        try:
            log_path.write_text("".join(err_lines[-20000:]))
            figures["log"] = str(log_path)
        except OSError:
            pass
    figures["max_recovery_s"] = round(max(recoveries), 3) if recoveries else 0.0
    figures.update(_rss_figures(rss, rss_by, 60.0 * minutes, rss_warmup_s))
    figures["frames_lost_pct"] = round(figures["frames_lost_pct"], 2)
    figures.update({"ids_reused": mon.ids_reused, "ids_reused_source": "ground_truth" if mon.gt is not None else "jumps",
                    "ids_reused_detail": mon.ids_reused_detail[:20],
                    "gt_matched_pct": round(100.0 * mon.gt_matched / mon.gt_checked, 2) if mon.gt_checked else None,
                    "epochs": len(mon.epochs - {None}),
                    "shape_changes": mon.shape_changes,
                    "shapes_held": sum(1 for _, held in mon.shapes.values() if held is not None),
                    "bursts": len(bursts),
                    "burst_rejected_pct_min": min((b["rejected_pct"] for b in bursts), default=None),
                    "burst_frames_pct_min": min((b["frames_pct"] for b in bursts if b["frames_pct"] is not None),
                                                default=None),
                    "burst_frames_pct_before_min": min((b["frames_pct_before"] for b in bursts
                                                        if b["frames_pct_before"] is not None), default=None),
                    "burst_output_ratio_pct_min": min((b["output_ratio_pct"] for b in bursts
                                                       if b["output_ratio_pct"] is not None), default=None),
                    "burst_detail": bursts[:20], "max_recovery_s_by_service": recovery_by})
    figures.update({"minutes": minutes, "kills_by_service": kills_by, "kill_log": kill_log, "sent": sent})
    return figures


def recorded_pct(cfg: dict, seen: list[int], log=print) -> dict[str, float]:
    """Per skeleton recorder (and stream recorder of ``skeletons``) of ``cfg``: the share (%) of
    the skeleton frames the soak received (frame numbers ``seen``) that its file and segments
    hold. Frame numbers that repeat (a looping source without a trigger) cannot be matched:
    then the recorded frames are counted against the received ones instead (a recorder may
    hold a few the soak missed, so that ratio can pass 100)."""
    from appliance.bus.recording import read_recording
    from appliance.service.output_files import segments_of

    out = {}
    unique = len(set(seen)) == len(seen)
    for name, sec in cfg.get("services", {}).items():
        module = sec.get("module", name)
        if not (module == "recorder" or (module == "stream_recorder" and "skeletons" in sec.get("streams", ["smplx"]))):
            continue
        path = Path(sec.get("out", ""))
        files = segments_of(path) + ([path] if path.is_file() else [])
        frames: list[int] = []
        try:
            if module == "recorder":
                for f in files:
                    with f.open() as fh:
                        frames += [int(json.loads(line)["frame"]) for k, line in enumerate(fh)
                                   if k and line.endswith("\n")]
            else:
                frames = [int(r.body["frame"]) for f in files for r in read_recording(f, {"skeletons"})]
        except Exception as exc:  # noqa: BLE001 - a figure, not a failure of the soak
            log(f"soak: cannot read {name}'s files: {exc}")
            continue
        if not seen:
            out[name] = 0.0
        elif unique:
            out[name] = round(100.0 * len(set(frames) & set(seen)) / len(seen), 2)
        else:
            out[name] = round(100.0 * len(frames) / len(seen), 2)
    return out


def _recovered(mon: _Monitor, pending: dict) -> float | None:
    """Seconds from the kill until the killed service's output flowed again, None while not
    yet: the first heartbeat of a new process of it that counts published messages (it sends
    one at its first output); for a service that publishes nothing (a recorder), one that
    counts handled input; for the router, the first skeletons frame after a new router
    process heartbeated."""
    with mon.lock:
        hb = mon.hb.get(pending["name"], {})
        pid = hb.get("pid")
        if pid in (None, pending["pid"]):
            return None
        first = mon.first.get((pending["name"], pid), {})
        if pending["need"] == "router":
            if "ready" in first and mon.last_frame_t > first["ready"]:
                return mon.last_frame_t - pending["t_kill"]
            return None
        t = first.get(pending["need"])
        return None if t is None else t - pending["t_kill"]


def _rss_figures(rss: list[tuple[float, int]], rss_by: dict[str, list[tuple[float, int, int, float]]], run_s: float,
                 warmup_s: float | None) -> dict:
    """RSS figures of a run, from samples every 2 s of every service process (``rss_by``:
    service -> (seconds since the soak began, pid, kB, process age s)) and of their total.

    A process's RSS grows for a while after it starts (imports, first-touch allocations of
    buffers and caches); a restart starts that again. So ``rss_growth_pct`` compares only
    *warm* samples, of processes older than the warm-up window ``warmup_s`` (default a fifth
    of the run, at most 120 s): per service the median of its warm samples in the last quarter
    of the run against the median of those in the first quarter (of the time after the
    window), summed over the services that have both; a leak in a long-running process shows,
    a killed process's regrowth does not. ``rss_growth_pct_total``: the plain total of every
    process, last quarter against first quarter, restarts and spares included;
    ``rss_growth_pct_max_service``: the largest growth of one service (``rss_growth_max_service``),
    so that one service's shrinking cannot hide another's leak.
    ``rss_by_service``: per service (``NAME~standby`` for a warm spare) the medians compared
    (MiB), its growth %, its peak, its processes, and ``mb_series``: its RSS every ~30 s
    ([seconds, MiB]) to see whether it levels off. ``rss_total_mb``: the total every ~30 s."""
    warm = min(120.0, run_s / 5) if warmup_s is None else float(warmup_s)
    out: dict = {"rss_growth_pct": 0.0, "rss_growth_pct_total": 0.0, "rss_warmup_s": round(warm, 1)}

    def med(v):
        v = sorted(v)
        return v[len(v) // 2] if v else None

    if len(rss) >= 4:
        q = max(1, len(rss) // 4)
        early, late = med([v for _, v in rss[:q]]), med([v for _, v in rss[-q:]])
        out["rss_growth_pct_total"] = round(100.0 * (late - early) / early, 2) if early else 0.0
    t_first = warm
    t_last = max((t for samples in rss_by.values() for t, *_ in samples), default=0.0)
    span = t_last - t_first
    by, sum_early, sum_late = {}, 0, 0
    for name, samples in sorted(rss_by.items()):
        warm_samples = [(t, kb) for t, _, kb, age in samples if age >= warm and t >= t_first]
        early = med([kb for t, kb in warm_samples if t <= t_first + span / 4]) if span > 0 else None
        late = med([kb for t, kb in warm_samples if t >= t_last - span / 4]) if span > 0 else None
        entry = {"mb_early": None if early is None else round(early / 1024, 1),
                 "mb_late": None if late is None else round(late / 1024, 1),
                 "growth_pct": round(100.0 * (late - early) / early, 2) if early and late else None,
                 "mb_max": round(max(kb for _, _, kb, _ in samples) / 1024, 1),
                 "processes": len({pid for _, pid, _, _ in samples}),
                 "mb_series": [[round(t), round(kb / 1024, 1)] for t, _, kb, _ in samples[::15]]}
        by[name] = entry
        if early and late and not name.endswith("~standby"):
            sum_early += early
            sum_late += late
    if sum_early:
        out["rss_growth_pct"] = round(100.0 * (sum_late - sum_early) / sum_early, 2)
    grown = [(e["growth_pct"], n) for n, e in by.items() if e["growth_pct"] is not None and not n.endswith("~standby")]
    out["rss_growth_pct_max_service"] = max(grown)[0] if grown else None
    out["rss_growth_max_service"] = max(grown)[1] if grown else None
    out["rss_by_service"] = by
    out["rss_total_mb"] = [[round(t), round(v / 1024, 1)] for t, v in rss[::15]]
    out["rss_mb_end"] = round(rss[-1][1] / 1024, 1) if rss else 0.0
    return out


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
