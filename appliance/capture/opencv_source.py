"""Cameras and video files read through OpenCV (V4L2 devices on Linux).

``OpenCVSource("/dev/video2")`` (or ``"2"``) opens a V4L2 camera with ``cv2.CAP_V4L2``;
any other string is a video file (or a URL OpenCV understands), read with the default
backend. Frames come out as RGB ``(H, W, 3)`` uint8 (OpenCV delivers BGR). A camera that
cannot be opened, or stops delivering, raises :class:`CaptureError` naming it; a file
returns None at its end.
"""

from __future__ import annotations

import re

import numpy as np

from appliance.errors import ApplianceError


class CaptureError(ApplianceError):
    """A camera or video could not be opened or read (the message names it)."""


_DEVICE = re.compile(r"^(/dev/video)?(\d+)$")


class OpenCVSource:
    """One camera or video file.

    Args:
        uri: ``/dev/videoN`` or ``N`` (V4L2 device), else a file path / URL.
        width, height, fps: requested capture mode of a device (0: its default); ignored for
            files. ``fourcc``: requested pixel format of a device, e.g. ``"MJPG"`` ("": default).
    """

    def __init__(self, uri: str, width: int = 0, height: int = 0, fps: float = 0.0, fourcc: str = ""):
        self.uri = str(uri)
        m = _DEVICE.match(self.uri)
        self.device_index = int(m.group(2)) if m else None
        self.width, self.height, self.fps, self.fourcc = int(width), int(height), float(fps), str(fourcc)
        self._cap = None
        self.frames_read = 0

    @property
    def is_device(self) -> bool:
        return self.device_index is not None

    def open(self) -> None:
        import cv2

        self.close()
        if self.is_device:
            cap = cv2.VideoCapture(self.device_index, cv2.CAP_V4L2)
            if self.fourcc:
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc[:4].ljust(4)))
            if self.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            if self.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            if self.fps:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
        else:
            cap = cv2.VideoCapture(self.uri)
        if not cap.isOpened():
            cap.release()
            what = "V4L2 device" if self.is_device else "video"
            raise CaptureError(f"{self.uri}: cannot open the {what} (missing, busy or unsupported)")
        self._cap = cap
        self.frames_read = 0

    @property
    def is_open(self) -> bool:
        return self._cap is not None

    def file_fps(self) -> float:
        """The frame rate a video file declares (0 if unknown or a device)."""
        import cv2

        if self._cap is None or self.is_device:
            return 0.0
        v = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        return v if np.isfinite(v) and v > 0 else 0.0

    def read(self) -> np.ndarray | None:
        """The next frame, RGB (H, W, 3) uint8; None at the end of a file.

        Raises CaptureError when the source is not open or a device stops delivering.
        """
        if self._cap is None:
            raise CaptureError(f"{self.uri}: not open")
        ok, frame = self._cap.read()
        if not ok or frame is None:
            if self.is_device:
                raise CaptureError(f"{self.uri}: the camera delivered no frame (unplugged or stalled?)")
            return None
        self.frames_read += 1
        if frame.ndim == 2:
            frame = np.repeat(frame[..., None], 3, axis=2)
        return np.ascontiguousarray(frame[..., ::-1])

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
