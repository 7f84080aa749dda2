"""Service input queues: live = bounded, newest wins (drops counted); control inputs and replay
mode are lossless; messages are handled in arrival order across subscriptions."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from appliance.bus.codec import encode
from appliance.errors import ConfigError
from appliance.service.base import Service, _Subscription


def fake_sample(key: str, data: bytes):
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data), key_expr=key)


def make(mode: str, queue_size: int = 2) -> Service:
    cfg = {"bus": {"rig": "q"}, "services": {"svc": {"mode": mode, "queue_size": queue_size}}}
    return Service(cfg, "svc")


def add_sub(svc: Service, key: str, lossless: bool = False) -> _Subscription:
    sub = _Subscription(key, "end_of_stream", lambda b, k: None, lossless or svc.mode == "replay", svc.queue_size)
    svc._subs.append(sub)
    return sub


def drain(svc: Service):
    out = []
    while (item := svc._pop()) is not None:
        sub, (_, _, key, data) = item
        out.append((key, data))
    return out


def test_live_queue_keeps_the_newest_and_counts_drops():
    svc = make("live", queue_size=2)
    data = add_sub(svc, "d")
    control = add_sub(svc, "c", lossless=True)
    for i in range(5):
        svc._on_sample(data, fake_sample("d", bytes([i])))
    for i in range(4):
        svc._on_sample(control, fake_sample("c", bytes([i])))
    assert svc.dropped == 3
    got = drain(svc)
    assert [d for k, d in got if k == "d"] == [bytes([3]), bytes([4])]
    assert [d for k, d in got if k == "c"] == [bytes([i]) for i in range(4)]


def test_replay_mode_is_lossless_and_in_arrival_order():
    svc = make("replay", queue_size=2)
    a, b = add_sub(svc, "a"), add_sub(svc, "b")
    order = []
    for i in range(50):
        sub, key = (a, "a") if i % 3 else (b, "b")
        svc._on_sample(sub, fake_sample(key, bytes([i])))
        order.append((key, bytes([i])))
    assert svc.dropped == 0
    assert drain(svc) == order


def test_bad_message_is_rejected_and_counted_not_raised():
    svc = make("live")
    seen = []
    sub = _Subscription("k", "end_of_stream", lambda b, k: seen.append(b), False, 2)
    svc._subs.append(sub)
    svc._on_sample(sub, fake_sample("k", b"\x93junk"))
    svc._on_sample(sub, fake_sample("k", encode("end_of_stream", {"source": "s", "stream": "x", "frames": 1})))
    while (item := svc._pop()) is not None:
        svc._handle(*item)
    assert svc.rejected == 1 and svc.msgs_in == 1 and len(seen) == 1
    assert "rejected on k" in svc.last_error


def test_heartbeat_body_fits_the_schema():
    svc = make("live")
    encode("heartbeat", svc.heartbeat_body())


def test_settings_are_checked():
    with pytest.raises(ConfigError, match="mode"):
        make("fast")
    with pytest.raises(ConfigError, match="unknown setting"):
        Service({"services": {"svc": {"queue_sise": 3}}}, "svc")
    with pytest.raises(ConfigError, match="no \\[services.other\\]"):
        Service({"services": {"svc": {}}}, "other")


def test_service_modules_default_to_their_own_section():
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    for name in ("router", "replay_source", "association", "recorder", "rerun_logger"):
        res = subprocess.run([sys.executable, "-m", f"services.{name}", "--help"], cwd=repo,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        assert f"(default {name})" in res.stdout
