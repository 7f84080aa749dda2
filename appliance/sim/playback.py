"""Which frame of a simulated dataset a live trigger plays (sim grabbers, sim detector, soak).

A live sim grabber's trigger ``seq`` runs on without end; the dataset has ``frames`` frames.
``loop = "wrap"`` plays ``seq mod frames``: at each wrap every person jumps back to where the
scene starts, and the association takes them for new people (new tracks, a new shape fit each:
not what a studio with people in it sees). ``loop = "bounce"`` plays the scene forwards, then
backwards, then forwards again (period ``2 * frames - 2``): people move on without a jump and
keep their tracks, as in a real session.
"""

from __future__ import annotations

LOOPS = ("wrap", "bounce")


def scene_frame(seq: int, frames: int, loop: str = "wrap") -> int:
    """Dataset frame (0 .. frames-1) played by trigger ``seq`` (>= 0)."""
    if frames <= 1:
        return 0
    if loop == "wrap":
        return int(seq) % frames
    if loop == "bounce":
        k = int(seq) % (2 * frames - 2)
        return k if k < frames else 2 * frames - 2 - k
    raise ValueError(f"loop = {loop!r}: expected one of {LOOPS}")
