"""How frames travel: raw over Zenoh shared memory on one host, JPEG over TCP to another.

On one host, a grabber's raw frames (``transport = "raw"``, the default) of at least
appliance.service.base.SHM_MIN_BYTES go through a Zenoh shared-memory buffer when ``[bus] shm =
true``: the consumer maps the buffer instead of receiving the bytes through the router's TCP
socket (about 2 ms instead of 11 ms for 12 MB here). A consumer on another host (its router
bridged to this one's over TCP) gets the same messages as bytes; ``transport = "jpeg"`` makes
them a tenth of the size: the ``camera_frame`` then has ``encoding = "jpeg"`` and ``image`` the
JPEG file bytes, decoded by appliance.capture.frame.to_rgb.
"""

from __future__ import annotations

import numpy as np

from appliance.capture.frame import BAYER_TO_RGB, to_rgb


def jpeg_encode(image: np.ndarray, encoding: str, quality: int = 90) -> np.ndarray:
    """JPEG bytes (uint8 (N,)) of an image in a camera_frame encoding; Bayer mosaics are
    demosaiced first (a JPEG of a mosaic would smear its colours), mono stays grey."""
    import cv2

    if encoding == "mono8":
        src = image
    elif encoding in BAYER_TO_RGB or encoding == "rgb8":
        src = np.ascontiguousarray(to_rgb(image, encoding)[..., ::-1])
    elif encoding == "bgr8":
        src = image
    else:
        raise ValueError(f"cannot JPEG-encode an image of encoding {encoding!r}")
    ok, buf = cv2.imencode(".jpg", src, [cv2.IMWRITE_JPEG_QUALITY, int(min(100, max(1, quality)))])
    if not ok:
        raise ValueError(f"JPEG encoding failed for a {image.shape} {encoding} image")
    return buf.reshape(-1)
