"""Zenoh sessions, configured in one place.

Topology (chosen for the appliance, one GPU PC): one **router** process listens on a
single loopback endpoint (``tcp/127.0.0.1:PORT``, default port 7447); every service opens a
``client`` session that connects to it. All traffic goes through the router, so no service
needs its own listening port, and a service can be restarted without the others noticing
more than a short gap. The router is a plain Python session in ``mode="router"`` (there is no
``zenohd`` binary here); ``appliance up`` / ``appliance replay`` start it as the first service
(``services/router.py``).

Multicast scouting is always disabled and only loopback endpoints are accepted unless a
config explicitly sets ``allow_non_loopback = true`` in ``[bus]``. Shared memory (SHM) transport
is enabled so that large buffers (camera frames) allocated through :func:`shm_provider`
travel zero-copy between processes on the host; everything else falls back to TCP.

``[bus]`` settings (all optional):

- ``rig`` (str, default ``"default"``): rig name, first component of every key (see keys.py).
- ``endpoint`` (str, default ``"tcp/127.0.0.1:7447"``): the router's endpoint.
- ``shm`` (bool, default true): enable the SHM transport.
- ``allow_non_loopback`` (bool, default false).
"""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass

from appliance.errors import ApplianceError, ConfigError


class BusError(ApplianceError):
    """The bus could not be opened (endpoint in use, bad config)."""

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")


@dataclass
class BusSettings:
    """The ``[bus]`` table of a config (see module docstring)."""

    rig: str = "default"
    endpoint: str = DEFAULT_ENDPOINT
    shm: bool = True
    allow_non_loopback: bool = False

    @classmethod
    def from_dict(cls, d: dict | None) -> "BusSettings":
        d = dict(d or {})
        known = {"rig", "endpoint", "shm", "allow_non_loopback"}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"[bus]: unknown setting(s) {sorted(unknown)} (known: {sorted(known)})")
        s = cls(**d)
        s.check()
        return s

    def check(self) -> None:
        from appliance.bus.keys import check_name

        check_name(self.rig, "bus.rig")
        if not self.endpoint.startswith("tcp/"):
            raise ConfigError(f"[bus] endpoint {self.endpoint!r}: expected tcp/HOST:PORT")
        host = self.endpoint[4:].rsplit(":", 1)[0]
        if host not in LOOPBACK_HOSTS and not self.allow_non_loopback:
            raise ConfigError(
                f"[bus] endpoint {self.endpoint!r} is not a loopback address; "
                "set allow_non_loopback = true to expose the bus"
            )


def free_local_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for tests and replay runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(settings: BusSettings, mode: str = "client", connect_timeout_s: float | None = None):
    """A ``zenoh.Config`` for ``mode`` ``"router"`` (listens) or ``"client"``/``"peer"`` (connects).

    Clients wait for the router forever (services may start before it) unless
    ``connect_timeout_s`` is given: then opening fails after that long without a router.
    """
    import zenoh

    if mode not in ("router", "client", "peer"):
        raise ConfigError(f"zenoh mode {mode!r}: expected router, client or peer")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if mode == "router":
        cfg.insert_json5("listen/endpoints", json.dumps([settings.endpoint]))
        cfg.insert_json5("connect/endpoints", "[]")
    else:
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("connect/endpoints", json.dumps([settings.endpoint]))
        if connect_timeout_s is None:
            # keep trying until the router is up (services may start before it), never give up
            cfg.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": -1}))
            cfg.insert_json5("connect/exit_on_failure", json.dumps({"router": False, "peer": False, "client": False}))
        else:
            ms = max(1, int(connect_timeout_s * 1000))
            cfg.insert_json5("connect/timeout_ms", json.dumps({"router": ms, "peer": ms, "client": ms}))
            cfg.insert_json5("connect/exit_on_failure", json.dumps({"router": True, "peer": True, "client": True}))
        cfg.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}),
        )
    cfg.insert_json5("transport/shared_memory/enabled", "true" if settings.shm else "false")
    return cfg


def open_session(settings: BusSettings, mode: str = "client", connect_timeout_s: float | None = None):
    """Open a Zenoh session; use it as a context manager (``with open_session(s) as z:``).

    Sessions must be closed, or a process with callbacks hangs at exit. ``connect_timeout_s``:
    see :func:`zenoh_config` (a client that must not wait for ever for the router).
    """
    import zenoh

    try:
        return zenoh.open(zenoh_config(settings, mode, connect_timeout_s))
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError and friends: say what failed
        verb = "listen on" if mode == "router" else "connect to"
        raise BusError(f"zenoh: cannot open a {mode} session to {verb} {settings.endpoint}: {exc}") from None


_SHM_PROVIDERS: dict[int, object] = {}


def shm_provider(pool_bytes: int = 64 << 20):
    """A process-wide SHM provider of ``pool_bytes``, or None where SHM is unavailable."""
    if pool_bytes in _SHM_PROVIDERS:
        return _SHM_PROVIDERS[pool_bytes]
    try:
        import zenoh.shm

        prov = zenoh.shm.ShmProvider.default_backend(pool_bytes)
    except Exception:  # noqa: BLE001 - no SHM on this platform/build: TCP fallback
        prov = None
    _SHM_PROVIDERS[pool_bytes] = prov
    return prov
