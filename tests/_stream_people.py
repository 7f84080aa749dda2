"""smplx stream people posed by a smooth synthetic motion (test_fitting's), as the fitting
service publishes them (float32 body, float16 fingers / face), for client-side tests."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))


def stream_people(layout, frames: int = 3, seed: int = 5, track_id: int = 1, offset=(0.0, 0.0)) -> list[dict]:
    from test_fitting import _true_motion

    out = []
    for x in _true_motion(layout, frames, np.random.default_rng(seed)):
        p = layout.unpack(x)
        f4, f2 = np.float32, np.float16
        out.append({
            "id": track_id, "transl": (p["transl"] + [offset[0], offset[1], 0.0]).astype(f4),
            "global_orient": p["global_orient"].astype(f4), "body_pose": p["body_pose"].astype(f4),
            "jaw_pose": np.zeros(3, f2), "leye_pose": p["leye_pose"].astype(f2),
            "reye_pose": p["reye_pose"].astype(f2), "left_hand_pose": p["left_hand_pose"].astype(f2),
            "right_hand_pose": p["right_hand_pose"].astype(f2), "shape": np.array([0.5, 0.4, 0.5, 0.5, 0.6, 0.5], f4),
            "expression": p["expression"].astype(f2), "confidence": np.ones(4, f2),
        })
    return out


def smplx_message(people: list[dict], frame: int = 0, rig: str = "t") -> dict:
    import time

    return {"frame": frame, "timestamp_ns": time.time_ns(), "publish_ns": time.time_ns(), "rig": rig,
            "backend": "anny", "shape_labels": "anny_phenotype", "expression_labels": "arkit52", "people": people}
