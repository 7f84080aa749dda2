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
