"""A client of a running appliance: subscribes to its output streams and keeps figures.

What a remote client (an avatar driver, a monitoring screen) sees: the tracked skeletons,
the bootstrapping's hand and face associations, the SMPL-X parameters, and every service's
heartbeat, over one Zenoh client session to the appliance's router (``[bus] endpoint``).
Messages are decoded and validated like the services do; a bad one is counted as rejected.

Per stream: messages, rate (messages per second since the first one; ``fps_window``: over
the last ``WINDOW_S`` seconds), mean latency (host clock now minus the message's
``timestamp_ns``, milliseconds; meaningful on the capture PC itself), items per message
(people, hands or faces) and the skeletons' session ``epoch`` (a change means the track ids
started again). Per service (from the heartbeats): state, fps, errors, rejected, dropped and
restarts (times its process id changed while listening).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

from appliance.bus import keys
from appliance.bus.codec import decode
from appliance.bus.session import BusSettings, open_session

#: stream name -> (key function, message type, item list of the body)
STREAMS = {
    "skeletons": (keys.skeletons, "skeletons", "people"),
    "hands": (keys.hand_associations, "hand_associations", "hands"),
    "faces": (keys.face_associations, "face_associations", "faces"),
    "smplx": (keys.smplx, "smplx", "people"),
}


#: seconds of the windowed rate
WINDOW_S = 5.0


@dataclass
class StreamFigures:
    messages: int = 0
    items: int = 0
    latency_ms_sum: float = 0.0
    t_first: float | None = None
    t_last: float | None = None
    last_frame: int | None = None
    epoch: int | None = None
    epochs: int = 0
    recent: deque = field(default_factory=deque)

    def add(self, body: dict, item_key: str) -> None:
        now = time.time_ns()
        t = time.monotonic()
        self.recent.append(t)
        while self.recent and t - self.recent[0] > WINDOW_S:
            self.recent.popleft()
        if "epoch" in body and body["epoch"] != self.epoch:
            self.epoch = body["epoch"]
            self.epochs += 1
        self.t_first = self.t_first if self.t_first is not None else t
        self.t_last = t
        self.messages += 1
        self.items += len(body.get(item_key, []))
        self.latency_ms_sum += (now - int(body.get("timestamp_ns", now))) / 1e6
        self.last_frame = body.get("frame")

    def summary(self) -> dict:
        n = self.messages
        span = (self.t_last - self.t_first) if n > 1 else 0.0
        t = time.monotonic()
        recent = [x for x in self.recent if t - x <= WINDOW_S]
        window = min(WINDOW_S, t - self.t_first) if self.t_first is not None else 0.0
        return {"messages": n, "fps": (n - 1) / span if span > 0 else 0.0,
                "fps_window": len(recent) / window if window > 0.5 else 0.0,
                "epoch": self.epoch, "epochs": self.epochs,
                "latency_ms_mean": self.latency_ms_sum / n if n else 0.0,
                "items_per_message": self.items / n if n else 0.0, "last_frame": self.last_frame}


@dataclass
class Listener:
    """Subscribe to the appliance's output streams (use as a context manager)."""

    settings: BusSettings
    streams: tuple[str, ...] = tuple(STREAMS)
    on_message: object = None  # optional callable(stream name, body), called on Zenoh's thread
    figures: dict[str, StreamFigures] = field(default_factory=dict)
    rejected: int = 0
    services: dict[str, dict] = field(default_factory=dict)
    #: seconds to wait for the appliance's router before giving up (BusError)
    connect_timeout_s: float = 5.0

    def __post_init__(self):
        self._lock = threading.Lock()
        self._subs = []
        self._session = None
        self.figures = {name: StreamFigures() for name in self.streams}

    def __enter__(self) -> "Listener":
        self._session = open_session(self.settings, "client", self.connect_timeout_s).__enter__()
        rig = self.settings.rig
        for name in self.streams:
            key_fn, type_name, item = STREAMS[name]
            self._subs.append(self._session.declare_subscriber(
                key_fn(rig), lambda s, _n=name, _t=type_name, _i=item: self._on(s, _n, _t, _i)))
        self._subs.append(self._session.declare_subscriber(keys.heartbeats(rig), self._on_heartbeat))
        return self

    def __exit__(self, *exc) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        self._session.__exit__(*exc)

    def _on(self, sample, name: str, type_name: str, item: str) -> None:
        try:
            body = decode(sample.payload.to_bytes(), type_name)
        except Exception:  # noqa: BLE001 - a bad message is counted, never fatal
            with self._lock:
                self.rejected += 1
            return
        with self._lock:
            self.figures[name].add(body, item)
        if self.on_message is not None:
            self.on_message(name, body)

    def _on_heartbeat(self, sample) -> None:
        try:
            hb = decode(sample.payload.to_bytes(), "heartbeat")
        except Exception:  # noqa: BLE001
            with self._lock:
                self.rejected += 1
            return
        with self._lock:
            old = self.services.get(hb["service"])
            restarts = old["restarts"] if old else 0
            if old and old["pid"] != hb["pid"]:
                restarts += 1
            self.services[hb["service"]] = dict(hb, restarts=restarts)

    def summary(self) -> dict:
        with self._lock:
            return {
                "streams": {n: f.summary() for n, f in self.figures.items()},
                "rejected": self.rejected,
                "services": {n: {"state": hb["state"], "fps": hb["fps"], "errors": hb["errors"],
                                 "rejected": hb["rejected"], "dropped": hb["dropped"], "restarts": hb["restarts"],
                                 **{k: hb[k] for k in ("capture", "frame_sets") if isinstance(hb.get(k), dict)}}
                             for n, hb in sorted(self.services.items())},
            }
