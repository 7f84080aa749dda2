"""Inference results -> the bodies of one view of ``body_detections``, ``face_detections`` and
``hand_detections`` (the same fields the sim detector publishes; pixels)."""

from __future__ import annotations

import numpy as np

from appliance.inference.hands import place_regression


def _f(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def body_view_body(camera: str, vb) -> dict:
    """A ViewBody (frameset) -> {"camera", "joints": 25 (N, 3), "pafs": 26 (Na, Nb)}."""
    return {"camera": camera, "joints": [_f(j).reshape(-1, 3) for j in vb.joints], "pafs": [_f(p) for p in vb.pafs]}


def face_view_body(camera: str, faces) -> dict:
    """FaceResults of a view -> {"camera", "faces": [{box, score, keypoints (68, 3)}]}."""
    return {"camera": camera, "faces": [{"box": _f(f.box), "score": float(f.landmarks[0, 2]),
                                         "keypoints": _f(f.landmarks)} for f in faces]}


def hand_view_body(camera: str, answers) -> dict:
    """(roi, [HandResult]) pairs of a view -> {"camera", "hands": [...]}; each hand carries the
    keypoints (chirality-blind), the regression posed for the RoI's side (see
    appliance.inference.hands), the network's chirality, the RoI it answers and its source
    ("crop": the network ran on this view; "views": the hand's other views, projected here)."""
    hands = []
    for roi, results in answers:
        side = "left" if roi.side == 0 else "right"
        r_json = {"person": int(roi.person), "side": side, "center": _f(roi.center), "radius": float(roi.radius)}
        for r in results:
            chir = "right" if r.right_prob >= 0.5 else "left"
            params, j2d = place_regression(r.world, r.keypoints, mirror=(chir != side))
            hands.append({"box": _f(r.box), "score": float(r.score), "keypoints": _f(r.keypoints),
                          "chirality": chir, "chirality_score": float(max(r.right_prob, 1.0 - r.right_prob)),
                          "pose": {"params": _f(params), "joints_2d": _f(j2d)}, "roi": r_json,
                          "source": r.source})
    return {"camera": camera, "hands": hands}
