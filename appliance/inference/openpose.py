"""Bottom-up BODY_25 decoding for user models (OpenPose-style: heatmaps + part affinity fields).

A user body model with ``body_kind = "openpose"`` takes the whole frame, letterboxed to its
fixed input (``(1, 3, H, W)``, values scaled to ``input_range``), and returns one output
``(1, C, h, w)`` at a stride of the input: 25 joint heatmaps in BODY25 order (an optional
26th background channel is ignored), then 2 x 26 PAF channels. ``paf_layout = "appliance"``
(default): PAF k of :data:`appliance.skeletons.body25.PAF_PAIRS` is channels
``25 + extra + 2k`` (x) and ``+1`` (y), with ``extra`` = 1 when a background channel is
there (C = 78) and 0 when not (C = 77). ``paf_layout = "openpose"``: the channel order of
OpenPose's own BODY_25 network (:data:`OPENPOSE_BODY25_PAF_CHANNELS`, output "net_output").

Decoding, as OpenPose does but on the output maps (not upsampled): joint candidates are 3x3
local maxima above ``peak_threshold`` refined to sub-pixel by the weighted mean of their 3x3
window, score = heatmap value; a limb (a, b) between candidates i, j is scored by the line
integral of its PAF: ``samples`` points on the segment, the mean of ``max(0, PAF . u)``
(u = unit vector a -> b), kept when at least ``min_fraction`` of the samples exceed
``paf_threshold`` (else 0). These are exactly the candidates and the PAF matrices of a
``body_detections`` view (pixels of the full frame).
"""

from __future__ import annotations

import cv2
import numpy as np

from appliance.inference.crops import Crop, extract
from appliance.skeletons import body25

#: OpenPose BODY_25 (pair -> (x channel, y channel) counted from the first PAF channel), from
#: its POSE_BODY_25_PAIRS / POSE_BODY_25_MAP_IDX tables; used with paf_layout = "openpose",
#: where the PAFs come *before* the heatmaps in "net_output" channel order.
OPENPOSE_BODY25_PAF_CHANNELS = {
    (1, 8): (0, 1), (1, 2): (14, 15), (1, 5): (22, 23), (2, 3): (16, 17), (3, 4): (18, 19), (5, 6): (24, 25),
    (6, 7): (26, 27), (8, 9): (6, 7), (9, 10): (2, 3), (10, 11): (4, 5), (8, 12): (8, 9), (12, 13): (10, 11),
    (13, 14): (12, 13), (1, 0): (30, 31), (0, 15): (32, 33), (15, 17): (36, 37), (0, 16): (34, 35),
    (16, 18): (38, 39), (2, 17): (20, 21), (5, 18): (28, 29), (14, 19): (40, 41), (19, 20): (42, 43),
    (14, 21): (44, 45), (11, 22): (46, 47), (22, 23): (48, 49), (11, 24): (50, 51),
}


