"""How well hand boxes are given to skeleton RoIs, on a dataset written by ``appliance sim``.

The dataset's ``hands/<cam>.jsonl`` hold the simulated hand detector's answers to coarse RoIs
around the ground-truth skeletons' hands (several boxes per RoI when hands are close; the
pose regression run for each RoI's chirality). For every view and frame this evaluation

1. builds the (RoI, box) candidates (:class:`appliance.bootstrap.hand_association.HandCandidates`);
   the body wrist of each RoI is the 2D wrist detection nearest to the projected ground-truth
   wrist, within half the RoI radius, each detection given to one person (what a perfect body
   association assigns; none: ``xi`` = 0);
2. labels every box with the true hand it shows: the hand whose projected ground-truth joints
   lie nearest to its 21 keypoints (mean distance below a quarter of the box diagonal; else a
   false positive);
3. runs each selection rule and scores every RoI: **correct** when it keeps its own hand's box,
   or keeps nothing when no box shows its hand; otherwise *wrong hand* (kept another hand or a
   false positive), *missed* (its hand was there, nothing kept) or *false accept* (its hand
   was not there, something kept).

Rules: ``double_check`` (the paper: zeta + xi, NMS), ``zeta_only``, ``xi_only``,
``detector_nms`` (NMS on the detector score) and ``top_score`` (each RoI takes its best-scoring
box, no NMS). Percentages are over all RoIs and over the *ambiguous* RoIs (two or more boxes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from appliance.bootstrap.hand_association import DEFAULT_IOU_THRESHOLD, HandCandidates, double_check_nms
from appliance.bootstrap.rois import wrist_index

RULES = ("double_check", "zeta_only", "xi_only", "detector_nms", "top_score")
_SIDES = {"left": 0, "right": 1}


def gt_body_points(people_radius: list[tuple[int, float]], body_view, gt_uv: np.ndarray, joints, pid_index
                   ) -> dict[tuple[int, int], np.ndarray]:
    """(person id, BODY25 joint) -> 2D body detection (px) of one view, as a perfect body
    association assigns them: per joint, nearest (detection, projected ground truth) pairs
    first, within half the person's RoI radius, each detection given to one person.

    ``people_radius``: (person id, RoI radius px) of the view's RoIs; ``gt_uv``: (P, J, 2)
    projected ground truth of ``joints`` (index ``pid_index[id]``).
    """
    out: dict[tuple[int, int], np.ndarray] = {}
    for jj, j in enumerate(joints):
        cand = body_view.joints[j]
        pairs = []
        for p, radius in people_radius:
            k = pid_index.get(p)
            if k is None or not np.isfinite(gt_uv[k, jj]).all() or not len(cand):
                continue
            d = np.linalg.norm(cand[:, :2] - gt_uv[k, jj], axis=1)
            pairs += [(float(d[i]), p, i) for i in range(len(cand)) if d[i] <= 0.5 * radius]
        used = set()
        for _, p, i in sorted(pairs):
            if (p, j) not in out and i not in used:
                out[(p, j)] = cand[i, :2].astype(float)
                used.add(i)
    return out


def _body_wrists(record: dict, body_view, gt_wrist_uv, pid_index) -> dict[tuple[int, int], np.ndarray]:
    """(person, side) -> 2D body wrist (px) of one view (:func:`gt_body_points` per side)."""
    out: dict[tuple[int, int], np.ndarray] = {}
    for s in (0, 1):
        rois = [(int(r["person"]), float(r["radius"])) for r in record["rois"] if _SIDES[r["side"]] == s]
        pts = gt_body_points(rois, body_view, gt_wrist_uv[:, s:s + 1], (wrist_index(s),), pid_index)
        out.update({(p, s): uv for (p, _), uv in pts.items()})
    return out


def _candidates(record: dict, body_view, gt_hands_uv, gt_wrist_uv, pid_index) -> tuple[HandCandidates, np.ndarray]:
    """Candidates of one view and the true (person index, side) of each (-1, -1: false positive)."""
    person, side, boxes, scores, kps, regr, wrists, truth = [], [], [], [], [], [], [], []
    body = _body_wrists(record, body_view, gt_wrist_uv, pid_index)
    for roi in record["rois"]:
        p, s = int(roi["person"]), _SIDES[roi["side"]]
        bw = body.get((p, s), np.full(2, np.nan))
        for h in roi["hands"]:
            box = np.asarray(h["box"], float)
            kp = np.asarray(h["keypoints"], float).reshape(21, 3)
            person.append(p)
            side.append(s)
            boxes.append(box)
            scores.append(float(h["score"]))
            kps.append(kp)
            regr.append(np.asarray(h["joints_2d"], float).reshape(21, 2))
            wrists.append(bw)
            diag = float(np.hypot(*(box[2:] - box[:2])))
            err = np.nanmean(np.linalg.norm(gt_hands_uv - kp[None, None, :, :2], axis=-1), axis=-1)  # (P, 2)
            err = np.where(np.isfinite(err), err, np.inf)
            best = np.unravel_index(int(np.argmin(err)), err.shape)
            truth.append(best if err[best] < 0.25 * diag else (-1, -1))
    if not person:
        return HandCandidates.empty(), np.zeros((0, 2), np.int64)
    c = HandCandidates(np.asarray(person, np.int64), np.asarray(side, np.int64), np.asarray(boxes),
                       np.asarray(scores), np.asarray(kps), np.asarray(regr), np.asarray(wrists))
    return c, np.asarray(truth, np.int64)


def roi_outcome(kept, own: list, wrong: str) -> str:
    """How one RoI went: ``kept`` the candidate it kept (None: none), ``own`` the candidates that
    show its own person's hand (or face). -> "correct", ``wrong`` (kept another one while its
    own was there), "missed" (kept none while its own was there) or "false_accept" (kept one
    while its own was not there)."""
    if kept is not None:
        return "correct" if kept in own else (wrong if own else "false_accept")
    return "missed" if own else "correct"


def _select(c: HandCandidates, rule: str, min_score: float, iou_threshold: float) -> np.ndarray:
    if rule == "top_score":
        keep = np.zeros(len(c), np.bool_)
        best: dict[tuple[int, int], int] = {}
        for i in range(len(c)):
            slot = (int(c.person[i]), int(c.side[i]))
            if slot not in best or c.scores[i] > c.scores[best[slot]]:
                best[slot] = i
        keep[list(best.values())] = True
        return keep
    flags = {"double_check": (True, True), "zeta_only": (True, False), "xi_only": (False, True),
             "detector_nms": (False, False)}[rule]
    return double_check_nms(c, iou_threshold, min_score, *flags).keep


def evaluate_hand_association(root: str | Path, min_score: float = 0.0,
                              iou_threshold: float = DEFAULT_IOU_THRESHOLD, max_frames: int = 0) -> dict:
    """Score the selection rules on a simulated dataset (see the module docstring).

    Returns ``{"rois", "ambiguous_rois", "accuracy": {rule: %}, "accuracy_ambiguous": {rule: %},
    "outcomes": {rule: {"correct", "wrong_hand", "missed", "false_accept"}}}``.
    """
    from appliance.sim.export import load_sim_dataset

    ds = load_sim_dataset(root)
    gt = ds.groundtruth
    pid_index = {int(p): k for k, p in enumerate(gt["person_ids"])}
    T = ds.num_frames if not max_frames else min(max_frames, ds.num_frames)
    outcomes = {r: {"correct": 0, "wrong_hand": 0, "missed": 0, "false_accept": 0} for r in RULES}
    correct_amb = {r: 0 for r in RULES}
    n_rois = n_amb = 0
    for t in range(T):
        hands3 = np.asarray(gt["hands"][t], float)                     # (P, 2, 21, 3)
        present = np.asarray(gt["present"][t], bool)
        hands3 = np.where(present[:, None, None, None], hands3, np.nan)
        wrist3 = np.asarray(gt["joints_body25"][t], float)[:, [wrist_index(0), wrist_index(1)]]
        wrist3 = np.where(present[:, None, None], wrist3, np.nan)
        for v, cam in enumerate(ds.cameras):
            uv = cam.project(hands3.reshape(-1, 3)).reshape(hands3.shape[:-1] + (2,))
            wuv = cam.project(wrist3.reshape(-1, 3)).reshape(wrist3.shape[:-1] + (2,))
            rec = ds.hands[t][v]
            c, truth = _candidates(rec, ds.body[t][v], uv, wuv, pid_index)
            keeps = {rule: _select(c, rule, min_score, iou_threshold) if len(c) else np.zeros(0, np.bool_)
                     for rule in RULES}
            for r in rec["rois"]:
                p, s = int(r["person"]), _SIDES[r["side"]]
                mine = np.nonzero((c.person == p) & (c.side == s))[0] if len(c) else np.zeros(0, np.int64)
                k = pid_index.get(p, -2)
                own = [i for i in mine if truth[i, 0] == k and truth[i, 1] == s]
                n_rois += 1
                amb = len(mine) >= 2
                n_amb += amb
                for rule in RULES:
                    kept = [i for i in mine if keeps[rule][i]]
                    res = roi_outcome(kept[0] if kept else None, own, "wrong_hand")
                    outcomes[rule][res] += 1
                    correct_amb[rule] += amb and res == "correct"
    acc = {r: 100.0 * outcomes[r]["correct"] / max(n_rois, 1) for r in RULES}
    acc_amb = {r: 100.0 * correct_amb[r] / n_amb if n_amb else None for r in RULES}  # None: no ambiguous RoI
    return {"rois": n_rois, "ambiguous_rois": n_amb, "accuracy": acc, "accuracy_ambiguous": acc_amb,
            "outcomes": outcomes, "min_score": min_score, "iou_threshold": iou_threshold, "frames": T}
