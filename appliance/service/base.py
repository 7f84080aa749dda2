"""Service base: one OS process that subscribes, calls the library, publishes.

A service subclasses :class:`Service` and is started with :func:`main` from
``services/<name>.py`` (``python -m services.<name> --config FILE [--section NAME]``).

What the base does for every service:

- loads its ``[services.<section>]`` table and the shared ``[bus]`` table, opens one Zenoh
  session (client of the router, see appliance.bus.session) and closes it on exit;
- input queues: one per subscription, fed by Zenoh callbacks, drained by the main thread in
  arrival order. ``mode = "live"`` (default): data queues are bounded to ``queue_size``
  (default 2) and the *newest* message wins (the oldest is dropped and counted);
  control inputs (calibration, end-of-stream) are never dropped. ``mode = "replay"``: all
  queues are unbounded and publishers block instead of dropping: lossless and in order;
- decode + validation of every input (appliance.bus.codec); a bad message is counted as
  *rejected*, logged with its key and the reason, and the service goes on; an exception in a
  handler is counted as an *error*, logged, and the service goes on;
- a heartbeat (``heartbeat`` message) on ``mocap/<rig>/service/<section>/heartbeat`` every
  ``heartbeat_s`` (default 1.0) seconds with msgs in/out, dropped, rejected, errors, fps and
  processing latency (receive -> handled, milliseconds);
- end of stream: with ``eos_from = ["svc", ...]`` the service ends (exit code 0) once every
  listed service has sent ``end_of_stream`` and all announced messages were handled
  (hook :meth:`Service.on_streams_ended`);
- clean shutdown on SIGINT / SIGTERM (exit code 0); under the supervisor it also ends when
  the supervisor dies, even by ``kill -9`` (PR_SET_PDEATHSIG and a parent watchdog);
- warm standby: ``standby = true`` has the supervisor keep a spare process (``--standby``)
  that has done :meth:`Service.prepare` (imports, model loads) and waits off the bus for a
  line on its stdin; when the running process exits the supervisor promotes the spare at
  once (a take-over skips the slow start) and starts a new spare a little later;
- exit codes: 0 done, :data:`EXIT_FATAL` (78) for a configuration or data error that a
  restart would not cure (the supervisor does not restart it and stops, naming the reason),
  :data:`EXIT_BUS` (69) when the bus cannot be reached (a restart may help), others: a crash.

A service declares its own settings in ``SETTINGS`` (appliance.service.config.Setting) and
reads them in :meth:`Service.configure` with ``s.get(name)``; the common settings below
come with every service.

Settings ([services.<name>], common to every service):
    module = ""             services/<module>.py to run (default: the table's name)
    mode = "live"           live (bounded queues, newest wins) or replay (lossless); default: the
                            top-level mode [one of "live", "replay"]
    queue_size = 2          live mode: messages kept per input queue [1..100000]
    heartbeat_s = 1.0       seconds between heartbeats [0.01..3600.0]
    eos_from = []           end (exit 0) once these services sent end_of_stream
    restart = true          supervisor: restart the service when it crashes (live mode)
    sink = false            supervisor (replay): the run ends once every sink has exited
    standby = false         supervisor (live): keep a warm spare process of this service (imports
                            and model loading done, not yet on the bus) that takes over at once when
                            the running one exits; costs the spare's memory
    max_message_mb = 256.0  a message bigger than this is rejected before it is decoded (MiB) [>=
                            0.001]
    log_every_s = 5.0       repeated errors of one kind are logged once per this many seconds, with
                            the count of those held back [>= 0.0]
    log_level = "INFO"      DEBUG, INFO, WARNING or ERROR [one of "DEBUG", "INFO", "WARNING",
                            "ERROR", "debug", "info", "warning", "error"]
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import resource
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from appliance.bus import frame_ring, keys
from appliance.bus.codec import decode, encode
from appliance.bus.schemas import MessageError
from appliance.bus.session import BusError, BusSettings, open_session, shm_provider
from appliance.errors import ApplianceError, ConfigError
from appliance.service import profiling
from appliance.service.config import Setting, Settings, load_config, service_section

#: exit code of a service that stopped on a configuration or data error (do not restart)
EXIT_FATAL = 78
#: exit code of a service whose bus session could not be opened (restart may help)
EXIT_BUS = 69
#: environment variable naming a folder where a failing service writes ``<section>.reason``
REASON_DIR_ENV = "APPLIANCE_REASON_DIR"

#: settings every ``[services.<name>]`` table may have
COMMON_SETTINGS = (
    Setting("module", "", "services/<module>.py to run (default: the table's name)"),
    Setting("mode", "live", "live (bounded queues, newest wins) or replay (lossless); default: "
            "the top-level mode", choices=("live", "replay")),
    Setting("queue_size", 2, "live mode: messages kept per input queue", min=1, max=100000),
    Setting("heartbeat_s", 1.0, "seconds between heartbeats", min=0.01, max=3600.0),
    Setting("eos_from", [], "end (exit 0) once these services sent end_of_stream", items=str),
    Setting("restart", True, "supervisor: restart the service when it crashes (live mode)"),
    Setting("sink", False, "supervisor (replay): the run ends once every sink has exited"),
    Setting("standby", False, "supervisor (live): keep a warm spare process of this service (imports and "
            "model loading done, not yet on the bus) that takes over at once when the running one exits; "
            "costs the spare's memory"),
    Setting("max_message_mb", 256.0, "a message bigger than this is rejected before it is decoded (MiB)",
            min=0.001),
    Setting("log_every_s", 5.0, "repeated errors of one kind are logged once per this many seconds, with "
            "the count of those held back", min=0.0),
    Setting("log_level", "INFO", "DEBUG, INFO, WARNING or ERROR",
            choices=("DEBUG", "INFO", "WARNING", "ERROR", "debug", "info", "warning", "error")),
)


def wait_for_settings(timeout_s: float = 60.0) -> tuple[Setting, Setting]:
    """Declarations of ``wait_for`` / ``wait_timeout_s`` (sources; :meth:`Service.configure_wait_for`)."""
    return (
        Setting("wait_for", [], "service sections whose \"ready\" heartbeat must be seen first", items=str),
        Setting("wait_timeout_s", float(timeout_s), "give up (exit code 1) if they are not all ready by then",
                min=0.0),
    )


#: payloads at least this big go through a shared-memory buffer when SHM is available
SHM_MIN_BYTES = 256 * 1024
#: first bytes a message can start with: a msgpack map (fixmap, map16, map32)
_MAP_MARKERS = frozenset(range(0x80, 0x90)) | {0xDE, 0xDF}
#: start of every message this codec encodes ({"type": ..., "v": ..., "body": ...}, in that order)
_ENVELOPE_START = b"\x83\xa4type"
_NUMBERS = re.compile(r"[0-9]+")


def message_prefix(type_name: str) -> bytes:
    """The first bytes of an encoded ``type_name`` message (appliance.bus.codec.encode)."""
    import msgpack

    return _ENVELOPE_START + msgpack.packb(type_name)


@dataclass
class _Subscription:
    key: str
    type_name: str
    handler: Callable[[dict, str], None]
    lossless: bool
    capacity: int
    counted: bool = True
    queue: deque = field(default_factory=deque)
    zenoh_sub: object = None
    #: camera frames: the handler needs no pixels (a ring frame's ref header is the body)
    header_only: bool = False
    #: first bytes of a well-formed message of ``type_name`` from this codec (pre-decode check)
    prefix: bytes = b""

    def __post_init__(self):
        if not self.prefix:
            self.prefix = message_prefix(self.type_name)


def _shm_policy():
    import zenoh.shm

    return zenoh.shm.GarbageCollect(zenoh.shm.JustAlloc(), zenoh.shm.JustAlloc())


class Publisher:
    """Encodes and publishes one message type on one key.

    Payloads of at least ``SHM_MIN_BYTES`` go through a Zenoh shared-memory buffer when
    ``use_shm`` and SHM is available (receivers on the host map it instead of copying it
    through TCP); otherwise, or when the SHM pool is exhausted, they go as plain bytes.
    Usable on its own: ``Publisher(session.declare_publisher(key), key, "camera_frame")``.
    """

    def __init__(self, zpub, key: str, type_name: str, use_shm: bool = False, on_put: Callable[[], None] | None = None,
                 shm_pool_bytes: int = 64 << 20, ring_slots: int = 0, endpoint: str = ""):
        self.key, self.type_name, self._pub = key, type_name, zpub
        self._use_shm = bool(use_shm)
        #: live mode: big payloads go through a frame ring (appliance.bus.frame_ring) of this
        #: many slots instead of Zenoh SHM (0: Zenoh SHM)
        self._ring = None
        if use_shm and ring_slots and frame_ring.available():
            self._ring = frame_ring.FrameRing(frame_ring.ring_name(endpoint, key), ring_slots)
        self.ring_puts = 0
        self._shm = None  # the process's SHM provider, made at the first big payload
        #: pool size (bytes): ``[bus] shm_pool_mb``, at least two of the first big payloads
        self.shm_pool_bytes = int(shm_pool_bytes)
        self._on_put = on_put
        self.shm_puts = 0
        self.tcp_puts = 0

    @property
    def matching(self) -> bool:
        """Whether any subscriber matches this publisher's key right now."""
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:  # noqa: BLE001 - not supported: assume yes
            return True

    def put(self, body: dict) -> None:
        self.put_bytes(encode(self.type_name, body))

    def put_parts(self, parts, header: dict | None = None) -> None:
        """Publish an encoded message given as consecutive byte chunks (e.g. a header and an
        image's memoryview): copied straight into a frame ring's slot, else joined with one
        copy (Zenoh's SHM buffers take only bytes). ``header``: the message's small fields,
        carried by the ring's ``frame_ref`` too (consumers that need no pixels read only it)."""
        if self._ring is not None and sum(memoryview(p).nbytes for p in parts) >= SHM_MIN_BYTES:
            if self._put_ring(parts, header):
                return
        self.put_bytes(b"".join(parts))

    def _put_ring(self, parts, header: dict | None = None) -> bool:
        try:
            ref = self._ring.write_parts(parts)
        except (OSError, ValueError):  # /dev/shm full or gone: Zenoh SHM or plain bytes from now on
            self._ring.close()
            self._ring = None
            return False
        if header is not None:
            ref = dict(ref, header=header)
        self._pub.put(encode("frame_ref", ref))
        self.ring_puts += 1
        if self._on_put is not None:
            self._on_put()
        return True

    def put_bytes(self, data: bytes) -> None:
        """Publish an already encoded message."""
        sent = False
        n = len(data)
        if self._ring is not None and n >= SHM_MIN_BYTES and self._put_ring((data,)):
            return
        if self._use_shm and n >= SHM_MIN_BYTES:
            if self._shm is None:
                self._shm = shm_provider(max(self.shm_pool_bytes, 2 * n))
                self._use_shm = self._shm is not None
        if self._shm is not None and n >= SHM_MIN_BYTES:
            try:
                # buffers the receivers released are reclaimed (garbage-collected) when the
                # pool is full; plain JustAlloc would fail for good once every chunk was used
                buf = self._shm.alloc(n, _shm_policy())
                buf[0:n] = data
                self._pub.put(buf)
                self.shm_puts += 1
                sent = True
            except Exception:  # noqa: BLE001 - pool exhausted / no SHM: TCP fallback
                sent = False
        if not sent:
            self._pub.put(data)
            self.tcp_puts += 1
        if self._on_put is not None:
            self._on_put()


