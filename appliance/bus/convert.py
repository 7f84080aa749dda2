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


_SIDE_NAMES = ("left", "right")


def hand_candidates_from_view(view: dict, body_wrists: dict):
    """One view of a ``hand_detections`` body -> (HandCandidates, the hand dicts used).

    Only hands that carry their ``roi`` (the skeleton RoI they answer) take part; a hand
    without a pose regression gets NaN regressed joints (``zeta`` = 0). ``body_wrists``:
    (person id, side) -> (2,) px (:func:`appliance.bootstrap.hand_association.body_wrists_2d`).
    """
    from appliance.bootstrap.hand_association import HandCandidates

    used = [h for h in view["hands"] if h.get("roi") is not None]
    if not used:
        return HandCandidates.empty(), []
    nan21 = np.full((21, 2), np.nan)
    person = np.array([int(h["roi"]["person"]) for h in used], np.int64)
    side = np.array([_SIDE_NAMES.index(h["roi"]["side"]) for h in used], np.int64)
    c = HandCandidates(
        person=person,
        side=side,
        boxes=np.array([np.asarray(h["box"], np.float64) for h in used]),
        scores=np.array([float(h["score"]) for h in used]),
        keypoints=np.array([np.asarray(h["keypoints"], np.float64) for h in used]),
        joints2d=np.array([np.asarray(h["pose"]["joints_2d"], np.float64) if h.get("pose") else nan21
                           for h in used]),
        body_wrist=np.array([body_wrists.get((int(p), int(s)), np.full(2, np.nan)) for p, s in zip(person, side)]),
    )
    c.validate(f"hand_detections view {view.get('camera', '?')}")
    return c, used


def hand_associations_body(frame: int, timestamp_ns: int, cameras: list[str], views: list[tuple[list, object]]) -> dict:
    """Double-check NMS results -> ``hand_associations`` body.

    ``views``: per view (rig order), (the hand dicts of :func:`hand_candidates_from_view`,
    its :class:`~appliance.bootstrap.hand_association.HandMatches`).
    """
    from appliance.bootstrap.hand_association import best_views

    best = best_views([m for _, m in views])
    hands: dict[tuple[int, int], dict] = {}
    for v, (used, m) in enumerate(views):
        for (pid, side), i in sorted(m.chosen().items()):
            h = used[i]
            entry = hands.setdefault((pid, side), {"id": pid, "side": _SIDE_NAMES[side], "views": []})
            view = {"camera": cameras[v], "box": np.asarray(h["box"], np.float64),
                    "keypoints": np.asarray(h["keypoints"], np.float64), "zeta": float(m.zeta[i]),
                    "xi": float(m.xi[i])}
            if h.get("pose"):
                view["joints_2d"] = np.asarray(h["pose"]["joints_2d"], np.float64)
                if best.get((pid, side)) == (v, i):
                    entry["pose"] = np.asarray(h["pose"]["params"], np.float64)
            entry["views"].append(view)
    return {"frame": int(frame), "timestamp_ns": int(timestamp_ns), "hands": [hands[k] for k in sorted(hands)]}


def face_associations_body(frame: int, timestamp_ns: int, cameras: list[str], views: list[tuple[list, object]]) -> dict:
    """Face association results -> ``face_associations`` body.

    ``views``: per view (rig order), (the view's face dicts of ``face_detections``, its
    :class:`~appliance.bootstrap.face_association.FaceMatches`).
    """
    faces: dict[int, dict] = {}
    for v, (found, m) in enumerate(views):
        for i in np.nonzero(m.keep)[0]:
            pid, f = int(m.person[i]), int(m.face[i])
            entry = faces.setdefault(pid, {"id": pid, "views": []})
            entry["views"].append({"camera": cameras[v], "box": np.asarray(found[f]["box"], np.float64),
                                   "keypoints": np.asarray(found[f]["keypoints"], np.float64).reshape(68, 3),
                                   "xi": float(m.xi[i])})
    return {"frame": int(frame), "timestamp_ns": int(timestamp_ns), "faces": [faces[k] for k in sorted(faces)]}


def skeletons_record(body: dict) -> dict:
    """``skeletons`` body -> the JSON-lines record of one frame (the ``appliance replay`` format):
    ``{"frame": k, "people": [{"id": int, "joints": [[x, y, z, conf] or null, ... 25 ...]}]}``,
    metres rounded to 1e-6; a joint is null when missing (NaN position or confidence 0)."""
    import math

    people = []
    for person in body["people"]:
        joints = []
        for x, y, z, c in np.asarray(person["joints"], dtype=np.float64):
            if c <= 0 or not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                joints.append(None)
            else:
                joints.append([round(float(x), 6), round(float(y), 6), round(float(z), 6), round(float(c), 6)])
        people.append({"id": int(person["id"]), "joints": joints})
    return {"frame": int(body["frame"]), "people": people}


def fitting_observations(skeletons: dict, hands: dict | None, faces: dict | None, camera_names: list[str]):
    """One frame's ``skeletons`` (+ ``hand_associations``, ``face_associations`` of the same
    frame, or None) -> list of :class:`appliance.fitting.observations.PersonObservation`.
    Views of cameras not in ``camera_names`` are skipped."""
    from appliance.fitting.observations import FaceView, HandObservation, HandView, PersonObservation

    index = {n: i for i, n in enumerate(camera_names)}
    people = {}
    for p in skeletons["people"]:
        people[int(p["id"])] = PersonObservation(int(p["id"]), np.asarray(p["joints"], np.float64).reshape(25, 4))
    for h in (hands or {}).get("hands", []):
        person = people.get(int(h["id"]))
        if person is None:
            continue
        views = [HandView(index[v["camera"]], np.asarray(v["keypoints"], np.float64), float(v["zeta"]),
                          float(v["xi"]), None if v.get("joints_2d") is None else np.asarray(v["joints_2d"], np.float64))
                 for v in h["views"] if v["camera"] in index]
        reg = h.get("pose")
        person.hands[h["side"]] = HandObservation(h["side"], views, None if reg is None else np.asarray(reg, np.float64))
    for f in (faces or {}).get("faces", []):
        person = people.get(int(f["id"]))
        if person is None:
            continue
        person.face = [FaceView(index[v["camera"]], np.asarray(v["keypoints"], np.float64))
                       for v in f["views"] if v["camera"] in index]
    return list(people.values())


def smplx_body(frame: int, timestamp_ns: int, rig: str, backend: str, labels: tuple[str, str], people: list[dict],
               epoch: int | None = None) -> dict:
    """``smplx`` body from person records (:func:`appliance.fitting.stream.person_record`);
    ``epoch``: the skeletons' tracking session the ids belong to (left out when None)."""
    import time

    body = {"frame": int(frame), "timestamp_ns": int(timestamp_ns), "publish_ns": time.time_ns(), "rig": rig,
            "backend": backend, "shape_labels": labels[0], "expression_labels": labels[1], "people": people}
    if epoch is not None:
        body["epoch"] = int(epoch)
    return body
