"""BODY25 2D detections: the in-memory type and the 4D Association text layout.

File layout (``detection/<camera>.txt``, see ../shared/datasets/shelf/README.md): a
header ``4 F`` (skeleton type BODY25, frame count), then per frame, for each of the 25
joints a count n and 3 rows of n numbers (x, y normalised to [0, 1], score), then for
each of the 26 PAF pairs an n_a x n_b matrix (row-major). Line breaks carry no meaning.

In memory, x and y are **pixels** (OpenCV convention): normalised values are scaled by
``(width - 1, height - 1)``, as the 4D Association authors' Shelf evaluation does.
PAF scores are kept raw (0 to about 1.2).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from appliance.errors import DataFormatError
from appliance.skeletons import body25

SKELETON_TYPE_BODY25 = 4


@dataclass
class ViewDetections:
    """BODY25 detections of one camera view in one frame.

    Attributes:
        joints: 25 arrays, one per BODY25 joint, each (n, 3) float: x, y in pixels, score.
        pafs: 26 arrays, one per PAF pair (``body25.PAF_PAIRS``), each (n_a, n_b) float:
            the raw PAF score of joining candidate i of joint a with candidate j of joint b.
    """

    joints: list[np.ndarray]
    pafs: list[np.ndarray]

    @classmethod
    def empty(cls) -> "ViewDetections":
        joints = [np.zeros((0, 3)) for _ in range(body25.NUM_JOINTS)]
        pafs = [np.zeros((0, 0)) for _ in range(body25.NUM_PAFS)]
        return cls(joints, pafs)

    def validate(self, where: str = "detections") -> None:
        """Raise :class:`DataFormatError` if shapes are inconsistent."""
        if len(self.joints) != body25.NUM_JOINTS or len(self.pafs) != body25.NUM_PAFS:
            raise DataFormatError(f"{where}: expected 25 joints and 26 PAFs, got {len(self.joints)} and {len(self.pafs)}")
        for j, cand in enumerate(self.joints):
            if cand.ndim != 2 or cand.shape[1] != 3:
                raise DataFormatError(f"{where}: joint {j} candidates have shape {cand.shape}, expected (n, 3)")
        for p, (a, b) in enumerate(body25.PAF_PAIRS):
            na, nb = len(self.joints[a]), len(self.joints[b])
            if na and nb and self.pafs[p].shape != (na, nb):
                raise DataFormatError(f"{where}: PAF {p} has shape {self.pafs[p].shape}, expected {(na, nb)}")


#: One frame: one :class:`ViewDetections` per camera, in rig order.
MultiViewDetections = list[ViewDetections]


class _Tokens:
    """Whitespace-separated numeric tokens of one file, with position-aware errors."""

    def __init__(self, path: Path):
        self.path = path
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise DataFormatError(f"{path}: cannot read detections ({exc.strerror})") from exc
        try:
            self.values = np.array(raw.split(), dtype=np.float64)
        except ValueError:
            bad = next((tok for tok in raw.split() if not _is_number(tok)), b"?")
            raise DataFormatError(f"{path}: non-numeric token {bad[:20]!r}") from None
        self.pos = 0
        self.frame = -1

    def take(self, n: int, what: str) -> np.ndarray:
        if self.pos + n > self.values.size:
            at = f"frame {self.frame}" if self.frame >= 0 else "header"
            raise DataFormatError(f"{self.path}: truncated in {at} while reading {what}")
        out = self.values[self.pos : self.pos + n]
        self.pos += n
        return out

    def count(self, what: str) -> int:
        v = self.take(1, what)[0]
        if not np.isfinite(v) or v < 0 or v != int(v) or v > 10000:
            raise DataFormatError(f"{self.path}: frame {self.frame}: bad {what} {float(v):g}")
        return int(v)


def _is_number(tok: bytes) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def read_detection_file(path: str | Path, width: int, height: int) -> list[ViewDetections]:
    """Read one camera's ``detection/<camera>.txt``; pixels from image size (width, height).

    Raises :class:`DataFormatError` naming the file, frame and field on any problem.
    """
    path = Path(path)
    tok = _Tokens(path)
    skel_type = tok.count("skeleton type")
    if skel_type != SKELETON_TYPE_BODY25:
        raise DataFormatError(f"{path}: skeleton type {skel_type} is not BODY25 (4)")
    n_frames = tok.count("frame count")
    scale = np.array([width - 1.0, height - 1.0])
    frames: list[ViewDetections] = []
    for f in range(n_frames):
        tok.frame = f
        joints = []
        for j in range(body25.NUM_JOINTS):
            n = tok.count(f"candidate count of joint {j}")
            vals = tok.take(3 * n, f"candidates of joint {j}").reshape(3, n).T.copy()
            if n and not np.all(np.isfinite(vals)):
                raise DataFormatError(f"{path}: frame {f}: joint {j} has non-finite values")
            vals[:, :2] *= scale
            joints.append(vals)
        pafs = []
        for p, (a, b) in enumerate(body25.PAF_PAIRS):
            na, nb = len(joints[a]), len(joints[b])
            pafs.append(tok.take(na * nb, f"PAF {p}").reshape(na, nb).copy())
        frames.append(ViewDetections(joints, pafs))
    if tok.pos != tok.values.size:
        raise DataFormatError(
            f"{path}: {tok.values.size - tok.pos} trailing numbers after {n_frames} frames (header frame count wrong?)"
        )
    return frames


def write_detection_file(path: str | Path, frames: list[ViewDetections], width: int, height: int) -> None:
    """Write one camera's detections in the 4D Association layout (inverse of the reader)."""
    scale = np.array([width - 1.0, height - 1.0])
    lines = [f"{SKELETON_TYPE_BODY25} {len(frames)}"]
    for fr in frames:
        for cand in fr.joints:
            lines.append(str(len(cand)))
            if len(cand):
                norm = cand[:, :2] / scale
                for row in (norm[:, 0], norm[:, 1], cand[:, 2]):
                    lines.append(" ".join(f"{v:.6f}" for v in row))
        for p, (a, b) in enumerate(body25.PAF_PAIRS):
            m = fr.pafs[p]
            if len(fr.joints[a]) and len(fr.joints[b]):
                for row in m:
                    lines.append(" ".join(f"{v:.6f}" for v in row))
    Path(path).write_text("\n".join(lines) + "\n")
