"""Connect to a studio (the appliance's Zenoh router) and receive its ``smplx`` stream.

::

    from appliance.client import StudioClient

    with StudioClient("tcp/127.0.0.1:7447", rig="studio") as studio:
        for frame in studio.frames(seconds=10):
            for person in frame.people:
                joints = studio.joints(person)   # (55, 3) metres, world (SMPL-X joint order)
                print(frame.frame, person.id, joints[15], frame.latency_ms)

Frames arrive on Zenoh's thread and wait in a bounded queue (``queue_size``, the oldest is
dropped when the reader falls behind: ``dropped`` counts them). A message that fails to
decode -- malformed, or another schema version than this client reads -- is counted in
``rejected`` with the reason in ``last_error``; the stream goes on.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable, Iterator

from appliance.bus import keys
from appliance.bus.schemas import MessageError
from appliance.bus.session import BusError, BusSettings, open_session
from appliance.client.frames import Frame, Person, decode_frame
from appliance.errors import ApplianceError


class StudioConnectionError(ApplianceError):
    """No studio answered at the endpoint within the timeout."""


class StudioClient:
    """A Zenoh client of one studio's ``mocap/<rig>/smplx`` stream.

    ``endpoint``: the studio router, ``tcp/HOST:PORT`` (loopback unless ``allow_non_loopback``)
    or, with ``zenoh_config`` (a zenoh.Config, e.g. TLS: deploy/README.md), whatever that
    config connects to. ``timeout_s``: connecting fails after that long without a router.
    """

    def __init__(self, endpoint: str = "tcp/127.0.0.1:7447", rig: str = "default", timeout_s: float = 10.0,
                 allow_non_loopback: bool = False, queue_size: int = 64, zenoh_config=None):
        self.settings = BusSettings(rig=rig, endpoint=endpoint, shm=False, allow_non_loopback=allow_non_loopback,
                                    connect_timeout_s=timeout_s)
        if zenoh_config is None:
            self.settings.check()
        self.rig = rig
        self.timeout_s = timeout_s
        self._zcfg = zenoh_config
        self._queue: deque[Frame] = deque(maxlen=max(1, queue_size))
        self._cond = threading.Condition()
        self._callbacks: list[Callable[[Frame], None]] = []
        self._session = None
        self._sub = None
        self._poser = None
        self.received = self.rejected = self.dropped = 0
        self.last_error = ""
        self.last: Frame | None = None

    # -- connection -------------------------------------------------------------------
    def connect(self) -> "StudioClient":
        if self._session is not None:
            return self
        try:
            if self._zcfg is not None:
                import zenoh

                self._session = zenoh.open(self._zcfg)
            else:
                self._session = open_session(self.settings, "client", self.timeout_s)
        except BusError as exc:
            raise StudioConnectionError(f"no studio at {self.settings.endpoint} within {self.timeout_s:g} s ({exc})") from None
        except Exception as exc:  # noqa: BLE001 - zenoh errors for a custom config
            raise StudioConnectionError(f"cannot connect with the given zenoh config: {exc}") from None
        self._sub = self._session.declare_subscriber(keys.smplx(self.rig), self._on_sample)
        return self

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> "StudioClient":
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- receiving --------------------------------------------------------------------
    def on_frame(self, callback: Callable[[Frame], None]) -> None:
        """Also call ``callback(frame)`` for every frame (on Zenoh's thread: keep it short)."""
        self._callbacks.append(callback)

    def _on_sample(self, sample) -> None:
        now = time.time_ns()
        try:
            frame = decode_frame(sample.payload.to_bytes(), now)
        except MessageError as exc:
            with self._cond:
                self.rejected += 1
                self.last_error = str(exc)
            return
        with self._cond:
            self.received += 1
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1
            self._queue.append(frame)
            self.last = frame
            self._cond.notify_all()
        for cb in self._callbacks:
            cb(frame)

    def next_frame(self, timeout_s: float | None = None) -> Frame | None:
        """The oldest queued frame, waiting up to ``timeout_s`` (None: for ever); None on timeout."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left)
            return self._queue.popleft()

    def frames(self, seconds: float | None = None) -> Iterator[Frame]:
        """Frames as they arrive, for ``seconds`` (None: until the caller stops)."""
        self.connect()
        end = None if seconds is None else time.monotonic() + seconds
        while end is None or time.monotonic() < end:
            frame = self.next_frame(None if end is None else max(0.0, end - time.monotonic()))
            if frame is not None:
                yield frame

    # -- posing -----------------------------------------------------------------------
    def poser(self):
        """The body model poser (appliance.fitting.posing.Poser, anny; loaded on first use, ~2 s)."""
        if self._poser is None:
            from appliance.fitting.posing import Poser

            self._poser = Poser()
        return self._poser

    def joints(self, person: Person | dict) -> "np.ndarray":  # noqa: F821
        """(55, 3) SMPL-X-layout joints of a person, metres, world (posed from the parameters)."""
        rec = person.record() if isinstance(person, Person) else person
        return self.poser().joints(rec)
