"""Trigger sequence numbers for hardware-synchronized cameras (one grabber process each).

All cameras of the rig expose on the same trigger pulse, ``fps`` times a second. A grabber only
sees when each frame arrives on the host (``t_host_ns``, host clock), some ``latency_ns`` after
the exposure (transfer, decoding). To give the same exposure the same ``seq`` in every grabber
without talking to the others, each grabber maps host time to the trigger grid of period
``1/fps`` on the host clock: ``t_trigger = t_host - latency``; the trigger's phase on the grid
(its offset from the multiples of the period) is fixed from the first frames (the circular
mean of their phases), and ``seq = round((t_trigger - phase) / period)``. Grabbers whose
latency differences and arrival jitter stay under half a period agree on ``seq``.
"""

from __future__ import annotations

import numpy as np


class TriggerClock:
    """Host arrival time -> (trigger seq, trigger time) for one camera.

    Args:
        fps: trigger rate (Hz); latency_ns: exposure-to-host delay to subtract (ns).
        warmup: frames whose phases fix the grid phase (the first ones get a provisional phase).
    """

    def __init__(self, fps: float, latency_ns: int = 0, warmup: int = 8):
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.period_ns = int(round(1e9 / fps))
        self.latency_ns = int(latency_ns)
        self.warmup = max(1, int(warmup))
        self._phases: list[float] = []
        self.phase_ns: int | None = None

    def _phase(self) -> int:
        ang = 2 * np.pi * np.asarray(self._phases) / self.period_ns
        mean = np.arctan2(np.sin(ang).mean(), np.cos(ang).mean())
        return int(round((mean % (2 * np.pi)) / (2 * np.pi) * self.period_ns)) % self.period_ns

    def stamp(self, t_host_ns: int) -> tuple[int, int]:
        """(seq, t_trigger_ns) of a frame that arrived at ``t_host_ns``."""
        t = int(t_host_ns) - self.latency_ns
        if self.phase_ns is None:
            self._phases.append(t % self.period_ns)
            phase = self._phase()
            if len(self._phases) >= self.warmup:
                self.phase_ns = phase
        else:
            phase = self.phase_ns
        seq = int(np.floor((t - phase) / self.period_ns + 0.5))
        return seq, seq * self.period_ns + phase


#: a frame this many trigger numbers older than the newest one handled means the numbering
#: started over (see :class:`TriggerOrder`), not a late frame
RESTART_GAP = 300


class TriggerOrder:
    """Where a frame's trigger number lies against the newest one a consumer has handled.

    Downstream of the grabbers every stream is numbered by trigger (``seq``, the messages'
    ``frame``). A consumer that runs frames in order drops one that is not newer than the last
    it handled -- a late frame. But the numbering itself can start over while the appliance
    runs: a trigger box that is power-cycled counts from 0 again, a camera's frame counter
    resets, a trigger box takes over from the host-clock grid. Taken as late, every frame after
    that would be dropped until the new numbers passed the old ones (hours, for a box that ran
    for hours). :meth:`classify` tells them apart:

    - ``"new"``: ``seq`` is newer than the newest handled (or nothing was handled yet);
    - ``"late"``: not newer, and not a restart: an old frame arriving late (or another camera's
      frame of a trigger already handled);
    - ``"restart"``: not newer, but either more than ``gap`` numbers older, or triggered more
      than ``margin_ns`` *after* the newest handled frame (trigger times ``t_ns``, ns, host
      clock; 0 = unknown: then only the gap rule). A lower number with a later time can only be
      a new numbering; the margin (default 0.5 s) keeps the jitter between cameras' times of one
      trigger from looking like one, and a box that restarts within it loses at most that long.

    :meth:`handled` records a frame the consumer handled; :meth:`reset` forgets (on a
    restart, before handling the frame). ``restarts`` counts the restarts classified.
    """

    def __init__(self, gap: int = RESTART_GAP, margin_ns: int = 500_000_000):
        self.gap = int(gap)
        self.margin_ns = int(margin_ns)
        self.last_seq: int | None = None
        self.last_t_ns = 0
        self.restarts = 0

    def classify(self, seq: int, t_ns: int = 0) -> str:
        if self.last_seq is None or seq > self.last_seq:
            return "new"
        if seq < self.last_seq - self.gap or (t_ns > 0 and self.last_t_ns > 0
                                               and t_ns > self.last_t_ns + self.margin_ns):
            self.restarts += 1
            return "restart"
        return "late"

    def handled(self, seq: int, t_ns: int = 0) -> None:
        if self.last_seq is None or seq >= self.last_seq:
            self.last_seq, self.last_t_ns = int(seq), max(int(t_ns), 0)

    def reset(self) -> None:
        self.last_seq, self.last_t_ns = None, 0
