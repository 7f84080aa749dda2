"""``appliance bench takeover``: how fast a service is back on the bus, cold start vs warm standby.

For ``--service`` (a ``[services.*]`` table of ``--config``, default ``fitting`` of
configs/studio.toml) on a router of its own (in this process, a fresh loopback port), each of
``--runs`` times:

- cold: start ``python -m services.<module>`` and time until its first heartbeat in state
  ``ready`` (session open, body model loaded, subscriptions declared): wall seconds and the
  process's CPU seconds (user + system, /proc) by then;
- takeover: start it as a warm standby (``--standby``, what ``standby = true`` has the
  supervisor keep), wait until it has prepared (asleep on its stdin, CPU time steady), promote
  it (a line on its stdin, as the supervisor does) and time from there until its ``ready``
  heartbeat, with the CPU seconds it spent meanwhile.

CPU seconds do not depend on what else the machine runs; wall seconds do (say the load). What
follows ``ready`` (the calibration reply, the first input, the first output) is the same for
both. ``--json``: ``{"service", "runs", "cold_ready_s_median", "cold_cpu_s_median",
"takeover_ready_s_median", "takeover_cpu_s_median", "standby_prepare_cpu_s_median",
"load_avg_1min"}``.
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
    p = groups["bench"].add_parser("takeover", help="cold start vs warm-standby takeover of a service",
                                   description=__doc__)
    p.add_argument("--config", default=None, help="config (default configs/studio.toml)")
    p.add_argument("--service", default="fitting", help="service table to start (default fitting)")
    p.add_argument("--runs", type=int, default=3, help="runs of each (default 3)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def _wait_ready(probe, name: str, pid: int, proc, timeout: float = 300.0) -> None:
    from appliance.errors import ApplianceError

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        hb = probe.heartbeats.get(name)
        if hb is not None and hb["pid"] == pid and hb["state"] in ("ready", "running"):
            return
        if proc.poll() is not None:
            raise ApplianceError(f"bench takeover: {name} exited with code {proc.returncode} before it was ready")
        time.sleep(0.002)
    raise ApplianceError(f"bench takeover: {name} not ready within {timeout:.0f} s")


def _wait_prepared(proc, timeout: float = 300.0) -> float:
    """A standby is prepared once it sleeps with its CPU time steady for 0.5 s; its CPU s."""
    from appliance.errors import ApplianceError

    deadline = time.monotonic() + timeout
    last, since = -1.0, time.monotonic()
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ApplianceError(f"bench takeover: the standby exited with code {proc.returncode}")
        cpu = _cpu_s(proc.pid)
        if cpu != last or _state(proc.pid) != "S":
            last, since = cpu, time.monotonic()
        elif time.monotonic() - since >= 0.5:
            return cpu
        time.sleep(0.05)
    raise ApplianceError(f"bench takeover: the standby did not settle within {timeout:.0f} s")


def run(args) -> int:
    from appliance.bus.session import BusSettings, free_local_port
    from appliance.commands._common import print_figures
    from appliance.errors import ApplianceError
    from appliance.service.config import load_config
    from appliance.service.testing import REPO, BusProbe

    if args.runs < 1:
        raise ApplianceError(f"--runs {args.runs}: must be >= 1")
    cfg = load_config(args.config or REPO / "configs" / "studio.toml")
    if args.service not in cfg.get("services", {}):
        raise ApplianceError(f"--service {args.service!r}: no [services.{args.service}] in the config")
    module = cfg["services"][args.service].get("module", args.service)
    cfg["bus"] = dict(cfg.get("bus", {}), rig="takeover", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg["services"][args.service]["log_level"] = "ERROR"
    work = Path(tempfile.mkdtemp(prefix="appliance-takeover-"))
    cfg_path = work / "config.json"
    cfg_path.write_text(json.dumps(cfg))
    cmd = [sys.executable, "-m", f"services.{module}", "--config", str(cfg_path), "--section", args.service]
    res: dict[str, list[float]] = {"cold_wall": [], "cold_cpu": [], "wall": [], "cpu": [], "prep": []}
    with BusProbe(BusSettings.from_dict(cfg["bus"])) as probe:
        for _ in range(args.runs):
            t0 = time.monotonic()
            proc = subprocess.Popen(cmd, cwd=str(REPO), stdin=subprocess.DEVNULL)
            try:
                _wait_ready(probe, args.service, proc.pid, proc)
                res["cold_wall"].append(time.monotonic() - t0)
                res["cold_cpu"].append(_cpu_s(proc.pid))
            finally:
                proc.terminate()
                proc.wait(30)
            spare = subprocess.Popen(cmd + ["--standby"], cwd=str(REPO), stdin=subprocess.PIPE)
            try:
                cpu0 = _wait_prepared(spare)
                t0 = time.monotonic()
                spare.stdin.write(b"go\n")
                spare.stdin.close()
                _wait_ready(probe, args.service, spare.pid, spare)
                res["wall"].append(time.monotonic() - t0)
                res["cpu"].append(_cpu_s(spare.pid) - cpu0)
                res["prep"].append(cpu0)
            finally:
                spare.terminate()
                spare.wait(30)
    med = lambda v: round(statistics.median(v), 3)  # noqa: E731
    figures = {"service": args.service, "runs": args.runs,
               "cold_ready_s_median": med(res["cold_wall"]), "cold_cpu_s_median": med(res["cold_cpu"]),
               "takeover_ready_s_median": med(res["wall"]), "takeover_cpu_s_median": med(res["cpu"]),
               "standby_prepare_cpu_s_median": med(res["prep"]), "load_avg_1min": round(os.getloadavg()[0], 2)}
    print_figures(figures, args.json, title=f"bench takeover ({args.service})")
    return 0
