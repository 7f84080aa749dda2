"""Service input queues: live = bounded, newest wins (drops counted); control inputs and replay
mode are lossless; messages are handled in arrival order across subscriptions."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from appliance.bus.codec import encode
from appliance.errors import ConfigError
from appliance.service.base import Service, _Subscription


class _Payload(bytes):
    def to_bytes(self) -> bytes:
        return bytes(self)


def fake_sample(key: str, data: bytes):
    return SimpleNamespace(payload=_Payload(data), key_expr=key)


def make(mode: str, queue_size: int = 2) -> Service:
    cfg = {"bus": {"rig": "q"}, "services": {"svc": {"mode": mode, "queue_size": queue_size}}}
    return Service(cfg, "svc")


def add_sub(svc: Service, key: str, lossless: bool = False) -> _Subscription:
    sub = _Subscription(key, "end_of_stream", lambda b, k: None, lossless or svc.mode == "replay", svc.queue_size)
    svc._subs.append(sub)
    return sub


def msg(i: int) -> bytes:
    """A valid message (end_of_stream) told apart by ``i``."""
    return encode("end_of_stream", {"source": "s", "stream": "x", "frames": i})


def drain(svc: Service):
    out = []
    while (item := svc._pop()) is not None:
        sub, (_, _, key, body) = item
        out.append((key, body["frames"]))
    return out


def test_live_queue_keeps_the_newest_and_counts_drops():
    svc = make("live", queue_size=2)
    data = add_sub(svc, "d")
    control = add_sub(svc, "c", lossless=True)
    for i in range(5):
        svc._on_sample(data, fake_sample("d", msg(i)))
    for i in range(4):
        svc._on_sample(control, fake_sample("c", msg(i)))
    assert svc.dropped == 3
    got = drain(svc)
    assert [d for k, d in got if k == "d"] == [3, 4]
    assert [d for k, d in got if k == "c"] == list(range(4))


def test_replay_mode_is_lossless_and_in_arrival_order():
    svc = make("replay", queue_size=2)
    a, b = add_sub(svc, "a"), add_sub(svc, "b")
    order = []
    for i in range(50):
        sub, key = (a, "a") if i % 3 else (b, "b")
        svc._on_sample(sub, fake_sample(key, msg(i)))
        order.append((key, i))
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


def test_garbage_is_rejected_before_it_takes_a_queue_slot_and_logged_rate_limited(caplog):
    svc = make("live", queue_size=2)
    svc.max_message_bytes = 1000
    data = add_sub(svc, "d")
    svc._on_sample(data, fake_sample("d", msg(1)))
    with caplog.at_level("WARNING"):
        for _ in range(2000):
            svc._on_sample(data, fake_sample("d", b"\x93junk"))
        svc._on_sample(data, fake_sample("d", b"x" * (svc.max_message_bytes + 1)))  # oversized
    svc._on_sample(data, fake_sample("d", msg(2)))
    assert svc.rejected == 2001 and svc.dropped == 0       # rejected, apart from dropped
    assert drain(svc) == [("d", 1), ("d", 2)]              # the valid ones were not evicted
    logged = [r for r in caplog.records if "not msgpack" in r.getMessage()]
    assert len(logged) == 1                                # once per log_every_s, not per message
    svc.log_every_s = 0.0
    with caplog.at_level("WARNING"):
        svc._on_sample(data, fake_sample("d", b"\x93junk"))
    assert "(+1999 more like this" in caplog.records[-1].getMessage()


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


def test_end_of_stream_waits_for_a_slow_consumers_backlog_but_not_for_a_lost_message():
    import time

    svc = make("replay")
    svc.eos_grace_s = 0.05
    ended = []
    svc.on_end_of_stream = ended.append
    data = _Subscription("q/d", "skeletons", lambda b, k: None, True, svc.queue_size)
    svc._subs.append(data)
    for i in range(3):                       # three announced messages arrived, none handled yet
        svc._on_sample(data, fake_sample("q/d", encode("skeletons", {"frame": i, "timestamp_ns": 0, "people": []})))
    svc._pending_eos.append((time.monotonic() - 1.0, {"source": "g", "stream": "q/d", "frames": 3}))
    time.sleep(0.1)                          # the grace has passed, but the backlog is still queued
    svc._eos_check()
    assert ended == []
    for _ in range(3):
        sub, item = svc._pop()
        svc._handle(sub, item)
    svc._eos_check()
    assert [b["frames"] for b in ended] == [3]
    # a message announced but never arrived: the end of stream comes after the grace
    svc._pending_eos.append((time.monotonic(), {"source": "g", "stream": "q/d", "frames": 4}))
    svc._eos_check()
    assert len(ended) == 1
    time.sleep(0.1)
    svc._eos_check()
    assert [b["frames"] for b in ended] == [3, 4]


def test_pre_decode_checks_reject_wrong_types_and_non_maps_but_not_other_key_orders(monkeypatch):
    import msgpack

    import appliance.service.base as base

    svc = make("live", queue_size=4)
    data = add_sub(svc, "d")
    decoded = []
    real = base.decode
    monkeypatch.setattr(base, "decode", lambda b, t: decoded.append(t) or real(b, t))
    hb = encode("heartbeat", svc.heartbeat_body())
    svc._on_sample(data, fake_sample("d", hb))                      # a wrong type
    assert "got a 'heartbeat' message" in svc.last_error
    for junk in (b"", b"\x00" * 50, b"\xc1"):                       # empty, not a map
        svc._on_sample(data, fake_sample("d", junk))
    assert svc.rejected == 4 and decoded == []                      # none of them was unpacked
    # another encoder's key order is not this codec's envelope start: decoded in full, accepted
    other = msgpack.packb({"v": 1, "body": {"source": "s", "stream": "x", "frames": 5}, "type": "end_of_stream"})
    svc._on_sample(data, fake_sample("d", other))
    assert decoded == ["end_of_stream"] and drain(svc) == [("d", 5)] and svc.rejected == 4


def test_no_service_shadows_a_private_method_of_the_base():
    """A service class that defines a name the base class uses privately (``_queue``, ``_pop``,
    ...) silently replaces the base's machinery: an inference service's own ``_queue`` once
    dropped every frame it was sent. Public hooks (``on_*``, ``handle``) are for overriding."""
    import importlib
    import inspect
    import pkgutil

    import services

    private = {n for n in dir(Service) if n.startswith("_") and not n.startswith("__")}
    assert "_pop" in private and "_enqueue_message" in private
    checked, clashes = 0, []
    for m in pkgutil.iter_modules(services.__path__):
        mod = importlib.import_module(f"services.{m.name}")
        for name, cls in inspect.getmembers(mod, inspect.isclass):
            if issubclass(cls, Service) and cls is not Service and cls.__module__ == mod.__name__:
                checked += 1
                clashes += [f"services.{m.name}.{name}.{n}" for n in cls.__dict__ if n in private]
    assert checked >= 10
    assert not clashes, clashes


def test_kernel_warm_up_runs_every_module_and_outlives_a_failing_one(caplog, monkeypatch):
    import sys
    import types

    ran = []
    for name, fn in (("_wu_a", lambda: ran.append("a")), ("_wu_b", None), ("_wu_c", lambda: ran.append("c"))):
        mod = types.ModuleType(name)
        if fn is None:
            def fn():
                raise RuntimeError("no cache")
        mod.warm_up_kernels = fn
        monkeypatch.setitem(sys.modules, name, mod)

    class Svc(Service):
        WARM_UP_KERNELS = ("_wu_a", "_wu_b", "_no_such_module", "_wu_c")

        def prepare(self):
            ran.append("prepare")

    svc = Svc({"services": {"svc": {}}}, "svc")
    with caplog.at_level("WARNING"):
        svc.ensure_prepared()
        svc.ensure_prepared()  # once
    assert ran == ["a", "c", "prepare"]
    assert "_wu_b" in caplog.text and "no cache" in caplog.text and "_no_such_module" in caplog.text


def test_a_prepared_bootstrap_has_the_distortion_kernels_loaded():
    # a promoted warm spare went from 0.1 s to ~2-4 s before its first output on a busy host when
    # its first projection loaded numba's cache; its preparation (before the take-over) does it
    # now. In a fresh interpreter: nothing else has loaded them.
    import subprocess
    import sys
    from pathlib import Path

    code = ("from services.bootstrap import BootstrapService\n"
            "from appliance.geometry import camera\n"
            "svc = BootstrapService({'services': {'bootstrap': {}}}, 'bootstrap')\n"
            "before = len(camera._distort.signatures) + len(camera._undistort.signatures)\n"
            "svc.ensure_prepared()\n"
            "print(before, len(camera._distort.signatures), len(camera._undistort.signatures))\n")
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    before, distort, undistort = (int(x) for x in out.stdout.split())
    assert before == 0 and distort >= 1 and undistort >= 1