class CalibrationSource:
    """The rig's calibration as served by the service that is its source (a detector on a
    dataset or on rendered frames, a replayed dataset): the ``calibration`` message, its
    ``source`` the service's section; a queryable on the same key that answers it (services
    started later ask it, :meth:`Service.subscribe_calibration`), and a control (never
    dropped) publisher. Published at once unless ``publish_now`` is false.

    :meth:`put` publishes it again; :meth:`put_before_first` once, right before the service's
    first outputs (services that subscribed after start-up and do not query -- replay mode --
    get the rig before what depends on it); :meth:`put_due` when ``every_s`` (2 s) have passed
    since the last one (live: a subscriber whose query went unanswered)."""

    def __init__(self, service: "Service", cameras, publish_now: bool = True, every_s: float = 2.0):
        from appliance.bus.convert import calibration_body

        key = keys.calibration(service.rig)
        self.body = dict(calibration_body(cameras), source=service.section)
        data = encode("calibration", self.body)
        self.every_s = float(every_s)
        self._queryable = service.session.declare_queryable(key, lambda q: q.reply(key, data))
        self._pub = service.publisher(key, "calibration", control=True)
        self._first_sent = False
        self._sent_at = time.monotonic()
        if publish_now:
            self.put()

    def put(self) -> None:
        self._pub.put(self.body)
        self._sent_at = time.monotonic()

    def put_before_first(self) -> None:
        if not self._first_sent:
            self._first_sent = True
            self.put()

    def put_due(self) -> None:
        if time.monotonic() - self._sent_at > self.every_s:
            self.put()


