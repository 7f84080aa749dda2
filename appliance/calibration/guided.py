"""Guided board capture from live cameras: collects ChArUco views frame set by frame set and
shows, per camera, where corners have been seen so far.

Feed it frame sets (:meth:`GuidedCapture.add`: one grey image per camera, all of the same
trigger ``seq``); it detects the board in each (:class:`CharucoFinder`) and keeps the views.
The user starts with the board lying face up on the floor at the capture centre: the frame set
of the first ``floor_seconds`` of sightings in which the most cameras saw the board becomes the
floor frame (the world frame of :func:`appliance.calibration.calibrate.calibrate`). Then they
carry the board through the volume until every camera is :meth:`ready`: at least
``min_views`` views and corners in at least ``min_cover`` of its 8 x 8 image cells.

:meth:`coverage_lines` draws each camera's cells as characters (`` `` none, ``.`` 1-9,
``o`` 10-49, ``#`` 50+ corners) for the terminal.
"""

from __future__ import annotations

import time

import numpy as np

from appliance.calibration.board import BoardSpec
from appliance.calibration.charuco import CharucoFinder, Detection, coverage_grid

CELLS = 8


class GuidedCapture:
    """Collects board views of live cameras (see the module docstring).

    Args:
        board: the board being waved.
        cameras: camera names, in rig order; sizes: camera -> (width, height) once known.
        min_views: views per camera for :meth:`ready`; min_cover: fraction of image cells.
        floor_seconds: the floor frame is chosen among the sightings of this many seconds.
    """

    def __init__(self, board: BoardSpec, cameras: list[str], min_views: int = 40, min_cover: float = 0.5,
                 floor_seconds: float = 3.0, clock=time.monotonic):
        self.board = board
        self.cameras = list(cameras)
        self.min_views = int(min_views)
        self.min_cover = float(min_cover)
        self.floor_seconds = float(floor_seconds)
        self._clock = clock
        self._finder = CharucoFinder(board)
        self.detections: dict[str, list[Detection]] = {c: [] for c in self.cameras}
        self.sizes: dict[str, tuple[int, int]] = {}
        self.frame_sets = 0
        self._first_sighting: float | None = None
        self._floor: tuple[int, int] | None = None  # (cameras that saw it, seq)

    def add(self, seq: int, images: dict[str, np.ndarray]) -> int:
        """Detect the board in one frame set (camera -> grey uint8 image); returns how many
        cameras saw it."""
        seen = 0
        for cam, img in images.items():
            if cam not in self.detections:
                continue
            self.sizes.setdefault(cam, (int(img.shape[1]), int(img.shape[0])))
            d = self._finder.find(img, int(seq))
            if d is not None:
                self.detections[cam].append(d)
                seen += 1
        self.frame_sets += 1
        if seen:
            now = self._clock()
            if self._first_sighting is None:
                self._first_sighting = now
            if now - self._first_sighting <= self.floor_seconds and (self._floor is None or seen > self._floor[0]):
                self._floor = (seen, int(seq))
        return seen

    @property
    def floor_frame(self) -> int | None:
        """The seq of the floor frame set (None before the board was seen)."""
        return None if self._floor is None else self._floor[1]

    def coverage(self, cam: str) -> np.ndarray:
        w, h = self.sizes.get(cam, (1, 1))
        return coverage_grid(self.detections[cam], w, h, CELLS)

    def ready(self) -> bool:
        return all(len(self.detections[c]) >= self.min_views and (self.coverage(c) > 0).mean() >= self.min_cover
                   for c in self.cameras)

    def coverage_lines(self) -> list[str]:
        """One block of text rows: per camera its views and coverage grid, side by side."""
        blocks = []
        for c in self.cameras:
            g = self.coverage(c)
            rows = ["".join(" " if n == 0 else "." if n < 10 else "o" if n < 50 else "#" for n in row) for row in g]
            ok = len(self.detections[c]) >= self.min_views and (g > 0).mean() >= self.min_cover
            head = f"{c}:{len(self.detections[c])}{'*' if ok else ''}"
            blocks.append([head.ljust(CELLS + 2)] + ["|" + r + "|" for r in rows])
        return ["  ".join(b[i] for b in blocks) for i in range(CELLS + 1)]


class CoverageRerunLog:
    """The guided capture's coverage in rerun, per camera (``calibration/<cam>/...``): the
    corners seen so far as 2D points in image pixels and the coverage grid as an image (one
    pixel per cell, brighter = more corners), on the ``frame_set`` timeline; the terminal shows
    the same grid (:meth:`GuidedCapture.coverage_lines`). ``rrd``: a file to write (headless),
    or None to stream to a viewer at ``connect`` (a rerun+http URL)."""

    def __init__(self, rrd: str | None = None, connect: str | None = None, application: str = "appliance-calibrate"):
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream(application)
        if rrd:
            self.rec.save(rrd)
        elif connect:
            self.rec.connect_grpc(connect)
        self._logged: dict[str, int] = {}

    def log(self, guided: "GuidedCapture") -> None:
        rr = self.rr
        self.rec.set_time("frame_set", sequence=int(guided.frame_sets))
        for cam in guided.cameras:
            dets = guided.detections[cam]
            grid = guided.coverage(cam).astype(np.float64)
            img = (255.0 * np.clip(grid / 50.0, 0.0, 1.0)).astype(np.uint8)
            self.rec.log(f"calibration/{cam}/coverage", rr.Image(img))
            new = dets[self._logged.get(cam, 0):]
            if new:
                uv = np.concatenate([d.uv for d in new])
                self.rec.log(f"calibration/{cam}/corners", rr.Points2D(uv, radii=1.5))
            self._logged[cam] = len(dets)
            self.rec.log(f"calibration/{cam}/views", rr.Scalars(float(len(dets))))

    def close(self) -> None:
        """Flush and finish the file (its footer) or the stream."""
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
