"""Scores of fitted people against a simulated dataset's ground truth (``appliance eval sim``).

Inputs are arrays: per frame, the fitted people (track id, BODY25 (25, 3), hands (2, 21, 3)
[left, right], face68 (68, 3), metres, world) and the dataset's ``groundtruth.npz`` /
``visibility.npz`` arrays (appliance.sim.export). Tracks are matched to ground-truth people
per frame by the nearest mid-hip (within ``match_m``).

- MPJPE (mm) per part: body (25 BODY25 joints), head (the 68 face landmarks), left and right
  hand (21 joints each), over the person-frames of matched people.
- Hand reprojection (px): median over views and visible hand keypoints (visibility.npz) of
  the distance between the fitted hand joint and the ground truth, both projected.
- Hand assignment (%): over every (track, side, view) the bootstrap kept, whether the kept
  box's keypoints show that person's hand of that side (nearest projected ground-truth hand).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MID_HIP = 8


@dataclass
class FittedPerson:
    track_id: int
    body25: np.ndarray
    hands: np.ndarray
    face68: np.ndarray


def match_people(frame: int, people: list[FittedPerson], gt: dict, match_m: float = 0.5) -> dict[int, int]:
    """track id -> ground-truth person index (column of the gt arrays) in one frame."""
    g = gt["joints_body25"][frame]
    present = gt["present"][frame]
    pairs = []
    for p in people:
        for k in np.nonzero(present)[0]:
            d = float(np.linalg.norm(g[k, MID_HIP] - p.body25[MID_HIP]))
            if d <= match_m:
                pairs.append((d, p.track_id, int(k)))
    out, used = {}, set()
    for d, tid, k in sorted(pairs):
        if tid not in out and k not in used:
            out[tid] = k
            used.add(k)
    return out


def mpjpe(fits: dict[int, list[FittedPerson]], gt: dict, skip_frames: int = 0) -> dict:
    """{part: mm} and the number of matched person-frames."""
    errs = {"body": [], "head": [], "left_hand": [], "right_hand": []}
    n = 0
    for t, people in sorted(fits.items()):
        if t < skip_frames:
            continue
        match = match_people(t, people, gt)
        for p in people:
            k = match.get(p.track_id)
            if k is None:
                continue
            n += 1
            errs["body"].append(np.linalg.norm(p.body25 - gt["joints_body25"][t, k], axis=1).mean())
            errs["head"].append(np.linalg.norm(p.face68 - gt["face68"][t, k], axis=1).mean())
            errs["left_hand"].append(np.linalg.norm(p.hands[0] - gt["hands"][t, k, 0], axis=1).mean())
            errs["right_hand"].append(np.linalg.norm(p.hands[1] - gt["hands"][t, k, 1], axis=1).mean())
    out = {part: (1000.0 * float(np.mean(v)) if v else float("nan")) for part, v in errs.items()}
    return {"mpjpe_mm": out, "person_frames": n}


def accel_error(fits: dict[int, list[FittedPerson]], gt: dict) -> dict:
    """{part: mm per frame^2}: the mean over joints of |a_fit - a_true|, a = x[t+1] - 2 x[t] +
    x[t-1] (a jitter measure: noise shows as acceleration the true motion does not have), over
    every three consecutive frames in which one track stays matched to one true person; and
    ``accel_true_mm``, the true motion's own mean |a|, for scale."""
    parts = {"body": lambda p: p.body25, "head": lambda p: p.face68, "left_hand": lambda p: p.hands[0],
             "right_hand": lambda p: p.hands[1]}
    truth = {"body": lambda t, k: gt["joints_body25"][t, k], "head": lambda t, k: gt["face68"][t, k],
             "left_hand": lambda t, k: gt["hands"][t, k, 0], "right_hand": lambda t, k: gt["hands"][t, k, 1]}
    tracks: dict[tuple[int, int], dict[int, FittedPerson]] = {}
    for t, people in fits.items():
        match = match_people(t, people, gt)
        for p in people:
            if p.track_id in match:
                tracks.setdefault((p.track_id, match[p.track_id]), {})[t] = p
    errs = {part: [] for part in parts}
    true = {part: [] for part in parts}
    n = 0
    for (_, k), frames in tracks.items():
        for t in frames:
            if t - 1 not in frames or t + 1 not in frames:
                continue
            n += 1
            for part, get in parts.items():
                a = get(frames[t + 1]) - 2 * get(frames[t]) + get(frames[t - 1])
                g = truth[part](t + 1, k) - 2 * truth[part](t, k) + truth[part](t - 1, k)
                e = np.linalg.norm(a - g, axis=1)
                if np.isfinite(e).all():
                    errs[part].append(e.mean())
                    true[part].append(np.linalg.norm(g, axis=1).mean())

    def mm(v):
        return 1000.0 * float(np.mean(v)) if v else float("nan")

    return {"accel_error_mm": {part: mm(v) for part, v in errs.items()},
            "accel_true_mm": {part: mm(v) for part, v in true.items()}, "frame_triples": n}


def hand_reprojection_px(fits: dict[int, list[FittedPerson]], gt: dict, visibility: dict, cameras) -> float:
    """Median 2D error (px) of the fitted hand joints at the visible ground-truth hand keypoints."""
    errs = []
    vis = visibility["hands"]  # (T, V, P, 2, 21)
    for t, people in sorted(fits.items()):
        match = match_people(t, people, gt)
        for p in people:
            k = match.get(p.track_id)
            if k is None:
                continue
            for v, cam in enumerate(cameras):
                seen = vis[t, v, k]  # (2, 21)
                if not seen.any():
                    continue
                uv_fit = cam.project(p.hands)
                uv_gt = cam.project(gt["hands"][t, k])
                d = np.linalg.norm(uv_fit - uv_gt, axis=-1)[seen]
                errs.extend(d[np.isfinite(d)].tolist())
    return float(np.median(errs)) if errs else float("nan")


def hand_assignment_pct(hand_frames: dict[int, list[dict]], fits: dict[int, list[FittedPerson]], gt: dict,
                        cameras) -> tuple[float, int]:
    """(% correct, kept (track, side, view) entries) of the bootstrap's hand assignment.

    ``hand_frames``: frame -> the ``hands`` list of its hand_associations message (dicts with
    ``id``, ``side``, ``views`` of {``camera``, ``keypoints`` (21, 3)})."""
    names = [c.name for c in cameras]
    correct = total = 0
    for t, hands in sorted(hand_frames.items()):
        match = match_people(t, fits.get(t, []), gt)
        present = np.nonzero(gt["present"][t])[0]
        for h in hands:
            k = match.get(int(h["id"]))
            side = 0 if h["side"] == "left" else 1
            for view in h["views"]:
                if view["camera"] not in names:
                    continue
                cam = cameras[names.index(view["camera"])]
                kp = np.asarray(view["keypoints"], dtype=np.float64)
                ok = kp[:, 2] > 0
                if not ok.any():
                    continue
                best, best_d = None, np.inf
                for q in present:
                    for s in (0, 1):
                        uv = cam.project(gt["hands"][t, q, s])
                        d = float(np.nanmean(np.linalg.norm(uv[ok] - kp[ok, :2], axis=1)))
                        if d < best_d:
                            best, best_d = (int(q), s), d
                total += 1
                correct += int(k is not None and best == (k, side))
    return (100.0 * correct / total if total else float("nan")), total
