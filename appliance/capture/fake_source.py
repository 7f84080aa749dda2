"""A synthetic camera for benchmarks and tests: frames on the host clock's trigger grid.

Every ``FakeCameraSource`` (in any process of the host) exposes on the same simulated hardware
trigger: trigger k fires at ``k * period`` ns of the host clock (``time.time_ns``); :meth:`read`
sleeps until the next trigger and returns its frame with ``frame_id = k`` (the trigger count
a trigger box would give) and ``t_device_ns = k * period``. Images are precomputed test
patterns (``mono8``, ``rgb8`` or ``bayer_rggb8``, ``width`` x ``height``) with the trigger
count written into the first 8 bytes of one of four ring buffers (as a driver's stream
buffers: a frame stays valid until three more were read), so producing one costs nothing. A reader that
falls behind skips triggers (its next frame is the current trigger), as a real camera drops
frames when its buffers are full.
"""

from __future__ import annotations

import time

import numpy as np

from appliance.capture.frame import Frame
from appliance.capture.opencv_source import CaptureError

FORMATS = {"mono8": 1, "rgb8": 3, "bayer_rggb8": 1}


class FakeCameraSource:
    def __init__(self, width: int = 640, height: int = 480, fps: float = 30.0, pixel_format: str = "mono8",
                 name: str = "fake"):
        fmt = pixel_format.lower()
        if fmt not in FORMATS:
            raise CaptureError(f"fake camera {name}: pixel_format {pixel_format!r}: expected one of {sorted(FORMATS)}")
        if width < 8 or height < 1 or fps <= 0:
            raise CaptureError(f"fake camera {name}: needs width >= 8, height >= 1, fps > 0")
        self.width, self.height, self.fps, self.encoding = int(width), int(height), float(fps), fmt
        self.period_ns = int(round(1e9 / self.fps))
        self.uri = f"fake://{name}"
        self._images: list[np.ndarray] = []
        self._last = None
        self.frames_read = 0

    @property
    def is_open(self) -> bool:
        return bool(self._images)

    @property
    def is_device(self) -> bool:
        return True

    def open(self) -> None:
        c = FORMATS[self.encoding]
        shape = (self.height, self.width) if c == 1 else (self.height, self.width, c)
        y, x = np.mgrid[0 : self.height, 0 : self.width]
        base = (x + y).astype(np.int64)
        self._images = []
        for i in range(4):
            plane = ((base + 64 * i) % 256).astype(np.uint8)
            self._images.append(np.ascontiguousarray(np.broadcast_to(plane[..., None], shape) if c == 3 else plane))
        self._last = None

    def close(self) -> None:
        self._images = []

    def read(self) -> Frame:
        if not self._images:
            raise CaptureError(f"{self.uri}: not open")
        now = time.time_ns()
        k = now // self.period_ns + 1
        if self._last is not None and k <= self._last:
            k = self._last + 1
        wait = k * self.period_ns - time.time_ns()
        if wait > 0:
            time.sleep(wait / 1e9)
        self._last = k
        img = self._images[k % len(self._images)]     # a ring of buffers, as a camera driver's
        img.reshape(-1)[:8] = np.frombuffer(int(k).to_bytes(8, "little"), np.uint8)
        self.frames_read += 1
        return Frame(img, self.encoding, int(k * self.period_ns), int(k))