class Service:
    """Base class of every appliance service (see module docstring)."""

    #: zenoh mode of this process's session
    session_mode = "client"
    #: seconds the main loop waits for input when :meth:`tick` has nothing to do
    idle_wait_s = 0.05
    #: seconds to wait for announced messages after all end-of-stream messages arrived
    eos_grace_s = 5.0
    #: run with default settings when the config has no [services.<section>] table
    allow_missing_section = False
    #: this service's own settings (appliance.service.config.Setting); None: not declared
    #: (older services: their keys are only checked when the process reads them)
    SETTINGS: tuple[Setting, ...] | None = None
    #: library modules whose ``warm_up_kernels()`` runs before :meth:`prepare` (a warm standby:
    #: before it is promoted), so their compiled kernels are loaded from numba's cache -- ~0.3
    #: s on an idle host, seconds on a busy one -- before the bus and not by the first frame
    #: after a start or a take-over; e.g. ``("appliance.geometry.camera",)`` for a service that
    #: projects through the lens model
    WARM_UP_KERNELS: tuple[str, ...] = ()

    @classmethod
    def check_settings(cls, table: dict, where: str) -> None:
        """Checks across settings (``table``: declared values with defaults filled in), run
        by the config check before start-up; raise ConfigError. Default: none."""

    @classmethod
    def declared_settings(cls) -> tuple[Setting, ...]:
        """The common settings and this class's own (``SETTINGS`` along the class hierarchy)."""
        out = {s.name: s for s in COMMON_SETTINGS}
        for klass in reversed(cls.__mro__):
            for s in klass.__dict__.get("SETTINGS") or ():
                out[s.name] = s
        return tuple(out.values())

    def __init__(self, config: dict, section: str, config_path: str | Path = "config"):
        self.config = config
        self.section = section
        self.config_path = str(config_path)
        keys.check_name(section, "service section")
        if self.allow_missing_section and section not in config.get("services", {}):
            table = {}
        else:
            table = service_section(config, section, config_path)
        self.settings = Settings(table, f"services.{section}", self.declared_settings())
        self.bus = BusSettings.from_dict(config.get("bus"))
        self.rig = self.bus.rig
        s = self.settings
        self.mode = s.get("mode") if "mode" in s else config.get("mode", "live")
        if self.mode not in ("live", "replay"):
            raise ConfigError(f"[services.{section}] mode = {self.mode!r}: expected live or replay")
        self.queue_size = s.get("queue_size")
        self.heartbeat_s = s.get("heartbeat_s")
        self.eos_from = list(s.get("eos_from"))
        self.max_message_bytes = int(s.get("max_message_mb") * 2**20)
        self.log_every_s = s.get("log_every_s")
        self._log_lock = threading.Lock()
        self._log_state: dict[str, tuple[float, int]] = {}
        for name in ("module", "restart", "sink", "log_level"):
            s.get(name)
        self.log = logging.getLogger(section)
        # counters (heartbeat)
        self.msgs_in = self.msgs_out = self.dropped = self.rejected = self.errors = 0
        self._profiling = False  # APPLIANCE_PROFILE (appliance.service.profiling), set in run()
        self.last_error = ""
        self._lat_sum = 0.0
        self._lat_n = 0
        self._lat_max = 0.0
        self._started = time.monotonic()
        # input machinery
        self._cond = threading.Condition()
        self._subs: list[_Subscription] = []
        self._seq = 0
        self._stop = threading.Event()
        self.exit_code = 0
        self.state = "starting"
        self.session = None
        self._handled_by_key: dict[str, int] = {}
        self._arrived_t_by_key: dict[str, float] = {}   # key -> monotonic time of its last message
        self._arrived_by_key: dict[str, int] = {}       # key -> messages queued so far
        self._eos: dict[str, dict] = {}
        self._pending_eos: list[tuple[float, dict]] = []
        self._calib_query_t = 0.0
        self.configure(s)
        s.finish()

    # -- hooks for subclasses -----------------------------------------------------------
    def configure(self, s: Settings) -> None:
        """Read this service's own settings from ``s`` (before the session opens)."""

    def prepare(self) -> None:
        """Slow start-up work that needs no bus (imports, model loads), before the session
        opens. A warm standby (``standby = true``) does it before it is promoted, so a
        take-over skips it. Runs once."""

    def setup(self) -> None:
        """Declare subscriptions (:meth:`subscribe`) and publishers (:meth:`publisher`)."""

    def tick(self) -> bool:
        """Do periodic work when no input is pending; return True if there may be more."""
        return False

    def on_end_of_stream(self, body: dict) -> None:
        """Called for every ``end_of_stream`` message once all the messages it announces on its
        stream were handled (or ``eos_grace_s`` passed), before the ``eos_from`` bookkeeping."""

    def on_streams_ended(self) -> None:
        """All ``eos_from`` streams ended and were handled: by default stop with exit code 0."""
        self.stop(0)

    def teardown(self) -> None:
        """Release resources (files, viewers) before the session closes."""

    # -- API for subclasses ---------------------------------------------------------------
    def subscribe(
        self,
        key: str,
        type_name: str,
        handler: Callable[[dict, str], None],
        lossless: bool = False,
        counted: bool = True,
        header_only: bool = False,
    ):
        """Queue messages of ``type_name`` on ``key`` for ``handler(body, key)`` (main thread).

        ``lossless``: never drop (control inputs); ``counted``: include in msgs_in / latency
        (False for monitoring inputs such as other services' heartbeats). ``header_only``
        (camera frames): the handler reads no pixels, so a frame waiting in a frame ring is
        not copied out: the body is its ``frame_ref``'s header (no ``image`` key; other
        frames come whole).
        """
        sub = _Subscription(
            key, type_name, handler, lossless or self.mode == "replay", max(1, self.queue_size), counted,
            header_only=header_only,
        )
        sub.zenoh_sub = self.session.declare_subscriber(key, lambda sample, _s=sub: self._on_sample(_s, sample))
        self._subs.append(sub)
        return sub

    # -- sources: start once the other services are ready --------------------------------
    def configure_wait_for(self, s: Settings, default_timeout_s: float = 60.0) -> None:
        """Read ``wait_for`` (service sections whose "ready" heartbeat must be seen first) and
        ``wait_timeout_s`` (exit code 1 if they are not all ready by then)."""
        self.wait_for = set(s.get("wait_for", [], list))
        self.wait_timeout_s = float(s.get("wait_timeout_s", default_timeout_s, float))
        unknown = self.wait_for - set(self.config.get("services", {})) - {"router"}
        if unknown:
            from appliance.service.config import did_you_mean

            names = ", ".join(f"{n!r}{did_you_mean(n, self.config.get('services', {}))}" for n in sorted(unknown))
            raise ConfigError(f"[services.{self.section}] wait_for: no such service {names}")
        self._ready: set[str] = set()
        self._wait_start = time.monotonic()

    def subscribe_wait_for(self) -> None:
        """In ``setup``: watch the heartbeats of the ``wait_for`` services."""
        if self.wait_for:
            self.subscribe(keys.heartbeats(self.rig), "heartbeat", self._on_ready_heartbeat, lossless=True, counted=False)
        self._wait_start = time.monotonic()

    def _on_ready_heartbeat(self, body, key):
        if body["state"] in ("ready", "running"):
            self._ready.add(body["service"])

    def waiting_for_services(self, also_ready: bool = True, what: str = "") -> bool:
        """True while a ``wait_for`` service is not ready yet (or ``also_ready`` is False);
        after ``wait_timeout_s`` it logs what was missing and stops with exit code 1."""
        missing = self.wait_for - self._ready
        if not missing and also_ready:
            return False
        if time.monotonic() - self._wait_start > self.wait_timeout_s:
            self.log.error("services never became ready: %s", sorted(missing) or what)
            self.stop(1)
        return True

    def subscribe_calibration(self, handler: Callable[[dict, str], None]):
        """Subscribe to the rig's ``calibration`` (lossless) for ``handler(body, key)``. Until
        the first one arrives, live services also query the calibration queryable every 2 s
        (a service started after the source); the reply goes through the same queue, so the
        handler always runs on the main thread.

        Guarded (:meth:`check_calibration`): a calibration from another source than ``[bus]
        calibration_from``, or one that does not fit the running rig (other cameras or image
        sizes), is rejected and counted and never reaches ``handler``; values that cannot be a
        calibration (non-finite, singular K, non-rotation R) are rejected on decode."""
        def first(body, key):
            self.check_calibration(body)
            self._calib_seen = True
            self._rig_cameras = [(c["name"], int(c["width"]), int(c["height"])) for c in body["cameras"]]
            handler(body, key)

        self._rig_cameras = None
        self._calib_seen = False
        self._calib_sub = self.subscribe(keys.calibration(self.rig), "calibration", first, lossless=True)
        return self._calib_sub

    def check_calibration(self, body: dict) -> None:
        """Raise MessageError unless ``body`` may replace the running rig's calibration."""
        want = self.bus.calibration_from
        source = body.get("source", "")
        if want and source != want:
            raise MessageError("calibration", "source", f"from {source or 'an unnamed publisher'!r}; this rig "
                               f"takes its calibration only from {want!r} ([bus] calibration_from)")
        cams = [(c["name"], int(c["width"]), int(c["height"])) for c in body["cameras"]]
        if self._rig_cameras is not None and cams != self._rig_cameras:
            raise MessageError("calibration", "cameras", f"cameras {cams} do not fit the running rig "
                               f"{self._rig_cameras} (restart the services to change the rig)")

    def serve_calibration(self, cameras, publish_now: bool = True) -> CalibrationSource:
        """Be the rig's calibration source for ``cameras`` (a CameraGroup): see
        :class:`CalibrationSource`; call in :meth:`setup`."""
        return CalibrationSource(self, cameras, publish_now)

    def _request_calibration(self) -> None:
        if getattr(self, "_calib_sub", None) is None or self._calib_seen or self.mode != "live":
            return
        if time.monotonic() - self._calib_query_t <= 2.0:
            return
        self._calib_query_t = time.monotonic()
        self.session.get(keys.calibration(self.rig), self._on_calibration_reply, timeout=1.0)

    def _on_calibration_reply(self, reply) -> None:
        if reply.ok is not None:
            self._on_sample(self._calib_sub, reply.ok)

    def publisher(self, key: str, type_name: str, control: bool = False, use_shm: bool = False) -> Publisher:
        """A publisher of ``type_name`` on ``key``: blocks when congested in replay mode or for
        control messages, drops (newest wins downstream) in live mode."""
        import zenoh

        block = control or self.mode == "replay"
        zpub = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
        )
        return Publisher(zpub, key, type_name, use_shm and self.bus.shm, on_put=self._count_out,
                         shm_pool_bytes=int(self.bus.shm_pool_mb * 2**20),
                         ring_slots=self.bus.frame_ring_slots if self.mode == "live" else 0,
                         endpoint=self.bus.endpoint)

    def _count_out(self) -> None:
        self.msgs_out += 1
        if self.msgs_out == 1:
            self._send_heartbeat()  # at once: the first output tells watchers it is flowing

    def stop(self, code: int = 0) -> None:
        """Ask the main loop to finish; the process exits with ``code``."""
        self.exit_code = code
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def record_error(self, what: str, exc: BaseException | None = None) -> None:
        """Count a processing error, log it (with traceback for the first few) and go on."""
        self.errors += 1
        self.last_error = what if exc is None else f"{what}: {exc}"
        self.log_limited(logging.ERROR, f"error {what}", "%s", self.last_error,
                         exc_info=exc if self.errors <= 3 else None)

    # -- machinery --------------------------------------------------------------------------
    def _on_sample(self, sub: _Subscription, sample) -> None:
        """Zenoh's callback: check and decode first (a bad message is rejected here and never
        takes a queue slot, so garbage cannot evict valid messages), then queue.

        Cheap checks come before the full decode, each O(1): the size (``max_message_mb``),
        the first byte (a msgpack map), and for a message that starts like this codec's
        envelope, its type name (a wrong-type message is rejected without being unpacked)."""
        if self._profiling:
            profiling.profile_this_thread()
        key = str(sample.key_expr)
        t = time.perf_counter()
        payload = sample.payload
        n = len(payload)
        if n > self.max_message_bytes:
            self._reject_cheap(key, f"reject {key} oversized", MessageError(
                sub.type_name, "", f"{n} bytes, more than max_message_mb = {self.max_message_bytes / 2**20:g}"))
            return
        data = payload.to_bytes()
        if not data or data[0] not in _MAP_MARKERS:
            self._reject_cheap(key, f"reject {key} not a map", None, sub.type_name, data)
            return
        if sub.type_name == "camera_frame" and data.startswith(frame_ring.ref_prefix()):
            if sub.header_only:   # no pixels needed: the ref's header, the ring is not read
                try:
                    header = decode(data, "frame_ref").get("header")
                except MessageError as exc:
                    with self._cond:
                        self._handled_by_key[key] = self._handled_by_key.get(key, 0) + 1
                        self._reject(key, exc)
                    return
                if header is not None:
                    self._enqueue_message(sub, key, t, dict(header))
                    return
            try:
                data = frame_ring.resolve(data)   # a live frame waiting in its shared-memory ring
            except frame_ring.StaleFrame:
                with self._cond:
                    self._handled_by_key[key] = self._handled_by_key.get(key, 0) + 1
                    self.dropped += 1             # written over before we read it: a live-mode drop
                return
            except MessageError as exc:
                with self._cond:
                    self._handled_by_key[key] = self._handled_by_key.get(key, 0) + 1
                    self._reject(key, exc)
                return
        if data.startswith(_ENVELOPE_START) and not data.startswith(sub.prefix):
            self._reject_cheap(key, f"reject {key} type", None, sub.type_name, data)
            return
        try:
            body = decode(data, sub.type_name)
        except MessageError as exc:
            with self._cond:
                self._handled_by_key[key] = self._handled_by_key.get(key, 0) + 1
                self._reject(key, exc)
            return
        self._enqueue_message(sub, key, t, body)

    def _enqueue_message(self, sub: _Subscription, key: str, t: float, body: dict) -> None:
        with self._cond:
            self._seq += 1
            if not sub.lossless and len(sub.queue) >= sub.capacity:
                sub.queue.popleft()
                self.dropped += 1
            sub.queue.append((self._seq, t, key, body))
            self._arrived_t_by_key[key] = time.monotonic()
            self._arrived_by_key[key] = self._arrived_by_key.get(key, 0) + 1
            self._cond.notify()

    def _reject_cheap(self, key: str, kind: str, exc: MessageError | None, type_name: str = "",
                      data: bytes = b"") -> None:
        """Count a message rejected by a pre-decode check; the error text is only built when
        it is logged (rate-limited), so a burst of garbage costs a counter per message."""
        with self._cond:
            self._handled_by_key[key] = self._handled_by_key.get(key, 0) + 1
            self.rejected += 1
            count = self.rejected
        if not self._log_due(kind):
            return
        if exc is None:
            exc = self._cheap_error(type_name, data)
        self.last_error = f"rejected on {key}: {exc}"
        self.log_limited(logging.WARNING, kind, "rejected message #%d on %s: %s", count, key, exc)

    @staticmethod
    def _cheap_error(type_name: str, data: bytes) -> MessageError:
        if not data or data[0] not in _MAP_MARKERS:
            first = f"first byte 0x{data[0]:02x}" if data else "empty"
            return MessageError(type_name, "", f"truncated or not msgpack ({first}: not a map, not a message)")
        try:
            import msgpack

            up = msgpack.Unpacker(raw=False)
            up.feed(data[:256])
            up.read_map_header()
            up.unpack()
            got = up.unpack()
        except Exception:  # noqa: BLE001 - truncated header
            got = "?"
        return MessageError(type_name, "type", f"got a {got!r} message")

    def _log_due(self, kind: str) -> bool:
        """Whether a log of ``kind`` would be written now (see :meth:`log_limited`)."""
        last, _ = self._log_state.get(kind, (-1e18, 0))
        if time.monotonic() - last >= self.log_every_s:
            return True
        with self._log_lock:
            last, held = self._log_state.get(kind, (-1e18, 0))
            self._log_state[kind] = (last, held + 1)
        return False

    def _pop(self):
        with self._cond:
            best = None
            for sub in self._subs:
                if sub.queue and (best is None or sub.queue[0][0] < best.queue[0][0]):
                    best = sub
            if best is None:
                return None
            return best, best.queue.popleft()

    def _handle(self, sub: _Subscription, item) -> None:
        _, t_recv, key, body = item
        with self._cond:
            self._handled_by_key[key] = self._handled_by_key.get(key, 0) + 1
        if sub.counted:
            self.msgs_in += 1
        try:
            sub.handler(body, key)
        except MessageError as exc:  # well-formed but unusable (e.g. wrong number of views)
            with self._cond:
                self._reject(key, exc)
        except ApplianceError as exc:
            self.record_error(f"message on {key}", exc)
        except Exception as exc:  # noqa: BLE001 - a service never dies from one message
            self.record_error(f"handler failed on {key}", exc)
        if not sub.counted:
            return
        lat = time.perf_counter() - t_recv
        self._lat_sum += lat
        self._lat_n += 1
        self._lat_max = max(self._lat_max, lat)

    def _reject(self, key: str, exc: MessageError) -> None:
        """Count a rejected message (call with ``self._cond`` held) and log it, rate-limited."""
        self.rejected += 1
        self.last_error = f"rejected on {key}: {exc}"
        kind = f"reject {key} {getattr(exc, 'field_path', '')} {_NUMBERS.sub('#', str(getattr(exc, 'reason', exc)))[:24]}"
        self.log_limited(logging.WARNING, kind, "rejected message #%d on %s: %s", self.rejected, key, exc)

    def log_limited(self, level: int, kind: str, msg: str, *args, exc_info=None) -> bool:
        """Log ``msg`` unless one of the same ``kind`` was logged in the last ``log_every_s``
        seconds; the next one that is logged says how many were held back. Returns whether
        it logged."""
        now = time.monotonic()
        with self._log_lock:
            last, held = self._log_state.get(kind, (-1e18, 0))
            if now - last < self.log_every_s:
                self._log_state[kind] = (last, held + 1)
                return False
            self._log_state[kind] = (now, 0)
        if held:
            msg += f" (+{held} more like this in the last {now - last:.0f} s)"
        self.log.log(level, msg, *args, exc_info=exc_info)
        return True

    def _subscribes_to(self, stream_key: str) -> bool:
        import zenoh

        try:
            ke = zenoh.KeyExpr(stream_key)
        except Exception:  # noqa: BLE001 - not a valid key: nothing to wait for
            return False
        return any(
            s.type_name != "end_of_stream" and zenoh.KeyExpr(s.key).intersects(ke) for s in self._subs
        )

    def _on_eos(self, body: dict, key: str) -> None:
        # Zenoh keeps order per key, not across keys: hold the end-of-stream until every
        # announced message of its stream has been handled (or eos_grace_s has passed).
        self._pending_eos.append((time.monotonic(), body))
        self._eos_check()

    def _eos_check(self) -> None:
        now = time.monotonic()
        still = []
        for t_recv, body in self._pending_eos:
            handled = self._handled_by_key.get(body["stream"], 0)
            waiting = self._subscribes_to(body["stream"]) and handled < body["frames"]
            # a slow consumer waits for what is still queued here or still coming in (the grace
            # runs from the stream's last arrival); a lost message costs eos_grace_s
            key = body["stream"]
            queued = self._arrived_by_key.get(key, 0) > handled
            last = max(t_recv, self._arrived_t_by_key.get(key, 0.0))
            if waiting and (queued or now - last < self.eos_grace_s):
                still.append((t_recv, body))
                continue
            if waiting:
                self.log.warning(
                    "end of stream %s from %s: %d of %d messages arrived",
                    body["stream"], body["source"], handled, body["frames"],
                )
            self.on_end_of_stream(body)
            if body["source"] in self.eos_from:
                self._eos[body["source"]] = body
        self._pending_eos = still
        if self.eos_from and not set(self.eos_from) - set(self._eos):
            self.eos_from = []
            self.on_streams_ended()

    def ensure_prepared(self) -> None:
        """Load the :attr:`WARM_UP_KERNELS` and run :meth:`prepare`, once."""
        if not getattr(self, "_prepared", False):
            self._warm_up_kernels()
            self.prepare()
            self._prepared = True

    def _warm_up_kernels(self) -> None:
        """Each :attr:`WARM_UP_KERNELS` module's ``warm_up_kernels()``; one that fails only
        costs its time later, at first use (logged)."""
        import importlib

        for name in self.WARM_UP_KERNELS:
            try:
                importlib.import_module(name).warm_up_kernels()
            except Exception as exc:  # noqa: BLE001 - an optimisation only
                self.log.warning("kernel warm-up of %s skipped: %s", name, exc)

    def heartbeat_body(self) -> dict:
        now = time.monotonic()
        dt = max(1e-6, now - getattr(self, "_hb_last_t", self._started))
        fps = (self.msgs_out - getattr(self, "_hb_last_out", 0)) / dt
        self._hb_last_t, self._hb_last_out = now, self.msgs_out
        n = self._lat_n
        body = {
            "service": self.section,
            "pid": os.getpid(),
            "state": self.state,
            "mode": self.mode,
            "uptime_s": now - self._started,
            "msgs_in": self.msgs_in,
            "msgs_out": self.msgs_out,
            "dropped": self.dropped,
            "rejected": self.rejected,
            "errors": self.errors,
            "latency_ms": 1000.0 * self._lat_sum / n if n else 0.0,
            "latency_ms_max": 1000.0 * self._lat_max,
            "fps": fps,
            "last_error": self.last_error[:300],
        }
        self._lat_sum, self._lat_n, self._lat_max = 0.0, 0, 0.0
        return body

    def _send_heartbeat(self) -> None:
        try:
            self._hb_pub.put(encode("heartbeat", self.heartbeat_body()))
        except Exception as exc:  # noqa: BLE001 - never let the heartbeat kill the service
            self.log.debug("heartbeat failed: %s", exc)

    def _heartbeat_loop(self) -> None:
        while not self._hb_stop.wait(self.heartbeat_s):
            self._send_heartbeat()

    def _install_signals(self) -> None:
        def on_signal(signum, _frame):
            self.log.info("signal %d: stopping", signum)
            self.stop(self.exit_code)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)

    def run(self) -> int:
        """Prepare (if not yet), open the session, set up, serve until stopped; returns the
        exit code."""
        self._install_signals()
        self.ensure_prepared()
        self._profiling = profiling.enabled()
        if self._profiling:
            profiling.profile_this_thread()
        with open_session(self.bus, self.session_mode) as session:
            self.session = session
            self._hb_pub = session.declare_publisher(keys.heartbeat(self.rig, self.section))
            self._send_heartbeat()
            self._hb_stop = threading.Event()
            try:
                self.setup()
                self.subscribe(keys.end_of_stream(self.rig), "end_of_stream", self._on_eos, lossless=True, counted=False)
                self.state = "ready"
                self._send_heartbeat()
                hb = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
                hb.start()
                self.log.debug("ready")
                self._loop()
            finally:
                self.state = "stopping"
                self._hb_stop.set()
                try:
                    self.teardown()
                finally:
                    self._send_heartbeat()
                    if self._profiling:
                        profiling.dump(self.section)
                    ru = resource.getrusage(resource.RUSAGE_SELF)
                    self.log.info("exiting: cpu %.2f s user + %.2f s system, in %d out %d rejected %d errors %d",
                                  ru.ru_utime, ru.ru_stime, self.msgs_in, self.msgs_out, self.rejected, self.errors)
                    for sub in self._subs:
                        try:
                            sub.zenoh_sub.undeclare()
                        except Exception:  # noqa: BLE001
                            pass
        return self.exit_code

    def _loop(self) -> None:
        while not self._stop.is_set():
            # ask for the rig's calibration while it has none (every 2 s), also while inputs
            # keep the queue busy: a spare promoted into a running stream has no idle moment
            try:
                self._request_calibration()
            except Exception as exc:  # noqa: BLE001 - a failed query is retried, never fatal
                self.record_error("calibration query failed", exc)
            item = self._pop()
            if item is not None:
                if self.state == "ready":
                    self.state = "running"
                    self._send_heartbeat()  # at once: the first input handled
                self._handle(*item)
                if self._pending_eos:
                    self._eos_check()
                continue
            try:
                busy = self.tick()
            except Exception as exc:  # noqa: BLE001 - periodic work failing must not kill the service
                self.record_error("tick failed", exc)
                busy = False
            if busy:
                continue
            self._eos_check()
            if self._stop.is_set():
                break
            with self._cond:
                if not any(s.queue for s in self._subs) and not self._stop.is_set():
                    self._cond.wait(self.idle_wait_s)


