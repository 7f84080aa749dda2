"""A dataset in the 4D Association layout: ``calibration.json`` + ``detection/<camera>.txt``.

Any number of cameras and any image size. Optional extras read when present:
``gt.txt`` (Shelf-layout ground truth, see :mod:`appliance.datasets.groundtruth`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from appliance.datasets.detections import MultiViewDetections, read_detection_file
from appliance.errors import DataFormatError
from appliance.geometry import CameraGroup


@dataclass
class FourDADataset:
    """A loaded dataset.

    Attributes:
        root: dataset folder.
        cameras: the rig, in calibration order (= view order of every frame).
        frames: per frame, one ViewDetections per camera (pixels).
    """

    root: Path
    cameras: CameraGroup
    frames: list[MultiViewDetections]

    @property
    def num_frames(self) -> int:
        return len(self.frames)


def load_dataset(root: str | Path, max_frames: int | None = None) -> FourDADataset:
    """Load calibration and detections; raises :class:`DataFormatError` naming the bad file."""
    root = Path(root)
    if not root.is_dir():
        raise DataFormatError(f"{root}: dataset folder not found")
    cameras = CameraGroup.load(root / "calibration.json")
    per_view = []
    for cam in cameras:
        path = root / "detection" / f"{cam.name}.txt"
        if not path.exists():
            raise DataFormatError(f"{path}: detection file for camera {cam.name!r} is missing")
        per_view.append(read_detection_file(path, cam.width, cam.height))
    counts = {len(v) for v in per_view}
    if len(counts) != 1:
        detail = ", ".join(f"{c.name}: {len(v)}" for c, v in zip(cameras, per_view))
        raise DataFormatError(f"{root / 'detection'}: cameras have different frame counts ({detail})")
    n = counts.pop()
    if n == 0:
        raise DataFormatError(f"{root / 'detection'}: the detection files hold no frames (frame count 0)")
    if max_frames is not None:
        n = min(n, max_frames)
    frames = [[v[f] for v in per_view] for f in range(n)]
    return FourDADataset(root=root, cameras=cameras, frames=frames)
