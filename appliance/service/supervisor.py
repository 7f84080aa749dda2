"""Supervisor: starts the configured services as OS processes and keeps them running.

``appliance up --config configs/<name>.toml`` runs :meth:`Supervisor.run_live`: a router
(services/router.py: the config's ``module = "router"`` service, or else an implicit one
named ``router``; none with ``[supervisor] router = false``, for an external router), then every ``[services.<name>]`` in file order, each as
``python -m services.<module> --config FILE --section <name>``.

- Start-up never hangs: the whole config is checked first; an endpoint where a router
  already answers is refused (one appliance per endpoint; ``join = true`` uses that router
  instead), as is one held by another program; the router must accept connections within
  ``start_timeout_s``, else ``up`` stops naming the endpoint and the router's reason.
- Restart policy: a service that exits with a configuration or data error (exit code 78,
  appliance.service.base.EXIT_FATAL) is not restarted: ``up`` stops, naming the service
  and the reason. A crash is restarted after a backoff (``restart_backoff_s`` doubling up
  to ``restart_backoff_max_s``; reset once it has run ``stable_after_s``), and counted; more
  than ``max_restarts`` restarts of one service within ``restart_window_s`` is a crash loop:
  ``up`` gives up and says so (exit code 1).
- Warm standby: a service with ``standby = true`` gets a spare process that has done its
  slow start (imports, model loads; ``Service.prepare``) and waits off the bus; when the
  running process exits with a crash, the spare takes over at once (counted as a restart, the
  crash-loop limit applies) and a new spare starts at once (after a cold start:
  ``standby_after_s`` later), once the running process has heartbeated ``ready`` (heartbeats: the supervisor's session). A spare that
  stops on a configuration error stops ``up`` like the service would.
- Ctrl-C / SIGTERM stops everything within ``stop_timeout_s`` (+ about a second), in every
  state: SIGTERM to the services, the router last, SIGKILL to whatever is left at the deadline.
- A one-line status (fps, latency, drops, rejects, errors, restarts per service and the
  router, from their heartbeats) is shown on stderr every ``status_interval_s``; on a terminal
  it fits the width, worst services first.

:meth:`Supervisor.run_replay` (``appliance replay``, ``appliance up --until-done``,
``appliance demo``) runs the same processes without restarts and returns when every service
with ``sink = true`` has exited 0; any service exiting non-zero stops the run and its exit
code is returned. With ``monitor=True`` it also listens to the heartbeats (as live does) and
to extra ``taps`` (key expression, callback(sample)) for the caller's own figures;
:meth:`Supervisor.service_report` then gives each service's message counts and mean
processing latency over the run. :func:`until_done_config` turns a live config (e.g.
configs/studio.toml) into that lossless, self-ending form.

Children get ``APPLIANCE_SUPERVISOR_PID`` so they die with the supervisor, even when it is
killed with -9 (Linux PR_SET_PDEATHSIG and a parent-pid watchdog, appliance.service.base).

The whole config is checked (appliance.service.config_check) before any process starts.

Settings ([supervisor]):
    router = true                 start a router ([services.router] or an implicit one); false: use
                                  an external router on [bus] endpoint
    join = false                  when a router already answers on the endpoint: false refuses to
                                  start (one appliance per endpoint), true joins it (starts no
                                  router of its own)
    restart_backoff_s = 0.5       first restart delay (s); doubles per failure in a row
                                  [0.0..3600.0]
    restart_backoff_max_s = 10.0  longest restart delay (s) [0.0..3600.0]
    stable_after_s = 10.0         running this long resets the backoff (s) [>= 0.0]
    max_restarts = 5              a service restarted more than this often within restart_window_s
                                  is a crash loop: up gives up (0: never) [>= 0]
    restart_window_s = 60.0       the crash-loop window (s) [>= 1.0]
    start_timeout_s = 8.0         the router must accept connections within this (s) [0.5..600.0]
    standby_after_s = 2.0         a service with standby = true gets its warm spare this long after
                                  a cold start, and once it is ready (s), so the spare's start does
                                  not compete with the service's (after a take-over: at once)
                                  [0.0..600.0]
    stop_timeout_s = 5.0          SIGTERM, then SIGKILL after this (s) [0.1..600.0]
    status = true                 one-line status on stderr
    status_interval_s = 1.0       seconds between status lines [>= 0.05]
    compute_threads = 1           OMP / OpenBLAS / MKL threads of each service process (set in its
                                  environment unless already set there; 0: the libraries' default,
                                  one per core) [>= 0]
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from appliance.bus import keys
from appliance.bus.codec import decode
from appliance.bus.session import BusError, BusSettings, endpoint_listening, open_session
from appliance.errors import ApplianceError, ConfigError
from appliance.service.config import Setting, check_table

#: the ``[supervisor]`` table
SUPERVISOR_SETTINGS = (
    Setting("router", True, "start a router ([services.router] or an implicit one); false: use an "
            "external router on [bus] endpoint"),
    Setting("join", False, "when a router already answers on the endpoint: false refuses to start (one "
            "appliance per endpoint), true joins it (starts no router of its own)"),
    Setting("restart_backoff_s", 0.5, "first restart delay (s); doubles per failure in a row", min=0.0, max=3600.0),
    Setting("restart_backoff_max_s", 10.0, "longest restart delay (s)", min=0.0, max=3600.0),
    Setting("stable_after_s", 10.0, "running this long resets the backoff (s)", min=0.0),
    Setting("max_restarts", 5, "a service restarted more than this often within restart_window_s is a "
            "crash loop: up gives up (0: never)", min=0),
    Setting("restart_window_s", 60.0, "the crash-loop window (s)", min=1.0),
    Setting("start_timeout_s", 8.0, "the router must accept connections within this (s)", min=0.5, max=600.0),
    Setting("standby_after_s", 2.0, "a service with standby = true gets its warm spare this long after a "
            "cold start, and once it is ready (s), so the spare's start does not compete with the service's (after "
            "a take-over: at once)", min=0.0, max=600.0),
    Setting("stop_timeout_s", 5.0, "SIGTERM, then SIGKILL after this (s)", min=0.1, max=600.0),
    Setting("status", True, "one-line status on stderr"),
    Setting("status_interval_s", 1.0, "seconds between status lines", min=0.05),
    Setting("compute_threads", 1, "OMP / OpenBLAS / MKL threads of each service process (set in its "
            "environment unless already set there; 0: the libraries' default, one per core)", min=0),
)
#: the environment variables ``compute_threads`` sets
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
DEFAULTS = {s.name: s.default for s in SUPERVISOR_SETTINGS}


@dataclass
class Managed:
    """One supervised service process."""

    name: str
    module: str
    restart: bool
    sink: bool
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    failures_in_row: int = 0
    next_start: float | None = None
    exit_code: int | None = None
    heartbeat: dict = field(default_factory=dict)
    #: processing latency summed over the run (ms x messages) and the messages it covers
    latency_ms_sum: float = 0.0
    latency_msgs: int = 0
    #: monotonic times of the recent restarts (crash-loop window)
    restart_times: deque = field(default_factory=deque)
    #: why it will not be restarted (configuration/data error, crash loop); "" while fine
    given_up: str = ""
    #: keep a warm spare (``standby = true``, live only)
    standby: bool = False
    #: the warm spare (prepared, off the bus, waiting for a line on its stdin)
    spare: subprocess.Popen | None = None
    #: when to start the next spare (monotonic); None: not scheduled
    spare_at: float | None = None
    #: restarts done by promoting the spare, and spares that exited before use
    takeovers: int = 0
    spare_failures: int = 0


class SupervisorStop(ApplianceError):
    """The live run cannot go on (a fatal service error, a crash loop); names the service."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