def _die_with_supervisor(grace_s: float = 3.0) -> None:
    """Under the supervisor (env APPLIANCE_SUPERVISOR_PID): end when it dies, even by kill -9.

    PR_SET_PDEATHSIG asks Linux for SIGTERM when the parent dies; a daemon thread also checks
    the parent pid every 0.2 s and, once it changed, sends SIGTERM to this process and exits
    hard ``grace_s`` later if the clean stop did not finish (a main thread blocked in a call
    that never returns cannot run its signal handler)."""
    pid = os.environ.get("APPLIANCE_SUPERVISOR_PID")
    if not pid:
        return
    parent = int(pid)
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the watchdog below still works
        pass
    if os.getppid() != parent:  # it died before prctl took effect
        os._exit(1)

    def watch():
        while os.getppid() == parent:
            time.sleep(0.2)
        try:
            os.kill(os.getpid(), signal.SIGTERM)
        except OSError:
            pass
        time.sleep(grace_s)
        os._exit(1)

    threading.Thread(target=watch, name="supervisor-watchdog", daemon=True).start()


def _promoted() -> bool:
    """A warm standby waits here, prepared and off the bus, until the supervisor writes a line
    on its stdin (take over: True) or closes it (not needed any more, or the supervisor is
    gone: False)."""
    try:
        return bool(sys.stdin.buffer.readline())
    except (OSError, ValueError):
        return False


