"""How well face detections are given to people, on a dataset written by ``appliance sim``.

Per frame and view: face RoIs around the ground-truth skeletons' heads
(:func:`appliance.bootstrap.rois.face_rois_for_view`), the simulated face detections of
``faces/<cam>.jsonl`` (no identity), and the body's nose and eyes as a perfect association
assigns them (:func:`appliance.evaluation.hand_association.gt_body_points`). Every face is
labelled with the person whose projected ground-truth landmarks lie nearest (mean distance
below a quarter of the box diagonal; else a false positive). A RoI is **correct** when it
keeps its own face, or none when its face was not detected; else *wrong face*, *missed* or
*false accept*, as for hands.

Rules: ``cross_scale`` (:func:`appliance.bootstrap.face_association.associate_faces`) and the
baseline ``nearest_center`` (one-to-one, the face box whose centre is nearest the RoI centre).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from appliance.bootstrap.face_association import BODY_FACE_JOINTS, associate_faces, face_candidates
from appliance.bootstrap.rois import face_rois_for_view
from appliance.evaluation.hand_association import gt_body_points, roi_outcome

RULES = ("cross_scale", "nearest_center")


def _nearest_center(c, rois) -> dict[int, int]:
    centers = {r.person: r.center for r in rois}
    d = [float(np.linalg.norm(0.5 * (c.boxes[i, :2] + c.boxes[i, 2:]) - centers[int(c.person[i])]))
         for i in range(len(c))]
    out: dict[int, int] = {}
    faces = set()
    for i in np.argsort(d, kind="stable"):
        p, f = int(c.person[i]), int(c.face[i])
        if p not in out and f not in faces:
            out[p] = f
            faces.add(f)
    return out


def evaluate_face_association(root: str | Path, min_score: float = 0.0, max_frames: int = 0) -> dict:
    """Score the rules; returns ``{"rois", "ambiguous_rois", "accuracy": {rule: %},
    "accuracy_ambiguous": {rule: %}, "outcomes": {rule: {correct, wrong_face, missed, false_accept}}}``.
    A RoI is ambiguous when two or more faces lie in it."""
    from appliance.sim.export import load_sim_dataset

    ds = load_sim_dataset(root)
    gt = ds.groundtruth
    ids = [int(p) for p in gt["person_ids"]]
    pid_index = {p: k for k, p in enumerate(ids)}
    T = ds.num_frames if not max_frames else min(max_frames, ds.num_frames)
    outcomes = {r: {"correct": 0, "wrong_face": 0, "missed": 0, "false_accept": 0} for r in RULES}
    correct_amb = {r: 0 for r in RULES}
    n_rois = n_amb = 0
    for t in range(T):
        present = np.asarray(gt["present"][t], bool)
        j25 = np.where(present[:, None, None], np.asarray(gt["joints_body25"][t], float), np.nan)
        face3 = np.where(present[:, None, None], np.asarray(gt["face68"][t], float), np.nan)
        for v, cam in enumerate(ds.cameras):
            rois = face_rois_for_view(cam, j25[present], [ids[k] for k in np.nonzero(present)[0]])
            faces = ds.faces[t][v]["faces"]
            boxes = np.array([f["box"] for f in faces], float).reshape(-1, 4)
            lms = np.array([f["keypoints"] for f in faces], float).reshape(-1, 68, 3)
            face_uv = cam.project(face3.reshape(-1, 3)).reshape(face3.shape[:-1] + (2,))
            truth = np.full(len(faces), -1)
            for f in range(len(faces)):
                err = np.nanmean(np.linalg.norm(face_uv - lms[f][None, :, :2], axis=-1), axis=-1)
                err = np.where(np.isfinite(err), err, np.inf)
                diag = float(np.hypot(*(boxes[f, 2:] - boxes[f, :2])))
                if err.min() < 0.25 * diag:
                    truth[f] = int(np.argmin(err))
            body_uv = cam.project(j25[:, list(BODY_FACE_JOINTS)].reshape(-1, 3)).reshape(len(ids), -1, 2)
            body = gt_body_points([(r.person, r.radius) for r in rois], ds.body[t][v], body_uv, BODY_FACE_JOINTS,
                                  pid_index)
            c = face_candidates(rois, boxes, lms, body)
            chosen = {"cross_scale": associate_faces(c, min_score).chosen(), "nearest_center": _nearest_center(c, rois)}
            for roi in rois:
                k = pid_index[roi.person]
                mine = set(c.face[c.person == roi.person].tolist()) if len(c) else set()
                own = [f for f in mine if truth[f] == k]
                n_rois += 1
                amb = len(mine) >= 2
                n_amb += amb
                for rule in RULES:
                    res = roi_outcome(chosen[rule].get(roi.person), own, "wrong_face")
                    outcomes[rule][res] += 1
                    correct_amb[rule] += amb and res == "correct"
    acc = {r: 100.0 * outcomes[r]["correct"] / max(n_rois, 1) for r in RULES}
    acc_amb = {r: 100.0 * correct_amb[r] / n_amb if n_amb else None for r in RULES}  # None: no ambiguous RoI
    return {"rois": n_rois, "ambiguous_rois": int(n_amb), "accuracy": acc, "accuracy_ambiguous": acc_amb,
            "outcomes": outcomes, "min_score": min_score, "frames": T}
