"""Conversions between library types and bus message bodies (see appliance.bus.schemas).

Library code never imports the bus; services use these helpers at their edges.
"""

from __future__ import annotations

import numpy as np

from appliance.datasets.detections import MultiViewDetections, ViewDetections
from appliance.geometry import Camera, CameraGroup


def calibration_body(cameras: CameraGroup) -> dict:
    """CameraGroup -> ``calibration`` body (pixels, metres, world->camera)."""
    return {
        "cameras": [
            {
                "name": c.name,
                "K": c.K.astype(np.float64),
                "R": c.R.astype(np.float64),
                "t": c.t.astype(np.float64),
                "width": int(c.width),
                "height": int(c.height),
                "dist": c.dist.astype(np.float64),
            }
            for c in cameras
        ]
    }


def cameras_from_body(body: dict) -> CameraGroup:
    """``calibration`` body -> CameraGroup (arrays copied, writeable)."""
    cams = [
        Camera(
            name=c["name"],
            K=np.array(c["K"]),
            R=np.array(c["R"]),
            t=np.array(c["t"]),
            width=c["width"],
            height=c["height"],
            dist=np.array(c["dist"]),
        )
        for c in body["cameras"]
    ]
    return CameraGroup(cams)


def body_detections_body(
    frame: int, views: MultiViewDetections, camera_names: list[str], timestamp_ns: int, seq: int | None = None
) -> dict:
    """MultiViewDetections (pixels) -> ``body_detections`` body; arrays keep their dtype (f4/f8)."""
    return {
        "frame": int(frame),
        "seq": int(frame if seq is None else seq),
        "timestamp_ns": int(timestamp_ns),
        "views": [
            {"camera": name, "joints": list(v.joints), "pafs": list(v.pafs)} for name, v in zip(camera_names, views)
        ],
    }


def detections_from_body(body: dict) -> MultiViewDetections:
    """``body_detections`` body -> MultiViewDetections (float64 copies, writeable)."""
    out = []
    for view in body["views"]:
        joints = [np.array(j, dtype=np.float64).reshape(-1, 3) for j in view["joints"]]
        pafs = [np.array(p, dtype=np.float64) for p in view["pafs"]]
        out.append(ViewDetections(joints, pafs))
    return out


def skeletons_body(frame: int, timestamp_ns: int, people, assignment=None) -> dict:
    """Association output (objects with ``id`` and ``joints`` (25,4)) -> ``skeletons`` body.

    Joints are x y z metres (world) + confidence; missing joints NaN xyz, confidence 0.
    ``assignment`` (optional): per view, per joint, person id of each 2D candidate (-1: none).
    """
    body = {
        "frame": int(frame),
        "timestamp_ns": int(timestamp_ns),
        "people": [{"id": int(p.id), "joints": np.asarray(p.joints, dtype=np.float64).reshape(25, 4)} for p in people],
    }
    if assignment:
        body["assignment"] = [[np.asarray(a, dtype=np.int32).reshape(-1) for a in view] for view in assignment]
    return body
