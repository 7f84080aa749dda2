"""Which frame of a simulated dataset a live trigger plays (sim grabbers, sim detector, soak).

A live sim grabber's trigger ``seq`` runs on without end; the dataset has ``frames`` frames.
``loop = "wrap"`` plays ``seq mod frames``: at each wrap every person jumps back to where the
scene starts, and the association takes them for new people (new tracks, a new shape fit each:
not what a studio with people in it sees). ``loop = "bounce"`` plays the scene forwards, then
backwards, then forwards again (period ``2 * frames - 2``): people move on without a jump and
keep their tracks, as in a real session. :func:`rendered_images`: where a dataset's own
rendered frames are (or that it has none).
"""

from __future__ import annotations

import json
from pathlib import Path

LOOPS = ("wrap", "bounce")
#: the file type of a dataset's rendered frames, ``images/<camera>/<frame:06d>.jpg``
IMAGE_EXT = "jpg"


def scene_frame(seq: int, frames: int, loop: str = "wrap") -> int:
    """Dataset frame (0 .. frames-1) played by trigger ``seq`` (>= 0)."""
    if frames <= 1:
        return 0
    if loop == "wrap":
        return int(seq) % frames
    if loop == "bounce":
        k = int(seq) % (2 * frames - 2)
        return k if k < frames else 2 * frames - 2 - k
    raise ValueError(f"loop = {loop!r}: expected one of {LOOPS}")


def rendered_images(root: str | Path) -> Path | None:
    """A simulated dataset's rendered frames, ``root/images``, or None when it has none: no such
    folder, or its scene.json says it was made without images (frames left in the folder by an
    earlier dataset belong to another scene; appliance.sim.export.export_sequence removes them
    now, datasets written before 2026-12-24 may still hold them). A folder without a readable
    scene.json is taken as it is."""
    root = Path(root)
    images = root / "images"
    if not images.is_dir():
        return None
    try:
        info = json.loads((root / "scene.json").read_text())
    except (OSError, ValueError):
        return images
    return images if info.get("images", True) else None


def frame_images(images_dir: Path, cameras, t: int) -> list:
    """The (H, W, 3) RGB uint8 rendered frames of scene frame ``t``, one per camera (rig order),
    from a dataset's :func:`rendered_images` folder; raises DataFormatError naming a missing or
    unreadable file."""
    import cv2
    import numpy as np

    from appliance.errors import DataFormatError

    out = []
    for cam in cameras:
        path = Path(images_dir) / cam.name / f"{t:06d}.{IMAGE_EXT}"
        img = cv2.imread(str(path))
        if img is None:
            raise DataFormatError(f"{path}: missing or unreadable frame image")
        out.append(np.ascontiguousarray(img[..., ::-1]))
    return out