def find_peaks(hm: np.ndarray, threshold: float) -> np.ndarray:
    """(N, 3) x, y (sub-pixel px of the map), value of the 3x3 local maxima of one map (a
    plateau of equal maxima, e.g. a peak between two pixels, counts once)."""
    dil = cv2.dilate(hm, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero((hm >= dil) & (hm > threshold))
    out = []
    H, W = hm.shape
    kept: list[tuple[int, int]] = []
    for k in np.argsort(-hm[ys, xs], kind="stable"):
        y, x = int(ys[k]), int(xs[k])
        if any(abs(y - ky) <= 1 and abs(x - kx) <= 1 for ky, kx in kept):
            continue
        kept.append((y, x))
        y0, y1, x0, x1 = max(y - 1, 0), min(y + 2, H), max(x - 1, 0), min(x + 2, W)
        w = np.clip(hm[y0:y1, x0:x1], 0, None)
        gy, gx = np.mgrid[y0:y1, x0:x1]
        s = w.sum()
        out.append((float((gx * w).sum() / s), float((gy * w).sum() / s), float(hm[y, x])))
    return np.array(out, np.float64).reshape(-1, 3)


def paf_scores(pa: np.ndarray, pb: np.ndarray, fx: np.ndarray, fy: np.ndarray, samples: int = 10,
               paf_threshold: float = 0.05, min_fraction: float = 0.8) -> np.ndarray:
    """(Na, Nb) line-integral scores of candidates pa (Na, 2) -> pb (Nb, 2) px of the maps."""
    out = np.zeros((len(pa), len(pb)))
    H, W = fx.shape
    t = np.linspace(0.0, 1.0, samples)
    for i, a in enumerate(pa):
        for j, b in enumerate(pb):
            d = b - a
            n = float(np.hypot(*d))
            if n < 1e-6:
                continue
            u = d / n
            pts = a[None, :] + t[:, None] * d[None, :]
            xi = np.clip(np.round(pts[:, 0]).astype(int), 0, W - 1)
            yi = np.clip(np.round(pts[:, 1]).astype(int), 0, H - 1)
            dots = fx[yi, xi] * u[0] + fy[yi, xi] * u[1]
            if (dots > paf_threshold).mean() >= min_fraction:
                out[i, j] = float(np.clip(dots, 0, None).mean())
    return out


class OpenPoseDecoder:
    """Runs a bottom-up BODY_25 model on a whole frame and decodes it (see the module docstring)."""

    def __init__(self, input_range=(-0.5, 0.5), paf_layout: str = "appliance", peak_threshold: float = 0.1,
                 samples: int = 10, paf_threshold: float = 0.05, min_fraction: float = 0.8):
        if paf_layout not in ("appliance", "openpose"):
            raise ValueError(f"paf_layout {paf_layout!r}: expected 'appliance' or 'openpose'")
        self.input_range, self.layout = input_range, paf_layout
        self.peak_threshold, self.samples = peak_threshold, samples
        self.paf_threshold, self.min_fraction = paf_threshold, min_fraction

    def _channels(self, C: int):
        """(heatmap channels (25,), PAF (x, y) channels per PAF_PAIRS entry)."""
        if self.layout == "openpose":
            heat = [52 + j for j in range(25)]
            pafs = [OPENPOSE_BODY25_PAF_CHANNELS[p] for p in body25.PAF_PAIRS]
        else:
            if C not in (77, 78):
                raise ValueError(f"openpose-style output with {C} channels: expected 77 or 78 (25 heatmaps, "
                                 "optional background, 52 PAF channels)")
            extra = C - 77
            heat = list(range(25))
            pafs = [(25 + extra + 2 * k, 26 + extra + 2 * k) for k in range(len(body25.PAF_PAIRS))]
        return heat, pafs

    def decode(self, maps: np.ndarray, crop: Crop, input_hw: tuple[int, int]):
        """(joints, pafs) of one view from the model's (C, h, w) output for an input made from ``crop``.

        Peaks and line integrals are taken on the output maps; peak positions then go to input
        pixels (pixel centres: ``x_in = (x + 0.5) W / w - 0.5``) and through the crop to the frame."""
        H, W = input_hw
        h, w = maps.shape[1:]
        heat, paf_ch = self._channels(len(maps))
        cand = [find_peaks(maps[c].astype(np.float32), self.peak_threshold) for c in heat]
        scale = np.array([W / w, H / h])
        joints = []
        for c in cand:
            if not len(c):
                joints.append(np.zeros((0, 3)))
                continue
            xy_in = (c[:, :2] + 0.5) * scale - 0.5
            joints.append(np.concatenate([crop.to_image(xy_in, W), c[:, 2:3]], axis=1))
        pafs = []
        for (a, b), (cx, cy) in zip(body25.PAF_PAIRS, paf_ch):
            if len(cand[a]) and len(cand[b]):
                pafs.append(paf_scores(cand[a][:, :2], cand[b][:, :2], maps[cx], maps[cy], self.samples,
                                       self.paf_threshold, self.min_fraction))
            else:
                pafs.append(np.zeros((len(cand[a]), len(cand[b]))))
        return joints, pafs

    def run(self, model, image: np.ndarray):
        """Letterbox ``image`` (RGB uint8) into the model's square input, run, decode."""
        _, H, W = model.input_chw
        if H != W:
            raise ValueError(f"{model.name}: openpose-style models need a square input here, got {H}x{W}")
        h, w = image.shape[:2]
        crop = Crop(np.array([w / 2.0, h / 2.0]), float(max(w, h)))
        x = extract(image, [crop], W, self.input_range)
        out = model.run(x)
        maps = next(iter(out.values()))[0]
        return self.decode(maps, crop, (H, W))
