"""Frame-set synchronizer: frames of the rig's cameras -> one set per trigger.

A library (no bus): the caller feeds every camera frame it receives with :meth:`add` and calls
:meth:`poll` now and then (its main loop); both return the frame sets that are final, oldest
first. Used by the sim detector and the inference service.

Grouping (``key``):

- ``"seq"`` (default): frames with the same trigger sequence number form a set (hardware
  trigger: every camera's grabber tags the exposure with the trigger counter, see
  appliance.capture.trigger and appliance.capture.trigger_box);
- ``"timestamp"``: a frame joins the open set whose first timestamp lies within
  ``tolerance_ns`` of its own (free-running cameras, or device timestamps of PTP-synchronized
  GigE cameras); a set's ``seq`` is then a running count.

When a set is final:

- *complete*: it has a frame of every camera -- emitted at once;
- *superseded*: every camera it lacks has already delivered a later trigger, so (cameras deliver
  in order) it can never complete -- resolved at once;
- *expired*: ``deadline_s`` (monotonic seconds since its first frame) passed -- a camera is late
  or dead. ``deadline_s = 0`` never expires a set (replay: lossless, resolved only when
  superseded or by :meth:`flush`).

An incomplete final set is emitted with its missing cameras listed (``incomplete = "partial"``:
the pipeline runs on fewer views) or dropped (``incomplete = "drop"``); ``min_views`` (default
1) drops partial sets with fewer frames. Sets are emitted in trigger order: a set is held back
while an older one is still open (so consumers see increasing ``seq``), and a frame of a trigger
older than the last emitted set arrives *late* and is counted, not emitted -- unless it is more
than ``restart_gap`` triggers older, or was triggered more than 0.5 s after that set (its
``t_ns``): then the trigger numbering itself started over (a trigger box took over from the
host-clock grid, or was restarted), and the synchronizer starts over with it (``restarts``; the
open sets of the old numbering are dropped) instead of taking every frame from then on as late
(appliance.capture.trigger.TriggerOrder).

Counters (:attr:`stats`): ``complete``, ``partial``, ``dropped`` sets, ``late`` and
``duplicate`` frames, ``gaps`` (trigger numbers skipped between consecutive emitted or dropped
sets: a trigger no camera saw, e.g. a missed pulse of the trigger box) and per camera
``missing`` (sets it was absent from) and ``camera_gaps`` (jumps in its own ``seq``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from appliance.capture.trigger import RESTART_GAP, TriggerOrder

INCOMPLETE = ("partial", "drop")
KEYS = ("seq", "timestamp")


@dataclass
class FrameSet:
    """One trigger's frames. ``frames``: camera -> the caller's item (rig order of ``cameras``);
    ``missing``: cameras without a frame; ``t_ns``: the earliest frame timestamp (ns);
    ``first_seen``: monotonic seconds of its first frame; ``reason``: complete / superseded /
    expired / flushed."""

    seq: int
    t_ns: int
    frames: dict[str, Any]
    missing: list[str]
    first_seen: float
    reason: str = "complete"

    @property
    def complete(self) -> bool:
        return not self.missing


@dataclass
class SyncStats:
    complete: int = 0
    partial: int = 0
    dropped: int = 0
    late: int = 0
    duplicate: int = 0
    gaps: int = 0
    restarts: int = 0
    missing: dict[str, int] = field(default_factory=dict)
    camera_gaps: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"complete": self.complete, "partial": self.partial, "dropped": self.dropped, "late": self.late,
                "duplicate": self.duplicate, "gaps": self.gaps, "restarts": self.restarts, "missing": dict(self.missing),
                "camera_gaps": dict(self.camera_gaps)}


@dataclass
class _Open:
    seq: int
    t_ns: int
    first_seen: float
    frames: dict[str, Any] = field(default_factory=dict)


class FrameSetSynchronizer:
    """Group frames of ``cameras`` into sets (see module docstring).

    Args:
        cameras: camera names, rig order (a set's ``frames`` and ``missing`` follow it).
        deadline_s: seconds after its first frame an incomplete set is given up (0: never).
        incomplete: ``"partial"`` (emit with missing views marked) or ``"drop"``.
        min_views: partial sets with fewer frames are dropped.
        key: ``"seq"`` or ``"timestamp"``; tolerance_ns: timestamp grouping window (ns).
        max_open: most sets held open at once; beyond it the oldest is resolved (bounded memory).
        restart_gap: a frame this many triggers older than the last set means the numbering
            started over (see the module docstring).
    """

    def __init__(self, cameras, deadline_s: float = 0.1, incomplete: str = "partial", min_views: int = 1,
                 key: str = "seq", tolerance_ns: int = 5_000_000, max_open: int = 64,
                 restart_gap: int = RESTART_GAP):
        self.cameras = [str(c) for c in cameras]
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must be distinct names, got {self.cameras}")
        if incomplete not in INCOMPLETE:
            raise ValueError(f"incomplete = {incomplete!r}: expected one of {INCOMPLETE}")
        if key not in KEYS:
            raise ValueError(f"key = {key!r}: expected one of {KEYS}")
        if deadline_s < 0 or tolerance_ns <= 0 or max_open < 1:
            raise ValueError("deadline_s >= 0, tolerance_ns > 0 and max_open >= 1 required")
        self.deadline_s = float(deadline_s)
        self.incomplete = incomplete
        self.min_views = max(1, int(min_views))
        self.key = key
        self.tolerance_ns = int(tolerance_ns)
        self.max_open = int(max_open)
        self.restart_gap = max(int(restart_gap), self.max_open)
        self._order = TriggerOrder(self.restart_gap)   # late frame or a new numbering?
        self.stats = SyncStats(missing={c: 0 for c in self.cameras}, camera_gaps={c: 0 for c in self.cameras})
        self._open: dict[int, _Open] = {}
        self._latest: dict[str, int] = {}          # camera -> its latest seq
        self._last_resolved: int | None = None     # seq of the last emitted or dropped set
        self._next_ts_seq = 0

    # -- input -----------------------------------------------------------------------------
    def add(self, camera: str, item: Any, seq: int | None = None, t_ns: int = 0,
            now: float | None = None) -> list[FrameSet]:
        """Add one frame (``item``: anything, e.g. the decoded message) of ``camera`` with its
        trigger ``seq`` (``key = "seq"``) and timestamp ``t_ns``; returns the sets now final.

        Raises ValueError for a camera that is not in the rig.
        """
        if camera not in self.stats.missing:
            raise ValueError(f"frame from unknown camera {camera!r} (rig has {self.cameras})")
        now = time.monotonic() if now is None else now
        t_ns = int(t_ns)
        if self.key == "timestamp":
            seq = self._timestamp_seq(t_ns)
        elif seq is None:
            raise ValueError("key = 'seq' needs the frame's trigger seq")
        seq = int(seq)
        prev = self._latest.get(camera)
        if prev is not None and seq > prev + 1:
            self.stats.camera_gaps[camera] += seq - prev - 1
        if prev is None or seq > prev:
            self._latest[camera] = seq
        if self._last_resolved is not None and self._order.classify(seq, t_ns) == "restart":
            self.stats.restarts += 1          # the trigger numbering started over: so do we
            self._open.clear()
            self._latest = {camera: seq}
            self._last_resolved = None
            self._order.reset()
        if self._last_resolved is not None and seq <= self._last_resolved:
            self.stats.late += 1
            return self._settle(now)
        entry = self._open.get(seq)
        if entry is None:
            entry = self._open[seq] = _Open(seq, t_ns, now)
        if camera in entry.frames:
            self.stats.duplicate += 1
            return self._settle(now)
        entry.frames[camera] = item
        entry.t_ns = min(entry.t_ns, t_ns)
        return self._settle(now)

    def poll(self, now: float | None = None) -> list[FrameSet]:
        """Sets whose deadline passed (call it from the main loop), with any that follow them."""
        return self._settle(time.monotonic() if now is None else now)

    def flush(self) -> list[FrameSet]:
        """Resolve every open set (end of stream)."""
        out = []
        for seq in sorted(self._open):
            out += self._resolve(self._open.pop(seq), "flushed")
        return out

    @property
    def open_sets(self) -> int:
        return len(self._open)

    # -- machinery -------------------------------------------------------------------------
    def _timestamp_seq(self, t_ns: int) -> int:
        best = None
        for entry in self._open.values():
            d = abs(entry.t_ns - t_ns)
            if d <= self.tolerance_ns and (best is None or d < abs(best.t_ns - t_ns)):
                best = entry
        if best is not None:
            return best.seq
        seq = self._next_ts_seq
        self._next_ts_seq += 1
        return seq

    def _final(self, entry: _Open, now: float) -> str | None:
        if len(entry.frames) == len(self.cameras):
            return "complete"
        if all(self._latest.get(c, entry.seq - 1) > entry.seq for c in self.cameras if c not in entry.frames):
            return "superseded"
        if self.deadline_s > 0 and now - entry.first_seen >= self.deadline_s:
            return "expired"
        return None

    def _settle(self, now: float) -> list[FrameSet]:
        out: list[FrameSet] = []
        while self._open:
            seqs = sorted(self._open)
            reason = None
            for s in seqs:
                reason = self._final(self._open[s], now)
                if reason is not None:
                    break
            if reason is None:
                if len(self._open) <= self.max_open:
                    break
                s, reason = seqs[0], "expired"
            # a final set resolves every older one (cameras deliver in order: they are final too)
            for older in seqs:
                if older > s:
                    break
                entry = self._open.pop(older)
                why = reason if older == s else (self._final(entry, now) or "superseded")
                out += self._resolve(entry, why)
        return out

    def _resolve(self, entry: _Open, reason: str) -> list[FrameSet]:
        if self._last_resolved is not None and entry.seq > self._last_resolved + 1:
            self.stats.gaps += entry.seq - self._last_resolved - 1
        self._last_resolved = entry.seq if self._last_resolved is None else max(self._last_resolved, entry.seq)
        self._order.handled(entry.seq, entry.t_ns)
        missing = [c for c in self.cameras if c not in entry.frames]
        for c in missing:
            self.stats.missing[c] += 1
        if not missing:
            self.stats.complete += 1
        elif self.incomplete == "drop" or len(entry.frames) < self.min_views:
            self.stats.dropped += 1
            return []
        else:
            self.stats.partial += 1
        frames = {c: entry.frames[c] for c in self.cameras if c in entry.frames}
        return [FrameSet(entry.seq, entry.t_ns, frames, missing, entry.first_seen, "complete" if not missing else reason)]
