"""Received feedback masks, picked for the frame the association is about to solve.

The association never waits on it in live mode: :meth:`FeedbackInbox.for_frame` returns the
newest masks rendered from a frame at most ``max_age`` frames before the current one, or
None (counted as *late* when only older masks are held, *missing* when none at all). Tracks
the masks do not name (not fitted yet) get the capsule proxy of their skeleton
(:func:`appliance.feedback.masks.render_feedback`) when ``fallback = "capsule"``, or nothing
(their temporal edges are then left as they are where no fitted person covers a candidate,
and shared by the formula elsewhere).

Counters (:attr:`counts`): ``used`` frames solved with rendered masks, ``late``, ``missing``,
``fallback`` frames where at least one track used the capsule proxy.
"""

from __future__ import annotations

import numpy as np

from appliance.feedback.masks import FeedbackMasks, render_feedback
from appliance.feedback.rendered import masks_from_views

FALLBACKS = ("capsule", "none")


class FeedbackInbox:
    """Holds the newest ``feedback_masks`` bodies (decoded, validated) of a rig.

    Args:
        camera_names: the rig's cameras in order (a message for other cameras is refused).
        max_age: use masks rendered from frames ``>= frame - max_age`` (frames).
        fallback: "capsule" or "none" for tracks without a rendered mask.
        keep: how many messages are held (the newest win).
    """

    def __init__(self, camera_names, max_age: int = 2, fallback: str = "capsule", keep: int = 8):
        if fallback not in FALLBACKS:
            raise ValueError(f"feedback fallback must be one of {FALLBACKS}, got {fallback!r}")
        if max_age < 1:
            raise ValueError(f"feedback max_age must be >= 1 frame, got {max_age!r}")
        self.names = list(camera_names)
        self.max_age = int(max_age)
        self.fallback = fallback
        self.keep = int(keep)
        self._held: dict[int, dict] = {}
        self.counts = {"used": 0, "late": 0, "missing": 0, "fallback": 0}

    def add(self, body: dict) -> None:
        """Keep one decoded message; raises ValueError naming what does not fit the rig."""
        names = [v["camera"] for v in body["views"]]
        if names != self.names:
            raise ValueError(f"feedback masks for cameras {names}, the rig has {self.names}")
        self._held[int(body["frame"])] = body
        while len(self._held) > self.keep:
            self._held.pop(min(self._held))

    def has(self, frame: int) -> bool:
        return int(frame) in self._held

    def newest(self, frame: int) -> dict | None:
        """The message rendered from the newest frame before ``frame`` and at most max_age back."""
        ok = [f for f in self._held if frame - self.max_age <= f < frame]
        return self._held[max(ok)] if ok else None

    def for_frame(self, frame: int, track_ids, cameras=None, track_joints=None, track_valid=None
                  ) -> FeedbackMasks | None:
        """Masks for solving ``frame`` with tracks ``track_ids`` (tracker slot order), or None.

        ``cameras`` (full resolution) and ``track_joints`` (T, 25, >=3) / ``track_valid``
        (T, 25) feed the capsule fallback of tracks without a rendered mask.
        """
        T = len(track_ids)
        if T == 0:
            return None
        body = self.newest(frame)
        if body is None:
            older = any(f < frame for f in self._held)
            self.counts["late" if older else "missing"] += 1
            return None
        masks, found = masks_from_views(body["views"], body["scale"], track_ids)
        self.counts["used"] += 1
        if self.fallback == "capsule" and not found.all() and cameras is not None and track_joints is not None:
            lost = np.nonzero(~found)[0]
            joints = np.where(track_valid[lost][..., None], track_joints[lost], np.nan)
            proxy = render_feedback(cameras, joints, masks.scale, float(body["falloff_px"]))
            for v in range(len(masks.tau)):
                if proxy.shapes[v] != masks.shapes[v]:
                    continue  # the renderer's mask size differs (rounding): leave those tracks out
                for j, t in enumerate(lost):
                    masks.tau[v][t] = proxy.tau[v][j]
            self.counts["fallback"] += 1
        return masks