class Supervisor:
    def __init__(self, config: dict, config_path: str | Path, replay: bool = False, python: str = sys.executable):
        from appliance.service.config_check import check_config

        self.config = config
        self.config_path = str(config_path)
        self.replay = replay
        self.python = python
        try:
            check_config(config, str(config_path), services_too=False)  # the rest before any process starts
        except ConfigError:
            check_config(config, str(config_path))  # something is wrong: report every problem at once
        sup = check_table(config.get("supervisor", {}), SUPERVISOR_SETTINGS, "supervisor")
        self.settings = sup
        self.bus = BusSettings.from_dict(config.get("bus"))
        services = config.get("services", {})
        if not services:
            raise ConfigError(f"{config_path}: no [services.*] tables")
        self.services: list[Managed] = []
        has_router = any(sec.get("module", name) == "router" for name, sec in services.items())
        if sup["router"] and not has_router:
            if "router" in services:
                raise ConfigError(f"{config_path}: [services.router] must have module = \"router\"")
            # an implicit router (services/router.py with default settings)
            self.services.append(Managed("router", "router", not replay, False))
        for name, sec in services.items():
            keys.check_name(name, "service name")
            module = sec.get("module", name)
            if not (Path(__file__).resolve().parents[2] / "services" / f"{module}.py").exists():
                raise ConfigError(f"{config_path}: [services.{name}] module {module!r}: no services/{module}.py")
            if module == "router" and not sup["router"]:
                continue  # an external router
            restart = bool(sec.get("restart", not replay))
            self.services.append(Managed(name, module, restart and not replay, bool(sec.get("sink", False)),
                                         standby=bool(sec.get("standby", False)) and restart and not replay))
        # the router first
        self.services.sort(key=lambda m: m.module != "router")
        self._stop = threading.Event()
        self._status_len = 0
        self._reason_dir = tempfile.mkdtemp(prefix="appliance-sup-")
        self.stop_reason = ""

    # -- processes ---------------------------------------------------------------------
    def _spawn(self, m: Managed, spare: bool = False) -> None:
        """Start ``m``'s process, or (``spare``) its warm standby: ``--standby``, stdin a pipe
        (a line promotes it, closing it ends it)."""
        env = self.child_env()
        env["APPLIANCE_RUN_DIR"] = self._reason_dir  # per-run state (appliance.service.state_file)
        cmd = [self.python, "-m", f"services.{m.module}", "--config", self.config_path, "--section", m.name]
        if spare:
            m.spare = subprocess.Popen(cmd + ["--standby"], env=env, stdin=subprocess.PIPE, start_new_session=True)
            m.spare_at = None
            return
        Path(self._reason_dir, f"{m.name}.reason").unlink(missing_ok=True)
        m.proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, start_new_session=True)
        m.started_at = time.monotonic()
        m.next_start = None
        m.exit_code = None
        if m.standby and m.spare is None:
            m.spare_at = m.started_at + self.settings["standby_after_s"]

    def _promote(self, m: Managed) -> bool:
        """Hand ``m`` over to its warm spare (one line on its stdin); False if it has none alive."""
        spare, m.spare = m.spare, None
        if spare is None or spare.poll() is not None:
            return False
        try:
            spare.stdin.write(b"go\n")
            spare.stdin.close()
        except (BrokenPipeError, OSError, ValueError):
            return False
        m.proc = spare
        m.started_at = time.monotonic()
        m.next_start = None
        m.exit_code = None
        m.takeovers += 1
        # a take-over costs the new process no start-up, so the next spare starts at once
        # (once it heartbeats ready): the window without a spare is only the spare's own start
        m.spare_at = m.started_at
        return True

    def _poll_spare(self, m: Managed, now: float) -> None:
        """Start a due spare; notice one that exited (a fatal error ends the run as for the
        service itself; another exit starts a new spare after the restart backoff)."""
        from appliance.service.base import EXIT_FATAL

        if m.spare is not None:
            code = m.spare.poll()
            if code is None:
                return
            m.spare = None
            if code == EXIT_FATAL:
                m.given_up = (f"{m.name} (warm standby) stopped on a configuration or data error: "
                              f"{self.reason(m) or 'see its log above'}")
                return
            m.spare_failures += 1
            delay = min(self.settings["restart_backoff_max_s"],
                        self.settings["restart_backoff_s"] * 2 ** min(m.spare_failures - 1, 16))
            m.spare_at = now + max(delay, self.settings["standby_after_s"])
            self._print(f"supervisor: {m.name}'s warm standby exited with code {code}; a new one in "
                        f"{m.spare_at - now:.1f} s")
            return
        if m.spare_at is None or now < m.spare_at or m.proc is None or self._stop.is_set():
            return
        hb = m.heartbeat
        if hb.get("pid") == m.proc.pid and hb.get("state") in ("ready", "running"):
            self._spawn(m, spare=True)  # only once the running one is up: the two do not share the start

    def reason(self, m: Managed) -> str:
        """What a service said when it stopped on an error ("" if it said nothing)."""
        try:
            return Path(self._reason_dir, f"{m.name}.reason").read_text().strip()
        except OSError:
            return ""

    def start_all(self) -> None:
        for m in self.services:
            if m.proc is None:
                self._spawn(m)

    def pid(self, name: str) -> int | None:
        m = self._get(name)
        return m.proc.pid if m.proc is not None and m.proc.poll() is None else None

    def _get(self, name: str) -> Managed:
        for m in self.services:
            if m.name == name:
                return m
        raise KeyError(name)

    def poll(self) -> list[Managed]:
        """Reap exited services, schedule/perform restarts; returns those that exited now.

        A service exiting with EXIT_FATAL (or a crash loop) gets ``given_up`` set and is not
        restarted; :meth:`run_live` then stops."""
        from appliance.service.base import EXIT_FATAL

        now = time.monotonic()
        exited = []
        for m in self.services:
            if m.proc is not None:
                code = m.proc.poll()
                if code is None:
                    if m.failures_in_row and now - m.started_at > self.settings["stable_after_s"]:
                        m.failures_in_row = 0
                    continue
                m.exit_code = code
                m.proc = None
                exited.append(m)
                if self._stop.is_set() or not m.restart:
                    continue
                if code == EXIT_FATAL:
                    m.given_up = f"{m.name} stopped on a configuration or data error: {self.reason(m) or 'see its log above'}"
                    continue
                window, limit = self.settings["restart_window_s"], self.settings["max_restarts"]
                while m.restart_times and now - m.restart_times[0] > window:
                    m.restart_times.popleft()
                if limit and len(m.restart_times) >= limit:
                    m.given_up = (f"{m.name} crashed {len(m.restart_times) + 1} times within {window:.0f} s "
                                  f"(last exit code {code}); giving up (max_restarts = {limit})")
                    continue
                m.failures_in_row += 1
                m.restart_times.append(now)
                if self._promote(m):  # the warm spare takes over at once
                    m.restarts += 1
                    self._print(f"supervisor: {m.name} exited with code {code}; its warm standby took over")
                    continue
                delay = min(
                    self.settings["restart_backoff_max_s"],
                    self.settings["restart_backoff_s"] * 2 ** (m.failures_in_row - 1),
                )
                m.next_start = now + delay
                self._print(f"supervisor: {m.name} exited with code {code}; restart in {delay:.1f} s")
            elif m.next_start is not None and now >= m.next_start and not self._stop.is_set():
                m.restarts += 1
                self._spawn(m)
        for m in self.services:
            if m.standby and not m.given_up:
                self._poll_spare(m, now)
        return exited

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time (user + system, seconds) used so far by each running service (Linux /proc)."""
        out = {}
        tick = os.sysconf("SC_CLK_TCK")
        for m in self.services:
            if m.proc is None:
                continue
            try:
                fields = Path(f"/proc/{m.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
                out[m.name] = (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                pass
        return out

    def child_env(self) -> dict[str, str]:
        """The environment of a service process: this one's, the supervisor's pid, the reason
        folder, and ``compute_threads`` for the numeric libraries where not set already."""
        from appliance.service.base import REASON_DIR_ENV

        env = dict(os.environ, APPLIANCE_SUPERVISOR_PID=str(os.getpid()), **{REASON_DIR_ENV: self._reason_dir})
        threads = int(self.settings["compute_threads"])
        if threads > 0:
            for var in THREAD_ENV:
                env.setdefault(var, str(threads))
        return env

    def stop_all(self) -> None:
        """Stop every service within ``stop_timeout_s``: SIGTERM to the services, then (live)
        to the router once they are gone or a second before the deadline; SIGKILL at the deadline."""
        if os.environ.get("APPLIANCE_CPU_REPORT"):
            self._print("supervisor: CPU s per running service: " + ", ".join(f"{k} {v:.2f}" for k, v in self.cpu_seconds().items()))
        self._stop.set()
        timeout = self.settings["stop_timeout_s"]
        deadline = time.monotonic() + timeout
        spares = [m.spare for m in self.services if m.spare is not None]
        for m in self.services:
            m.spare = None
            m.spare_at = None
        for p in spares:  # off the bus, nothing to save: SIGTERM ends them at once
            try:
                p.stdin.close()
            except (OSError, ValueError):
                pass
            try:
                p.send_signal(signal.SIGTERM)
            except (ProcessLookupError, OSError):
                pass
        procs = [m for m in self.services if m.proc is not None]
        routers = [m for m in procs if m.module == "router"]
        others = [m for m in procs if m.module != "router"]

        def term(ms):
            for m in ms:
                try:
                    m.proc.send_signal(signal.SIGTERM)
                except (ProcessLookupError, OSError):
                    pass

        term(others)
        if self.replay:
            term(routers)
        else:
            # let the others close their sessions first, but leave the router time to stop too
            router_at = deadline - min(1.0, timeout / 2)
            while time.monotonic() < router_at and any(m.proc.poll() is None for m in others):
                time.sleep(0.02)
            term(routers)
        for m in others + routers:
            try:
                m.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for m in others + routers:
            if m.proc.poll() is None:
                m.proc.kill()
        for m in others + routers:
            try:
                m.proc.wait(2.0)
            except subprocess.TimeoutExpired:
                pass
            m.exit_code = m.proc.returncode
            m.proc = None
        for p in spares:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                try:
                    p.wait(2.0)
                except subprocess.TimeoutExpired:
                    pass
        if routers:  # this appliance owned the endpoint: its grabbers' frame rings go with it
            from appliance.bus.frame_ring import remove_rings

            remove_rings(self.bus.endpoint)

    # -- heartbeats / status --------------------------------------------------------------
    def _on_heartbeat(self, sample) -> None:
        try:
            hb = decode(sample.payload.to_bytes(), "heartbeat")
        except Exception:  # noqa: BLE001 - a bad heartbeat is not the supervisor's problem
            return
        for m in self.services:
            if m.name == hb["service"]:
                handled = hb["msgs_in"] - m.heartbeat.get("msgs_in", 0) if hb["pid"] == m.heartbeat.get("pid") \
                    else hb["msgs_in"]
                if handled > 0:
                    m.latency_ms_sum += hb["latency_ms"] * handled
                    m.latency_msgs += handled
                m.heartbeat = dict(hb, received=time.monotonic())

    def service_report(self) -> dict[str, dict]:
        """Per service (router excluded), from the heartbeats seen: msgs_in, msgs_out, dropped,
        rejected, errors, restarts and latency_ms_mean (processing: received -> handled, ms,
        averaged over every message of the run). Empty figures for a service never heard."""
        out = {}
        for m in self.services:
            if m.module == "router":
                continue
            hb = m.heartbeat
            out[m.name] = {
                "msgs_in": hb.get("msgs_in", 0), "msgs_out": hb.get("msgs_out", 0),
                "dropped": hb.get("dropped", 0), "rejected": hb.get("rejected", 0),
                "errors": hb.get("errors", 0), "restarts": m.restarts,
                "latency_ms_mean": m.latency_ms_sum / m.latency_msgs if m.latency_msgs else 0.0,
            }
        return out

    def _status_parts(self) -> list[tuple[int, str]]:
        """(badness, "name: state") per service and the router."""
        parts = []
        now = time.monotonic()
        for i, m in enumerate(self.services):
            hb = m.heartbeat
            bad = 0
            if m.given_up:
                state, bad = "GAVE UP", 5
            elif m.proc is None:
                state, bad = "DOWN", 4
            elif not hb or hb.get("pid") != m.proc.pid:
                state, bad = "start", 3
            elif now - hb.get("received", now) > 3 * max(1.0, self.settings["status_interval_s"]):
                state, bad = "silent", 3
            elif m.module == "router":
                state = "up"
            else:
                state = f"{hb['fps']:.1f}fps {hb['latency_ms']:.1f}ms"
                if hb["dropped"]:
                    state += f" drop{hb['dropped']}"
                if hb["rejected"]:
                    state += f" rej{hb['rejected']}"
                    bad = max(bad, 1)
                if hb["errors"]:
                    state += f" err{hb['errors']}"
                    bad = max(bad, 2)
            if m.restarts:
                state += f" restarts{m.restarts}"
                bad = max(bad, 1)
            parts.append((bad, i, f"{m.name}: {state}"))
        return [(bad, text) for bad, _, text in sorted(parts, key=lambda p: (-p[0], p[1]))]

    def status_line(self, width: int | None = None) -> str:
        """Every service and the router, worst first; with ``width`` cut to fit it, whole
        entries only, ending with how many (healthy) ones were left out."""
        parts = [text for _, text in self._status_parts()]
        line = " | ".join(parts)
        if width is None or len(line) <= width:
            return line
        shown: list[str] = []
        for i, text in enumerate(parts):
            rest = len(parts) - i - 1
            more = f" | +{rest} more" if rest else ""
            candidate = " | ".join(shown + [text])
            if len(candidate + more) > width:
                left = len(parts) - len(shown)
                out = " | ".join(shown + [f"+{left} more"]) if shown else f"+{left} more"
                return out[:width]
            shown.append(text)
        return " | ".join(shown)[:width]

    def _print(self, text: str) -> None:
        if self._status_len and sys.stderr.isatty():
            sys.stderr.write("\r" + " " * self._status_len + "\r")
            self._status_len = 0
        print(text, file=sys.stderr, flush=True)

    def _show_status(self) -> None:
        if sys.stderr.isatty():
            width = max(20, shutil.get_terminal_size((160, 24)).columns - 1)
            line = self.status_line(width)
            sys.stderr.write("\r" + line.ljust(self._status_len))
            sys.stderr.flush()
            self._status_len = len(line)
        else:
            print(self.status_line(), file=sys.stderr, flush=True)

    # -- start-up ---------------------------------------------------------------------------
    def check_services(self) -> None:
        """Each service table against its class's declared settings (imports the service
        modules, so it runs after the quick checks and the endpoint check)."""
        from appliance.service.config_check import check_services

        check_services(self.config, self.config_path)

    def _check_endpoint(self) -> None:
        """One appliance per endpoint: refuse (BusError) when something already listens on
        the endpoint we are to start a router on, unless ``join`` (then start no router)."""
        if not any(m.module == "router" for m in self.services):
            return
        if not endpoint_listening(self.bus):
            return
        try:
            with open_session(self.bus, "client", connect_timeout_s=2.0):
                router = True
        except BusError:
            router = False
        if router and self.settings["join"]:
            self._print(f"supervisor: joining the router already running on {self.bus.endpoint} (join = true)")
            self.services = [m for m in self.services if m.module != "router"]
            return
        if router:
            raise BusError(f"{self.bus.endpoint}: a router already runs there (another appliance?); "
                           "stop it, pick another [bus] endpoint, or set [supervisor] join = true to join it")
        raise BusError(f"{self.bus.endpoint}: the port is held by another program (not a Zenoh router); "
                       "pick another [bus] endpoint")

    def _wait_router(self) -> None:
        """Wait until the endpoint accepts connections (our router, or an external one)."""
        timeout = self.settings["start_timeout_s"]
        deadline = time.monotonic() + timeout
        router = next((m for m in self.services if m.module == "router"), None)
        while not self._stop.is_set():
            if endpoint_listening(self.bus, 0.2):
                return
            if router is not None and router.proc is not None and router.proc.poll() is not None:
                code = router.proc.returncode
                why = self.reason(router) or f"exit code {code}"
                raise BusError(f"the router could not listen on {self.bus.endpoint}: {why}")
            if time.monotonic() > deadline:
                what = "the router did not" if router is not None else \
                    "no external router (router = false) did"
                raise BusError(f"{what} accept connections on {self.bus.endpoint} within {timeout:.0f} s")
            self._stop.wait(0.05)

    # -- run modes -------------------------------------------------------------------------
    def run_live(self) -> int:
        """Run until SIGINT/SIGTERM (returns 0), a service's fatal error (78) or a crash loop
        (1). Raises BusError (before starting any service) when the endpoint is taken."""
        from appliance.service.base import EXIT_FATAL

        prev = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        def on_signal(signum, _frame):
            self._stop.set()

        for s in prev:
            signal.signal(s, on_signal)
        code = 0
        try:
            self._check_endpoint()   # quick: a second appliance is refused at once
            self.check_services()
            routers = [m for m in self.services if m.module == "router"]
            for m in routers:
                self._spawn(m)
            self._wait_router()
            if self._stop.is_set():
                return 0
            self.start_all()
            with open_session(self.bus, "client") as session:
                sub = session.declare_subscriber(keys.heartbeats(self.bus.rig), self._on_heartbeat)
                next_status = time.monotonic() + self.settings["status_interval_s"]
                while not self._stop.is_set():
                    self.poll()
                    gave_up = [m for m in self.services if m.given_up]
                    if gave_up:
                        m = gave_up[0]
                        self.stop_reason = m.given_up
                        code = EXIT_FATAL if m.exit_code == EXIT_FATAL else 1
                        break
                    if self.settings["status"] and time.monotonic() >= next_status:
                        self._show_status()
                        next_status = max(next_status + self.settings["status_interval_s"], time.monotonic())
                    self._stop.wait(0.05)
                if self.settings["status"]:
                    self._show_status()  # the final state (restart counts included) before stopping
                sub.undeclare()
        finally:
            self.stop_all()
            for s, h in prev.items():
                signal.signal(s, h)
            if self._status_len:
                print(file=sys.stderr)
                self._status_len = 0
            if self.stop_reason:
                self._print(f"supervisor: {self.stop_reason}; stopped")
            shutil.rmtree(self._reason_dir, ignore_errors=True)
        return code

    def run_replay(self, timeout_s: float = 600.0, monitor: bool = False, taps=()) -> int:
        """Run until all sinks exited 0 (returns 0), a service failed (its code) or timeout (124).

        ``monitor``: also open a bus session for the heartbeats (:meth:`service_report`) and
        ``taps``, a sequence of ``(key_expr, callback(sample))`` subscribed for the run."""
        sinks = [m for m in self.services if m.sink]
        if not sinks:
            raise ConfigError(f"{self.config_path}: replay needs at least one service with sink = true")
        self.check_services()
        try:
            self.start_all()
        except BaseException:
            self.stop_all()
            raise
        session = None
        if monitor:
            try:
                session = open_session(self.bus, "client")
                session.declare_subscriber(keys.heartbeats(self.bus.rig), self._on_heartbeat)
                for key_expr, callback in taps:
                    session.declare_subscriber(key_expr, callback)
            except BaseException:
                if session is not None:
                    session.close()
                self.stop_all()
                raise
        try:
            return self._replay_loop(sinks, timeout_s)
        finally:
            if session is not None:
                # the services' last heartbeats (sent as they exit) are in by now
                session.close()
            shutil.rmtree(self._reason_dir, ignore_errors=True)

    def _replay_loop(self, sinks: list[Managed], timeout_s: float) -> int:
        deadline = time.monotonic() + timeout_s
        code = 0
        try:
            while True:
                for m in self.poll():
                    if m.exit_code != 0:
                        why = self.reason(m)
                        self._print(f"supervisor: {m.name} failed (exit code {m.exit_code})"
                                    f"{': ' + why if why else ''}; stopping")
                        code = m.exit_code if m.exit_code and m.exit_code > 0 else 1
                        return code
                    if not m.sink:
                        self._print(f"supervisor: {m.name} exited before the end of the stream; stopping")
                        return 1
                if all(m.proc is None and m.exit_code == 0 for m in sinks):
                    return 0
                if time.monotonic() > deadline:
                    self._print(f"supervisor: replay timed out after {timeout_s:.0f} s")
                    return 124
                time.sleep(0.02)
        except KeyboardInterrupt:
            return 130
        finally:
            self.stop_all()


#: modules that play a recorded stream and end it (end_of_stream) in replay mode
SOURCE_MODULES = ("sim_grabber", "replay_source")
#: modules whose end_of_stream ends the detections of a stream (what a rerun logger waits for)
DETECTOR_MODULES = ("sim_detector", "replay_source", "inference")


def until_done_config(cfg: dict, config_path: str | Path = "config") -> dict:
    """A copy of a live config made lossless and self-ending (``appliance up --until-done``).

    ``mode = "replay"`` (lossless queues, no restarts); every source (sim_grabber,
    replay_source) waits for the other services' ready heartbeats and ends with end_of_stream;
    each recorder ends after the association's (and the bootstrap's) end_of_stream, each rerun_logger after the
    detector's, the association's and the bootstrap's, and both are sinks, so the run ends once the stream has
    been played and written. Settings already in the config are kept.
    """
    import copy

    out = copy.deepcopy(cfg)
    out["mode"] = "replay"
    services = out.get("services", {})
    module = {name: sec.get("module", name) for name, sec in services.items()}
    sources = [n for n, m in module.items() if m in SOURCE_MODULES]
    if not sources:
        raise ConfigError(f"{config_path}: --until-done needs a source that ends "
                          f"({' or '.join(SOURCE_MODULES)}); none in [services.*]")
    others = [n for n, m in module.items() if m != "router" and n not in sources]
    assoc = [n for n, m in module.items() if m == "association"]
    boot = [n for n, m in module.items() if m in ("bootstrap", "fitting")]
    detectors = [n for n, m in module.items() if m in DETECTOR_MODULES]
    for name in sources:
        services[name].setdefault("wait_for", others)
    for name, m in module.items():
        if m in ("recorder", "stream_recorder"):
            services[name].setdefault("eos_from", assoc + boot)
            services[name].setdefault("sink", True)
        elif m == "rerun_logger":
            services[name].setdefault("eos_from", detectors + assoc + boot)
            services[name].setdefault("sink", True)
    if not any(sec.get("sink") for sec in services.values()):
        raise ConfigError(f"{config_path}: --until-done needs a recorder or rerun_logger (or a service "
                          f"with sink = true) to tell when the stream has been written")
    return out