def _write_reason(section: str, text: str) -> None:
    folder = os.environ.get(REASON_DIR_ENV)
    if not folder:
        return
    try:
        Path(folder, f"{section}.reason").write_text(text)
    except OSError:
        pass


def main(service_cls: type[Service], argv: list[str] | None = None, default_section: str | None = None) -> int:
    """Command-line entry of a service module: ``--config FILE [--section NAME]``."""
    module = service_cls.__module__
    if module == "__main__":  # run as `python -m services.<name>`
        spec = getattr(sys.modules["__main__"], "__spec__", None)
        module = spec.name if spec is not None else Path(sys.argv[0]).stem
    name = default_section or module.rsplit(".", 1)[-1]
    parser = argparse.ArgumentParser(prog=f"python -m services.{name}", description=(service_cls.__doc__ or "").split("\n")[0])
    parser.add_argument("--config", required=True, help="appliance config (.toml or .json)")
    parser.add_argument("--section", default=name, help=f"service table [services.NAME] (default {name})")
    parser.add_argument("--standby", action="store_true",
                        help="warm standby (the supervisor's spare): prepare, then wait for a line on stdin "
                        "before going on the bus; end quietly (exit 0) at end of stdin")
    args = parser.parse_args(argv)
    _die_with_supervisor()
    cfg_level = "INFO"
    try:
        config = load_config(args.config)
        cfg_level = str(config.get("services", {}).get(args.section, {}).get("log_level", "INFO")).upper()
        logging.basicConfig(
            level=getattr(logging, cfg_level, logging.INFO),
            format=f"%(asctime)s {args.section}[%(process)d] %(levelname)s: %(message)s",
            stream=sys.stderr,
        )
        service = service_cls(config, args.section, args.config)
        service.ensure_prepared()
        if args.standby and not _promoted():
            return 0
        return service.run()
    except BusError as exc:
        fatal = service_cls.session_mode == "router"  # cannot listen: another restart would not help
        print(f"{args.section}: error: {exc}", file=sys.stderr, flush=True)
        _write_reason(args.section, str(exc))
        return EXIT_FATAL if fatal else EXIT_BUS
    except ApplianceError as exc:
        print(f"{args.section}: error: {exc}", file=sys.stderr, flush=True)
        _write_reason(args.section, str(exc))
        return EXIT_FATAL
    except KeyboardInterrupt:
        return 130
