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
travel zero-copy between processes on the host; everything else goes over TCP. Zenoh's
implicit SHM for every message over 3 KB ("transport optimization", a 16 MB pool per
session) is turned off: a receiver -- the router included -- keeps every sender's SHM pool
mapped for its own lifetime, also after that sender died (eclipse-zenoh/zenoh#2787, open in
1.10), so each restart of a service would leave ~18 MB in every process it sent to. Live
camera frames go through frame rings instead (appliance.bus.frame_ring: named shared memory
that a restarted grabber reuses); Zenoh SHM carries only replay-mode frames (``shm_pool_mb``).

The ``[bus]`` settings are declared in :data:`BUS_SETTINGS` and checked with the rest of the
config before anything starts.

Settings ([bus], all optional):
    rig = "default"                  rig name, first component of every key (see keys.py)
    endpoint = "tcp/127.0.0.1:7447"  the router's endpoint, tcp/HOST:PORT (HOST loopback:
                                     127.0.0.0/8, [::1] or localhost)
    shm = true                       shared-memory transport for big payloads (camera frames)
    shm_pool_mb = 64.0               replay mode: a publishing process's Zenoh SHM pool for them,
                                     MiB (a full pool sends by TCP) [1.0..4096.0]
    frame_ring_slots = 4             live mode: they go through a frame ring of this many slots per
                                     camera instead (appliance.bus.frame_ring; a consumer more
                                     frames behind loses the frame) [2..64]
    allow_non_loopback = false       accept an endpoint that is not loopback (exposes the bus)
    calibration_from = ""            the service whose calibration messages the rig takes ("": any;
                                     either way one that does not fit the running rig is rejected)
    connect_timeout_s = 10.0         a client session fails if no router answers by then (s)
                                     [0.1..600.0]

Every session opens with a timeout (``connect_timeout_s``): a client that finds no router
there by then fails with :class:`BusError` naming the endpoint, so nothing waits for ever.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from dataclasses import dataclass

from appliance.errors import ApplianceError, ConfigError
from appliance.service.config import Setting, check_table


class BusError(ApplianceError):
    """The bus could not be opened (endpoint in use, bad config)."""

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: host names taken as loopback besides 127.0.0.0/8 and ::1
LOOPBACK_NAMES = ("localhost",)

#: the ``[bus]`` table
BUS_SETTINGS = (
    Setting("rig", "default", "rig name, first component of every key (see keys.py)"),
    Setting("endpoint", DEFAULT_ENDPOINT, "the router's endpoint, tcp/HOST:PORT (HOST loopback: "
            "127.0.0.0/8, [::1] or localhost)"),
    Setting("shm", True, "shared-memory transport for big payloads (camera frames)"),
    Setting("shm_pool_mb", 64.0, "replay mode: a publishing process's Zenoh SHM pool for them, MiB (a full pool "
            "sends by TCP)", min=1.0, max=4096.0),
    Setting("frame_ring_slots", 4, "live mode: they go through a frame ring of this many slots per camera "
            "instead (appliance.bus.frame_ring; a consumer more frames behind loses the frame)", min=2, max=64),
    Setting("allow_non_loopback", False, "accept an endpoint that is not loopback (exposes the bus)"),
    Setting("calibration_from", "", "the service whose calibration messages the rig takes (\"\": any; "
            "either way one that does not fit the running rig is rejected)"),
    Setting("connect_timeout_s", 10.0, "a client session fails if no router answers by then (s)",
            min=0.1, max=600.0),
)


