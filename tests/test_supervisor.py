"""`appliance up`: services run as processes; a killed service is restarted (counted); Ctrl-C stops all."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from appliance.bus.session import BusSettings, free_local_port
from appliance.errors import ConfigError
from appliance.service.supervisor import Supervisor
from appliance.service.testing import BusProbe

REPO = Path(__file__).resolve().parents[1]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_supervisor_restarts_a_killed_service_and_stops_all(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    cfg = tmp_path / "up.toml"
    cfg.write_text(
        f"""
[bus]
rig = "sup"
endpoint = "{endpoint}"

[supervisor]
restart_backoff_s = 0.2
status_interval_s = 0.5

[services.recorder]
out = "{tmp_path / 'skeletons.jsonl'}"
heartbeat_s = 0.2
"""
    )
    sup = subprocess.Popen(
        [sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    pids = []
    try:
        with BusProbe(BusSettings(rig="sup", endpoint=endpoint), mode="client") as probe:
            hb = probe.wait_heartbeat("recorder", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
            pids.append(hb["pid"])
            os.kill(hb["pid"], signal.SIGKILL)
            hb = probe.wait_heartbeat("recorder", lambda hb: hb["pid"] != pids[0] and hb["state"] != "starting", timeout=60)
            pids.append(hb["pid"])
            assert alive(pids[1])
    finally:
        sup.send_signal(signal.SIGINT)
        _, err = sup.communicate(timeout=60)
    assert sup.returncode == 0, err
    assert "recorder exited with code -9" in err
    assert "restarts1" in err  # the status line counts the restart
    assert not alive(pids[1]), "a service outlived the supervisor"
    assert (tmp_path / "skeletons.jsonl").read_text().startswith('{"joint_names"')


def test_supervisor_config_errors(tmp_path):
    sup = Supervisor({"services": {"recorder": {}}}, "x.toml")  # an implicit router comes first
    assert [m.module for m in sup.services] == ["router", "recorder"]
    sup = Supervisor({"supervisor": {"router": False}, "services": {"recorder": {}}}, "x.toml")
    assert [m.module for m in sup.services] == ["recorder"]
    with pytest.raises(ConfigError, match="router"):
        Supervisor({"services": {"router": {"module": "recorder"}}}, "x.toml")
    with pytest.raises(ConfigError, match="no services/nope.py"):
        Supervisor({"services": {"router": {}, "a": {"module": "nope"}}}, "x.toml")
    with pytest.raises(ConfigError, match="unknown setting"):
        Supervisor({"supervisor": {"restart": 1}, "services": {"router": {}}}, "x.toml")


def _procs_of(parent: int) -> dict[int, list[str]]:
    """pid -> argv of the children of ``parent``."""
    out = {}
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            if (p / "stat").read_text().rsplit(")", 1)[1].split()[1] == str(parent):
                out[int(p.name)] = (p / "cmdline").read_bytes().decode().split("\0")
        except (OSError, IndexError):
            pass
    return out


def _wait(pred, timeout: float):
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError("timed out")


def test_warm_standby_takes_over_when_the_service_is_killed(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    cfg = tmp_path / "up.toml"
    cfg.write_text(
        f"""
[bus]
rig = "spare"
endpoint = "{endpoint}"

[supervisor]
restart_backoff_s = 5.0      # a plain restart would take this long: the spare must not
standby_after_s = 0.0
status = false

[services.recorder]
out = "{tmp_path / 'skeletons.jsonl'}"
heartbeat_s = 0.2
standby = true
"""
    )
    sup = subprocess.Popen([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg)], cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = set()
    try:
        with BusProbe(BusSettings(rig="spare", endpoint=endpoint), mode="client") as probe:
            hb = probe.wait_heartbeat("recorder", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
            first = hb["pid"]
            spares = lambda: [p for p, argv in _procs_of(sup.pid).items() if "--standby" in argv]  # noqa: E731
            spare = _wait(spares, 60)[0]
            seen |= {first, spare}
            assert spare != first
            os.kill(first, signal.SIGKILL)
            # the spare (already running, prepared) is the new recorder: no 5 s backoff, no new process
            hb = probe.wait_heartbeat("recorder", lambda hb: hb["pid"] != first and hb["state"] != "starting",
                                      timeout=30.0)
            assert hb["pid"] == spare
            new_spare = _wait(lambda: [p for p in spares() if p != spare], 60)[0]  # and a new spare comes
            seen.add(new_spare)
    finally:
        sup.send_signal(signal.SIGINT)
        _, err = sup.communicate(timeout=60)
    assert sup.returncode == 0, err
    assert "its warm standby took over" in err
    assert not [p for p in seen if alive(p)], "a service or spare outlived the supervisor"


def test_service_processes_get_one_compute_thread_unless_set(monkeypatch):
    """Numeric libraries' own thread pools spin against the other services on shared cores:
    each service process gets compute_threads (1) unless its environment already says."""
    from appliance.service.supervisor import THREAD_ENV

    for var in THREAD_ENV:
        monkeypatch.delenv(var, raising=False)
    env = Supervisor({"services": {"recorder": {}}}, "x.toml").child_env()
    assert all(env[v] == "1" for v in THREAD_ENV)
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    env = Supervisor({"supervisor": {"compute_threads": 2}, "services": {"recorder": {}}}, "x.toml").child_env()
    assert env["OMP_NUM_THREADS"] == "4" and env["MKL_NUM_THREADS"] == "2"
    monkeypatch.delenv("OMP_NUM_THREADS")
    env = Supervisor({"supervisor": {"compute_threads": 0}, "services": {"recorder": {}}}, "x.toml").child_env()
    assert not any(v in env for v in THREAD_ENV)
