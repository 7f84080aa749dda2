"""Square, possibly rotated, image crops for the top-down networks (pixels).

A :class:`Crop` is a square of side ``size`` px centred on ``center`` (OpenCV pixels of the
full image), rotated by ``angle`` radians (counter-clockwise in the image as seen on screen;
the crop's "up" is the image's up rotated by ``angle``). :func:`extract` resamples crops to
the network's ``S x S`` input (bilinear, zero outside the image) and scales pixel values to
the network's input range; :meth:`Crop.to_image` maps points of the ``S x S`` input back to
the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Crop:
    """center (2,) px, size px (side), angle radians; ``mirror``: the crop is flipped left-right
    (after the rotation; for test-time flips of user models); ``tag`` is free for the caller."""

    center: np.ndarray
    size: float
    angle: float = 0.0
    tag: object = None
    mirror: bool = False

    def _rotation(self, S: int) -> tuple[float, float, float, float, float, float]:
        """(a, b, c, d, tx, ty): the affine map image px -> crop px is ``[[a, b], [c, d]] p + t``
        (plain floats: this runs ~100 times a frame set)."""
        s = S / max(float(self.size), 1e-6)
        co, si = math.cos(self.angle) * s, math.sin(self.angle) * s
        # rotate image points about the centre by +angle (y down: this turns the crop's up to the image's up)
        a, b, c, d = co, -si, si, co
        if self.mirror:
            a, b = -a, -b
        cx, cy = float(self.center[0]), float(self.center[1])
        return a, b, c, d, S / 2.0 - (a * cx + b * cy), S / 2.0 - (c * cx + d * cy)

    def matrix(self, S: int) -> np.ndarray:
        """(2, 3) affine map image px -> crop input px (``S x S``)."""
        a, b, c, d, tx, ty = self._rotation(S)
        return np.array([[a, b, tx], [c, d, ty]])

    def inverse(self, S: int) -> np.ndarray:
        """(2, 3) affine map crop input px (``S x S``) -> image px: :meth:`matrix` inverted."""
        a, b, c, d, tx, ty = self._rotation(S)
        det = a * d - b * c
        ia, ib, ic, id_ = d / det, -b / det, -c / det, a / det
        return np.array([[ia, ib, -(ia * tx + ib * ty)], [ic, id_, -(ic * tx + id_ * ty)]])

    def to_image(self, pts: np.ndarray, S: int) -> np.ndarray:
        """(N, 2) crop input px -> image px."""
        M = self.inverse(S)
        return np.asarray(pts, float)[:, :2] @ M[:, :2].T + M[:, 2]

    @property
    def box(self) -> np.ndarray:
        """Axis-aligned (x0, y0, x1, y1) px of the (unrotated) square."""
        h = self.size / 2.0
        return np.array([self.center[0] - h, self.center[1] - h, self.center[0] + h, self.center[1] + h])


def extract(image: np.ndarray, crops: list[Crop], S: int, value_range=(0.0, 1.0)) -> np.ndarray:
    """(N, 3, S, S) float32 network inputs of ``crops`` of an RGB uint8 image."""
    return extract_many([(image, c) for c in crops], S, value_range)


def extract_many(requests: list, S: int, value_range=(0.0, 1.0)) -> np.ndarray:
    """(N, 3, S, S) float32 network inputs of ``(image, crop)`` pairs (RGB uint8 images):
    each crop warped into one uint8 batch, then scaled to ``value_range`` in one pass."""
    lo, hi = value_range
    patches = np.empty((len(requests), S, S, 3), np.uint8)
    for k, (image, c) in enumerate(requests):
        cv2.warpAffine(image, c.matrix(S), (S, S), dst=patches[k], flags=cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    out = np.empty((len(requests), 3, S, S), np.float32)
    np.multiply(patches.transpose(0, 3, 1, 2), np.float32((hi - lo) / 255.0), out=out, casting="unsafe")
    if lo:
        out += np.float32(lo)
    return out


def angle_up(direction: np.ndarray) -> float:
    """Crop angle that turns image vector ``direction`` (px) to point straight up in the crop."""
    # up is (0, -1) px; R(angle) turns the vector's angle atan2(dy, dx) into -pi/2
    return float(-np.pi / 2 - np.arctan2(float(direction[1]), float(direction[0])))


def rgb_of(image: np.ndarray, encoding: str) -> np.ndarray:
    """An (H, W, 3) RGB uint8 view of a camera_frame image of ``encoding``."""
    if encoding == "rgb8":
        return image
    if encoding == "bgr8":
        return image[..., ::-1]
    if encoding == "mono8":
        return np.repeat(image[..., None], 3, axis=2)
    if encoding == "bayer_rggb8":
        return cv2.cvtColor(image, cv2.COLOR_BayerBG2RGB)
    raise ValueError(f"unsupported encoding {encoding!r}")
