"""Multi-person tracking figures against full ground truth: MPJPE, false / missed person-frames
and identity switches.

Per frame, reported people are matched one-to-one to the ground-truth people present
(Hungarian assignment on the mean 3D distance, metres, over the BODY25 joints both have); a
pair farther apart than ``match_dist_m`` is no match. Then:

- ``mpjpe_mm``: mean per-joint position error (millimetres) over every joint of every matched
  pair that the reported person has (NaN joints are missing, not errors);
- ``false_person_frames``: reported people matched to nobody (ghosts, duplicates, halves);
- ``missed_person_frames``: ground-truth people present but matched to nobody;
- ``identity_switches``: times a ground-truth person is matched to a different reported id
  than the last time it was matched (CLEAR-MOT's IDSW);
- ``true_person_frames``: ground-truth people present, summed over frames.

Used by ``appliance eval shelf`` on ``appliance sim`` datasets (which have ``groundtruth.npz``)
and by ``appliance bench crowd``.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

#: Reported and ground-truth person farther apart than this (mean joint distance, metres): no match.
MATCH_DIST_M = 0.5


def tracking_metrics(pred_frames: list[dict[int, np.ndarray]], gt_joints: np.ndarray, gt_present: np.ndarray,
                     match_dist_m: float = MATCH_DIST_M, matches_out: list | None = None) -> dict:
    """Figures of a tracker's output against full ground truth.

    Args:
        pred_frames: per frame, reported id -> (25, >=3) BODY25 joints (metres, world; NaN
            = missing joint).
        gt_joints: (T, P, 25, 3) ground-truth BODY25 joints (metres, same world frame).
        gt_present: (T, P) bool, who is in the scene.
        match_dist_m: largest mean joint distance of a match (metres).
        matches_out: if given, gets one dict per frame: ground-truth person index -> the
            reported id matched to it.

    Returns:
        dict with ``mpjpe_mm``, ``true_person_frames``, ``false_person_frames``,
        ``false_person_frames_pct`` (of the true person-frames), ``missed_person_frames``,
        ``identity_switches``, ``frames``.
    """
    T = min(len(pred_frames), len(gt_joints))
    err_sum = 0.0
    err_n = 0
    false_pf = 0
    missed_pf = 0
    true_pf = 0
    switches = 0
    last_id: dict[int, int] = {}
    for t in range(T):
        gt_idx = np.flatnonzero(gt_present[t])
        true_pf += len(gt_idx)
        ids = list(pred_frames[t])
        matched: dict[int, int] = {}
        if matches_out is not None:
            matches_out.append(matched)
        if not ids:
            missed_pf += len(gt_idx)
            continue
        pred = np.stack([np.asarray(pred_frames[t][i], np.float64)[:, :3] for i in ids])  # (R, 25, 3)
        gt = np.asarray(gt_joints[t, gt_idx], np.float64)                                  # (G, 25, 3)
        if len(gt_idx) == 0:
            false_pf += len(ids)
            continue
        d = np.linalg.norm(pred[:, None] - gt[None], axis=3)                                # (R, G, 25)
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(d)
            n = finite.sum(axis=2)
            mean = np.where(n > 0, np.where(finite, d, 0.0).sum(axis=2) / np.maximum(n, 1), np.inf)
        cost = np.where(mean <= match_dist_m, mean, 1e6)
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] < 1e6
        rows, cols = rows[ok], cols[ok]
        false_pf += len(ids) - len(rows)
        missed_pf += len(gt_idx) - len(cols)
        for r, c in zip(rows, cols):
            dr = d[r, c]
            fin = np.isfinite(dr)
            err_sum += float(dr[fin].sum())
            err_n += int(fin.sum())
            g = int(gt_idx[c])
            pid = int(ids[r])
            if g in last_id and last_id[g] != pid:
                switches += 1
            last_id[g] = pid
            matched[g] = pid
    return {
        "mpjpe_mm": 1e3 * err_sum / err_n if err_n else float("nan"),
        "true_person_frames": int(true_pf),
        "false_person_frames": int(false_pf),
        "false_person_frames_pct": 100.0 * false_pf / true_pf if true_pf else 0.0,
        "missed_person_frames": int(missed_pf),
        "identity_switches": int(switches),
        "frames": int(T),
    }
