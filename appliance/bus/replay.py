"""Republish a stream recording (appliance.bus.recording) on the bus as if it were live.

What a subscriber sees (a client, the VMC bridge, a stream recorder writing for the exporter)
is what the studio published: the same messages on the same keys (``mocap/<rig>/smplx`` ...),
the same parameters, in file order, spaced by their recorded capture times
(``timestamp_ns``) divided by ``speed``. By default (``retime=True``) the times are moved to
now, so that nothing looks old:

- ``timestamp_ns`` (capture, host clock, ns) = the replay's start on the host clock minus the
  first record's recorded capture-to-recorder delay, plus the record's recorded capture time
  after the first one's (divided by ``speed``): a client measures about the latency the
  recording had;
- ``publish_ns`` (smplx) = the host clock when the message is put;
- with ``loop``, pass ``k`` adds ``k`` times the recording's length to the capture times
  (last minus first, plus one median frame interval) and ``k`` times its frame span
  (last minus first frame, plus one) to ``frame``, so frames and times keep increasing.

Several files (a writer's segments, in any order) replay as one recording, in the order they
were written; ``since_ns`` / ``until_ns`` (capture times, ns) replay only that window.
``retime=False`` republishes the recorded bodies untouched (recorded ``timestamp_ns``,
``publish_ns`` and ``frame``), still at the recorded spacing. ``rig``: publish under another
rig's keys (and ``rig`` field) than the recorded one.

A file that cannot be read, holds a malformed record, or holds no complete record of the types
replayed raises DataFormatError naming the file; a partial last record (a file still growing,
or cut by a crash) ends a pass quietly (:attr:`RecordingReplay.partial_bytes` says so). A
file that grows while it is replayed is read to where it had got when the reader reached it.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from appliance.bus.recording import STREAMS, ReadStatus, read_recordings
from appliance.errors import ConfigError, DataFormatError

#: message types that can be replayed: the recordable streams that carry a capture time
REPLAYABLE = {t: fn for fn, t in STREAMS.values() if t != "calibration"}
#: recorded capture-to-recorder delays outside [0, this] (ns) are taken as 0 (clock jumps)
MAX_LAG_NS = 10_000_000_000


@dataclass
class ReplayItem:
    """One message to publish: ``at_s`` seconds after the replay started (speed applied),
    on ``key``, of message type ``type``, ``body`` already retimed."""

    at_s: float
    key: str
    type: str
    body: dict


def _rig_of(key: str, path: Path, n: int) -> str:
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "mocap":
        raise DataFormatError(f"{path}: record {n}: key {key!r} is not an appliance key (mocap/<rig>/...)")
    return parts[1]


class RecordingReplay:
    """The retimed messages of a recording (see the module docstring); :meth:`items` yields them."""

    def __init__(self, path, types=("smplx",), speed: float = 1.0, loop: bool = False,
                 retime: bool = True, rig: str | None = None, since_ns: int | None = None,
                 until_ns: int | None = None):
        #: the files (one, or a writer's segments: read in the order they were written)
        self.paths = [Path(path)] if isinstance(path, (str, Path)) else [Path(p) for p in path]
        self.path = self.paths[0] if len(self.paths) == 1 else Path(", ".join(map(str, self.paths)))
        self.since_ns, self.until_ns = since_ns, until_ns
        self.types = set(types)
        bad = sorted(self.types - REPLAYABLE.keys())
        if bad or not self.types:
            raise ConfigError(f"replay types {bad or '[]'}: expected some of {sorted(REPLAYABLE)}")
        if not (speed > 0 and speed < 1e6):
            raise ConfigError(f"replay speed {speed!r}: expected a number > 0")
        if rig is not None:
            from appliance.bus.keys import check_name

            check_name(rig, "rig")
        self.speed, self.loop, self.retime, self.rig = float(speed), bool(loop), bool(retime), rig
        for p in self.paths:
            if not p.is_file():
                raise DataFormatError(f"{p}: no such recording file" if not p.exists() else f"{p}: not a file")
        self.partial_bytes = 0
        self.passes = 0

    def first(self) -> ReplayItem:
        """The first message (reads the file's start: raises DataFormatError for a bad file)."""
        items = self.items()
        try:
            return next(items)
        finally:
            items.close()

    def items(self, start_wall_ns: int | None = None) -> Iterator[ReplayItem]:
        """The messages, pass after pass with ``loop``; ``start_wall_ns``: the replay's start
        on the host clock (default: now), the origin of the retimed capture times."""
        start_wall_ns = time.time_ns() if start_wall_ns is None else int(start_wall_ns)
        t0 = lag = None
        f0 = f_last = t_last = None
        deltas: list[int] = []
        k = 0
        span_ns = span_frames = 0
        while True:
            status = ReadStatus()
            n_pass = 0
            records = read_recordings(self.paths, self.types, self.since_ns, self.until_ns, status)
            for n, rec in enumerate(records):
                body = dict(rec.body)
                ts, frame = int(body["timestamp_ns"]), int(body["frame"])
                if t0 is None:
                    t0, f0 = ts, frame
                    lag = rec.t_ns - ts if 0 <= rec.t_ns - ts <= MAX_LAG_NS else 0
                if k == 0:
                    if t_last is not None and ts > t_last:
                        deltas.append(ts - t_last)
                    t_last = ts if t_last is None else max(t_last, ts)
                    f_last = frame if f_last is None else max(f_last, frame)
                rel_ns = ts - t0 + k * span_ns
                at_s = max(0.0, rel_ns / self.speed / 1e9)
                rig = self.rig or _rig_of(rec.key, self.path, n)
                if self.retime:
                    body["timestamp_ns"] = start_wall_ns - lag + int(rel_ns / self.speed)
                    body["frame"] = frame + k * span_frames
                if "rig" in body and self.rig:
                    body["rig"] = self.rig
                n_pass += 1
                yield ReplayItem(at_s, REPLAYABLE[rec.type](rig), rec.type, body)
            self.partial_bytes = status.partial_bytes
            if n_pass == 0:
                what = "/".join(sorted(self.types))
                if k:
                    raise DataFormatError(f"{self.path}: no {what} record on pass {k + 1} (the file was replaced?)")
                tail = f"; {status.partial_bytes} bytes of an incomplete record" if status.partial_bytes else ""
                if self.since_ns is not None or self.until_ns is not None:
                    raise DataFormatError(f"{self.path}: no complete {what} record in the time window")
                raise DataFormatError(f"{self.path}: no complete {what} record in this recording "
                                      f"({status.records} records of other types{tail})")
            self.passes = k + 1
            if not self.loop:
                return
            if k == 0:
                period = int(statistics.median(deltas)) if deltas else 33_333_333
                span_ns = t_last - t0 + period
                span_frames = f_last - f0 + 1
            k += 1


def publish_replay(session, replay: RecordingReplay, *, wait_s: float = 0.0, stop: Callable[[], bool] = lambda: False,
                   on_put: Callable[[ReplayItem], None] | None = None) -> dict:
    """Publish ``replay`` on an open Zenoh ``session`` at its timing; returns figures
    ``{"messages", "passes" (complete passes), "seconds", "late_ms_max", "partial_bytes", "waited_s"}``.

    ``wait_s``: wait up to that long (seconds) for a subscriber of the first key before
    starting (0: start at once, as a live studio does). ``stop()``: checked between
    messages; True ends the replay. ``late_ms_max``: how far behind its time the most
    delayed message went out (ms; a loaded host)."""
    from appliance.bus.codec import encode

    pubs: dict[str, object] = {}
    first = replay.first()
    pubs[first.key] = session.declare_publisher(first.key)
    t_wait = time.monotonic()
    while wait_s > 0 and time.monotonic() - t_wait < wait_s and not stop():
        try:
            if pubs[first.key].matching_status.matching:
                break
        except Exception:  # noqa: BLE001 - no matching status in this zenoh: do not wait
            break
        time.sleep(0.02)
    waited = time.monotonic() - t_wait
    start_mono, start_wall = time.monotonic(), time.time_ns()
    items = replay.items(start_wall)  # from the top: the times start now, after the wait
    n, late_max = 0, 0.0
    try:
        for item in items:
            if stop():
                break
            delay = start_mono + item.at_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                late_max = max(late_max, -delay * 1e3)
            if replay.retime and "publish_ns" in item.body:
                item.body["publish_ns"] = time.time_ns()
            pub = pubs.get(item.key)
            if pub is None:
                pub = pubs[item.key] = session.declare_publisher(item.key)
            pub.put(encode(item.type, item.body))
            n += 1
            if on_put is not None:
                on_put(item)
    finally:
        for pub in pubs.values():
            pub.undeclare()
    return {"messages": n, "passes": replay.passes, "seconds": round(time.monotonic() - start_mono, 3),
            "late_ms_max": round(late_max, 1), "partial_bytes": replay.partial_bytes, "waited_s": round(waited, 2)}