def parse_endpoint(endpoint) -> tuple[str, int]:
    """``tcp/HOST:PORT`` -> (host, port), host without IPv6 brackets; ConfigError if malformed."""
    if not isinstance(endpoint, str) or not endpoint.startswith("tcp/"):
        raise ConfigError(f"[bus] endpoint = {endpoint!r}: expected tcp/HOST:PORT")
    rest = endpoint[4:]
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"[bus] endpoint = {endpoint!r}: expected tcp/HOST:PORT (no port)")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(f"[bus] endpoint = {endpoint!r}: port {port!r} is not in 1..65535")
    if host.startswith("["):
        if not host.endswith("]"):
            raise ConfigError(f"[bus] endpoint = {endpoint!r}: unbalanced [ ] around the IPv6 address")
        host = host[1:-1]
    elif ":" in host:
        raise ConfigError(f"[bus] endpoint = {endpoint!r}: write an IPv6 address in brackets, tcp/[::1]:PORT")
    return host, int(port)


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass
class BusSettings:
    """The ``[bus]`` table of a config (see module docstring)."""

    rig: str = "default"
    endpoint: str = DEFAULT_ENDPOINT
    shm: bool = True
    shm_pool_mb: float = 64.0
    frame_ring_slots: int = 4
    allow_non_loopback: bool = False
    calibration_from: str = ""
    connect_timeout_s: float = 10.0

    @classmethod
    def from_dict(cls, d: dict | None) -> "BusSettings":
        s = cls(**check_table(d if d is not None else {}, BUS_SETTINGS, "bus"))
        s.check()
        return s

    @property
    def host_port(self) -> tuple[str, int]:
        return parse_endpoint(self.endpoint)

    def check(self) -> None:
        from appliance.bus.keys import check_name

        check_name(self.rig, "bus.rig")
        host, _ = parse_endpoint(self.endpoint)
        if not is_loopback(host) and not self.allow_non_loopback:
            raise ConfigError(
                f"[bus] endpoint {self.endpoint!r} is not a loopback address (127.0.0.0/8, [::1], localhost); "
                "set allow_non_loopback = true to expose the bus"
            )


def endpoint_listening(settings: BusSettings, timeout_s: float = 0.5) -> bool:
    """Whether something accepts TCP connections on the endpoint right now."""
    host, port = settings.host_port
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def free_local_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for tests and replay runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(settings: BusSettings, mode: str = "client", connect_timeout_s: float | None = None):
    """A ``zenoh.Config`` for ``mode`` ``"router"`` (listens) or ``"client"``/``"peer"`` (connects).

    A client waits ``connect_timeout_s`` (default: ``settings.connect_timeout_s``) for the
    router; opening fails after that long without one. ``connect_timeout_s = -1``: wait for
    ever (only for code that guards the wait itself).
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
            connect_timeout_s = settings.connect_timeout_s
        if connect_timeout_s < 0:
            # keep trying until the router is up (services may start before it), never give up
            cfg.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": -1}))
            cfg.insert_json5("connect/exit_on_failure", json.dumps({"router": False, "peer": False, "client": False}))
        else:
            ms = max(1, int(connect_timeout_s * 1000))
            cfg.insert_json5("connect/timeout_ms", json.dumps({"router": ms, "peer": ms, "client": ms}))
            cfg.insert_json5("connect/exit_on_failure", json.dumps({"router": True, "peer": True, "client": True}))
        cfg.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 2}),
        )
    cfg.insert_json5("transport/shared_memory/enabled", "true" if settings.shm else "false")
    # no implicit SHM for mid-size messages: receivers never unmap a dead sender's pool (see above)
    cfg.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")
    return cfg


def open_session(settings: BusSettings, mode: str = "client", connect_timeout_s: float | None = None):
    """Open a Zenoh session; use it as a context manager (``with open_session(s) as z:``).

    Sessions must be closed, or a process with callbacks hangs at exit. ``connect_timeout_s``:
    see :func:`zenoh_config` (default ``settings.connect_timeout_s``).
    """
    import zenoh

    try:
        return zenoh.open(zenoh_config(settings, mode, connect_timeout_s))
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError and friends: say what failed
        verb = "listen on" if mode == "router" else "connect to"
        raise BusError(f"zenoh: cannot open a {mode} session to {verb} {settings.endpoint}: {exc}") from None


_SHM_PROVIDERS: dict[int, object] = {}


def shm_provider(pool_bytes: int = 64 << 20):
    """A process-wide SHM provider of ``pool_bytes`` (one per size), or None where SHM is unavailable."""
    if pool_bytes in _SHM_PROVIDERS:
        return _SHM_PROVIDERS[pool_bytes]
    try:
        import zenoh.shm

        prov = zenoh.shm.ShmProvider.default_backend(pool_bytes)
    except Exception:  # noqa: BLE001 - no SHM on this platform/build: TCP fallback
        prov = None
    _SHM_PROVIDERS[pool_bytes] = prov
    return prov
