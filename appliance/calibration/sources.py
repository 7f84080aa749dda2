"""Recorded board footage per camera: an image folder or a video file.

Frame ``k`` of every camera must be the same instant (hardware-triggered or synchronized
recordings). In a folder, images (``.png``, ``.jpg``, ``.jpeg``, ``.bmp``, ``.tif``) are frames
numbered by the integer in their file name when every name is one (``000042.png`` -> 42, as
``appliance sim --scene charuco`` writes), else by sorted order; in a video, by decode order.
``every`` keeps one frame in ``every`` (video at 30 Hz repeats itself).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from appliance.errors import DataFormatError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def image_files(folder: Path) -> list[tuple[int, Path]]:
    """(frame, path) of a folder's images (see the module docstring)."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if all(p.stem.isdigit() for p in files):
        return sorted((int(p.stem), p) for p in files)
    return list(enumerate(files))


def read_frames(source: str | Path, camera: str = "", every: int = 1) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(frame, grey uint8 image)`` of one camera's recording."""
    import cv2

    src = Path(source)
    who = f"camera {camera}: " if camera else ""
    every = max(1, int(every))
    if src.is_dir():
        files = image_files(src)
        if not files:
            raise DataFormatError(f"{who}{src}: no images ({', '.join(IMAGE_SUFFIXES)})")
        for k, (frame, path) in enumerate(files):
            if k % every:
                continue
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise DataFormatError(f"{who}{path}: not a readable image")
            yield frame, img
        return
    if not src.is_file():
        raise DataFormatError(f"{who}{src}: no such image folder or video file")
    cap = cv2.VideoCapture(str(src))
    if not cap.isOpened():
        raise DataFormatError(f"{who}{src}: cannot be opened as a video")
    try:
        frame = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if frame % every == 0:
                yield frame, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
            frame += 1
        if frame == 0:
            raise DataFormatError(f"{who}{src}: no frames could be decoded")
    finally:
        cap.release()


def detect_recordings(sources: dict[str, str | Path], board, every: int = 1, progress=None):
    """Board corners in every camera's recording.

    Returns ``(detections {camera: [Detection]}, sizes {camera: (width, height)}, frames
    {camera: frames read})``. Raises :class:`DataFormatError` when a camera's images change size.
    """
    from appliance.calibration.charuco import CharucoFinder

    finder = CharucoFinder(board)
    detections, sizes, counts = {}, {}, {}
    for name, src in sources.items():
        dets, n = [], 0
        for frame, img in read_frames(src, name, every):
            size = (int(img.shape[1]), int(img.shape[0]))
            if sizes.setdefault(name, size) != size:
                raise DataFormatError(f"camera {name}: {src}: frame {frame} is {size[0]}x{size[1]}, "
                                      f"the first was {sizes[name][0]}x{sizes[name][1]}")
            d = finder.find(img, frame)
            if d is not None:
                dets.append(d)
            n += 1
            if progress:
                progress(name, n)
        detections[name], counts[name] = dets, n
    return detections, sizes, counts
