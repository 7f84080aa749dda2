"""One grabbed frame as every camera source returns it, and pixel encodings.

``Frame.image`` is uint8: ``(H, W)`` for ``mono8`` and the Bayer mosaics, ``(H, W, 3)`` for
``rgb8``. ``t_device_ns`` is the camera's own timestamp of the exposure (ns, the camera's clock:
GigE Vision timestamp counter, or PTP time when the cameras run PTP; 0 when the source has
none); ``frame_id`` the camera's frame counter (-1 when none). :func:`to_rgb` turns any
``camera_frame`` encoding (including ``jpeg``, appliance.capture.transport) into RGB.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: camera_frame encodings of raw images -> OpenCV demosaicing code (None: not a mosaic)
BAYER_TO_RGB = {"bayer_rggb8": "COLOR_BayerRGGB2RGB", "bayer_bggr8": "COLOR_BayerBGGR2RGB",
                "bayer_gbrg8": "COLOR_BayerGBRG2RGB", "bayer_grbg8": "COLOR_BayerGRBG2RGB"}
ENCODINGS = ("rgb8", "bgr8", "mono8", *BAYER_TO_RGB, "jpeg")


@dataclass
class Frame:
    image: np.ndarray
    encoding: str
    t_device_ns: int = 0
    frame_id: int = -1


def to_rgb(image: np.ndarray, encoding: str) -> np.ndarray:
    """RGB ``(H, W, 3)`` uint8 of an image in a ``camera_frame`` encoding (ValueError if unknown)."""
    import cv2

    if encoding == "rgb8":
        return image
    if encoding == "bgr8":
        return np.ascontiguousarray(image[..., ::-1])
    if encoding == "mono8":
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if encoding in BAYER_TO_RGB:
        return cv2.cvtColor(image, getattr(cv2, BAYER_TO_RGB[encoding]))   # pattern of the top-left 2x2
    if encoding == "jpeg":
        out = cv2.imdecode(np.asarray(image, np.uint8).reshape(-1), cv2.IMREAD_COLOR)
        if out is None:
            raise ValueError("jpeg: the bytes do not decode to an image")
        return np.ascontiguousarray(out[..., ::-1])
    raise ValueError(f"unknown image encoding {encoding!r} (known: {ENCODINGS})")
