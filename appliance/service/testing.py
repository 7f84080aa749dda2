"""Helpers for tests and tools that talk to services over the bus from outside.

``BusProbe`` opens one Zenoh session (a router by default, so a test needs no router
process), records every service's latest heartbeat, collects messages on chosen keys and
publishes raw bytes (to inject malformed messages).

    with BusProbe(settings) as probe:
        probe.collect(keys.skeletons(rig))
        proc = start_service("association", cfg_path)
        probe.wait_heartbeat("association", lambda hb: hb["state"] != "starting")
        probe.put(keys.body_detections(rig), b"garbage")
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from appliance.bus import keys
from appliance.bus.codec import decode, decode_any
from appliance.bus.session import BusSettings, open_session

REPO = Path(__file__).resolve().parents[2]


class BusProbe:
    def __init__(self, settings: BusSettings, mode: str = "router"):
        self.settings = settings
        self.mode = mode
        self.heartbeats: dict[str, dict] = {}
        self.received: dict[str, list[bytes]] = {}
        self._cond = threading.Condition()
        self._subs = []
        self.session = None

    def __enter__(self) -> "BusProbe":
        self.session = open_session(self.settings, self.mode).__enter__()
        self._subs.append(self.session.declare_subscriber(keys.heartbeats(self.settings.rig), self._on_heartbeat))
        return self

    def __exit__(self, *exc) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.__exit__(*exc)

    def _on_heartbeat(self, sample) -> None:
        try:
            hb = decode(sample.payload.to_bytes(), "heartbeat")
        except Exception:  # noqa: BLE001
            return
        with self._cond:
            self.heartbeats[hb["service"]] = hb
            self._cond.notify_all()

    def collect(self, key: str) -> None:
        """Start recording raw payloads published on ``key`` into ``received[key]``."""
        self.received.setdefault(key, [])

        def cb(sample, _k=key):
            with self._cond:
                self.received[_k].append(sample.payload.to_bytes())
                self._cond.notify_all()

        self._subs.append(self.session.declare_subscriber(key, cb))

    def put(self, key: str, payload: bytes, block: bool = False) -> None:
        """Publish ``payload`` on ``key``; ``block``: wait for room instead of letting Zenoh drop
        it on a full queue (its default for puts), for tests that count every message."""
        import zenoh

        if block:
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        else:
            self.session.put(key, payload)

    def wait(self, predicate: Callable[[], bool], timeout: float, what: str):
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
                self._cond.wait(min(left, 0.1))

    def wait_heartbeat(self, service: str, predicate: Callable[[dict], bool] = lambda hb: True, timeout: float = 30.0) -> dict:
        self.wait(lambda: service in self.heartbeats and predicate(self.heartbeats[service]), timeout, f"{service} heartbeat")
        return self.heartbeats[service]

    def wait_messages(self, key: str, count: int, timeout: float = 30.0) -> list[bytes]:
        self.wait(lambda: len(self.received.get(key, [])) >= count, timeout, f"{count} message(s) on {key}")
        return list(self.received[key])

    @staticmethod
    def decode(data: bytes):
        return decode_any(data)


def start_service(module: str, config_path: str | Path, section: str | None = None, env: dict | None = None, **kw):
    """Start ``python -m services.<module>`` as a process (stdout/stderr piped unless given)."""
    cmd = [sys.executable, "-m", f"services.{module}", "--config", str(config_path), "--section", section or module]
    full_env = dict(os.environ, **(env or {}))
    kw.setdefault("stdout", subprocess.PIPE)
    kw.setdefault("stderr", subprocess.PIPE)
    return subprocess.Popen(cmd, cwd=str(REPO), env=full_env, text=True, **kw)
