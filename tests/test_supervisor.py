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
