"""`appliance up` under faults: start-up and stop never hang, one appliance per endpoint,
the restart policy (configuration errors stop, crashes restart, crash loops give up), and
services die with the supervisor even when it is killed with -9."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from appliance.bus.session import BusSettings, free_local_port
from appliance.service.testing import BusProbe

REPO = Path(__file__).resolve().parents[1]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def up(cfg: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def write_cfg(tmp_path: Path, endpoint: str, services: str, supervisor: str = "", name: str = "up.toml") -> Path:
    cfg = tmp_path / name
    cfg.write_text(f'[bus]\nrig = "ao"\nendpoint = "{endpoint}"\n\n[supervisor]\nrestart_backoff_s = 0.1\n'
                   f'stop_timeout_s = 3.0\n{supervisor}\n{services}')
    return cfg


def recorder(tmp_path: Path, name: str = "recorder") -> str:
    return f'[services.{name}]\nmodule = "recorder"\nout = "{tmp_path / (name + ".jsonl")}"\nheartbeat_s = 0.2\n'


def finish(proc: subprocess.Popen, timeout: float = 30.0) -> tuple[float, str]:
    t0 = time.monotonic()
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"appliance up did not exit within {timeout} s:\n{err}")
    return time.monotonic() - t0, err


def wait_ready(probe: BusProbe, names, timeout: float = 60.0) -> dict[str, int]:
    return {n: probe.wait_heartbeat(n, lambda hb: hb["state"] in ("ready", "running"), timeout=timeout)["pid"]
            for n in names}


@pytest.mark.parametrize("bus", [
    'endpoint = "tcp/127.0.0.1"', 'endpoint = "tcp/127.0.0.1:99999"', 'shm = "yes"',
])
def test_unopenable_or_bad_endpoint_exits_within_10_s(tmp_path, bus):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(f'mode = "live"\n[bus]\n{bus}\n' + recorder(tmp_path))
    t0 = time.monotonic()
    took, err = finish(up(cfg))
    assert time.monotonic() - t0 < 10
    assert "[bus]" in err and "Traceback" not in err


def test_mode_batch_is_refused(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('mode = "batch"\n' + recorder(tmp_path))
    proc = up(cfg)
    _, err = finish(proc, 10)
    assert proc.returncode != 0 and "mode = 'batch'" in err


def test_port_held_by_another_program_is_refused(tmp_path):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        endpoint = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        proc = up(write_cfg(tmp_path, endpoint, recorder(tmp_path)))
        _, err = finish(proc, 10)
    assert proc.returncode != 0
    assert endpoint in err and "held by another program" in err


def test_second_appliance_on_the_same_endpoint_is_refused(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    first = up(write_cfg(tmp_path, endpoint, recorder(tmp_path, "rec_a")))
    try:
        with BusProbe(BusSettings(rig="ao", endpoint=endpoint), mode="client") as probe:
            pids = wait_ready(probe, ["rec_a"])
            second = up(write_cfg(tmp_path, endpoint, recorder(tmp_path, "rec_b"), name="second.toml"))
            _, err = finish(second, 10)
            assert second.returncode != 0
            assert "a router already runs there" in err and "join = true" in err
            assert "rec_b" not in probe.heartbeats  # none of its services ever started
            assert probe.wait_heartbeat("rec_a")["pid"] == pids["rec_a"] and first.poll() is None
    finally:
        first.send_signal(signal.SIGINT)
        finish(first)
    assert first.returncode == 0


def test_join_is_explicit(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    first = up(write_cfg(tmp_path, endpoint, recorder(tmp_path, "rec_a")))
    second = None
    errs = []
    try:
        with BusProbe(BusSettings(rig="ao", endpoint=endpoint), mode="client") as probe:
            wait_ready(probe, ["rec_a"])
            second = up(write_cfg(tmp_path, endpoint, recorder(tmp_path, "rec_b"), "join = true",
                                  name="second.toml"))
            wait_ready(probe, ["rec_b"])
    finally:
        for p in (second, first):
            if p is not None:
                p.send_signal(signal.SIGINT)
                errs.append(finish(p)[1])
    assert "joining the router already running on" in errs[0]


def test_sigint_stops_everything_within_the_stop_timeout(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    proc = up(write_cfg(tmp_path, endpoint, recorder(tmp_path, "rec_a") + recorder(tmp_path, "rec_b")))
    with BusProbe(BusSettings(rig="ao", endpoint=endpoint), mode="client") as probe:
        pids = wait_ready(probe, ["rec_a", "rec_b", "router"])
    proc.send_signal(signal.SIGINT)
    took, err = finish(proc)
    assert proc.returncode == 0, err
    assert took < 3.0 + 1.0, f"stopping took {took:.1f} s"
    assert not [n for n, pid in pids.items() if alive(pid)], "a service outlived the supervisor"


def test_sigterm_while_waiting_for_an_external_router_stops_at_once(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    proc = up(write_cfg(tmp_path, endpoint, recorder(tmp_path), "router = false\nstart_timeout_s = 60"))
    time.sleep(2.0)  # it is waiting for a router that never comes
    assert proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    took, err = finish(proc)
    assert took < 3.0 + 1.0, err


def test_no_external_router_fails_within_the_start_timeout(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    proc = up(write_cfg(tmp_path, endpoint, recorder(tmp_path), "router = false\nstart_timeout_s = 2"))
    _, err = finish(proc, 10)
    assert proc.returncode != 0 and endpoint in err and "no external router" in err


def test_services_die_with_the_supervisor_on_kill_9(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    proc = up(write_cfg(tmp_path, endpoint, recorder(tmp_path)))
    with BusProbe(BusSettings(rig="ao", endpoint=endpoint), mode="client") as probe:
        pids = wait_ready(probe, ["recorder", "router"])
    proc.kill()
    proc.communicate()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(p) for p in pids.values()):
        time.sleep(0.1)
    assert not [n for n, pid in pids.items() if alive(pid)], "orphaned services"


def test_a_configuration_error_is_not_restarted_and_stops_up(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    services = recorder(tmp_path) + f'[services.grabber_0]\nmodule = "sim_grabber"\ndataset = "{tmp_path / "nope"}"\ncamera = "0"\n'
    proc = up(write_cfg(tmp_path, endpoint, services))
    took, err = finish(proc, 30)
    assert proc.returncode == 78, err
    assert "grabber_0 stopped on a configuration or data error" in err and "nope" in err
    assert "restart in" not in err


def test_a_crash_loop_gives_up_and_says_so(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    proc = up(write_cfg(tmp_path, endpoint, recorder(tmp_path), "max_restarts = 2\nrestart_window_s = 600"))
    with BusProbe(BusSettings(rig="ao", endpoint=endpoint), mode="client") as probe:
        seen = set()
        for _ in range(3):  # three crashes: two restarts, then it gives up
            hb = probe.wait_heartbeat("recorder", lambda hb: hb["pid"] not in seen and hb["state"] != "starting")
            seen.add(hb["pid"])
            os.kill(hb["pid"], signal.SIGKILL)
    took, err = finish(proc, 30)
    assert proc.returncode == 1, err
    assert "recorder crashed 3 times within 600 s" in err and "giving up" in err


def test_status_line_fits_the_width_worst_first_router_included():
    from types import SimpleNamespace

    from appliance.service.supervisor import Supervisor

    services = {f"rec_{i}": {"module": "recorder", "out": f"out/x{i}.jsonl"} for i in range(12)}
    sup = Supervisor({"bus": {"rig": "s"}, "services": services}, "s.toml")
    now = time.monotonic()
    for i, m in enumerate(sup.services):
        m.proc = SimpleNamespace(pid=1000 + i, poll=lambda: None)
        m.heartbeat = {"pid": 1000 + i, "fps": 30.0, "latency_ms": 2.0, "dropped": 0, "rejected": 0, "errors": 0,
                       "received": now}
    sup._get("rec_7").heartbeat["errors"] = 4
    sup._get("rec_9").proc = None
    full = sup.status_line()
    assert full.startswith("rec_9: DOWN | rec_7: ") and "router: up" in full
    for width in (40, 80, 120):
        line = sup.status_line(width)
        assert len(line) <= width and line.startswith("rec_9: DOWN")
        assert "more" in line
