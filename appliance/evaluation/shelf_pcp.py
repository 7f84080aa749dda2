"""Shelf PCP (percentage of correct parts), the 4D Association authors' protocol and a strict variant.

All positions are metres in the Shelf world frame (z up). See
../shared/datasets/shelf/README.md ("PCP protocol of the 4DA authors").

- Predictions are BODY25 skeletons ``(25, >=3)`` per person (NaN = missing joint); they are
  converted to the 15-joint Shelf layout by :func:`body25_to_shelf`. The SKEL19 output of
  the public C++ release converts with :func:`skel19_to_shelf`.
- Matching: per frame, one Hungarian assignment between all predictions and all GT people
  present, cost = sum of the 15 per-joint distances (a missing predicted joint counts 1 m).
- A part is correct when ``|pa - ga| + |pb - gb| < |ga - gb|`` (averaged-endpoint PCP).
- ``protocol="4da"`` (lenient): a GT person left without a prediction drops out of the
  denominator. ``pcp_strict``: such a GT person scores 0 on all 10 parts of that frame.
- The predicted head part comes from a head rule: the 4DA authors' (default, Shelf) or, for
  datasets written by ``appliance sim``, the studio rule fitted on the simulator's ground
  truth (``head_rule="studio"``; appliance.evaluation.head_rules).
- Scores are per actor (GT ids 0, 1, 2 = Actors 1, 2, 3), in percent, plus their mean.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from appliance.errors import DataFormatError
from appliance.skeletons import body25 as B
from appliance.skeletons import shelf as S

#: SKEL19 joint for Shelf joints 0-11 (limbs) and the SKEL19 pelvis / neck / shoulders / ears.
_SKEL19_LIMBS = (13, 7, 2, 3, 8, 14, 15, 11, 5, 6, 12, 16)
_UP = np.array([0.0, 0.0, 1.0])
#: Distance (metres) counted in the matching cost for a predicted joint that is missing
#: (NaN). The C++ outputs never miss joints; 1 m keeps a prediction with a few missing
#: joints preferred over a wrong person and over a fragment with most joints missing.
_MISSING_COST = 1.0


def _head_joints(shoulder_r, shoulder_l, ear_c, neck, pelvis):
    """Bottom and top of the head (the 4DA rule), each (3,)."""
    shoulder_c = 0.5 * (shoulder_r + shoulder_l)
    bottom = 0.5 * (shoulder_c + ear_c)
    face = np.cross(neck - pelvis, shoulder_r - shoulder_l)
    norm = np.linalg.norm(face)
    face = face / norm if norm > 1e-9 else np.full(3, np.nan)
    return bottom, bottom + 0.125 * face + 0.145 * _UP


def skel19_to_shelf(skel: np.ndarray) -> np.ndarray:
    """SKEL19 joints (19, >=3) -> Shelf 15 joints (15, 3), exactly as the C++ evaluation."""
    j = np.asarray(skel, dtype=np.float64)[:, :3]
    out = np.empty((15, 3))
    out[:12] = j[list(_SKEL19_LIMBS)]
    out[14] = j[0]
    out[12], out[13] = _head_joints(j[5], j[6], 0.5 * (j[9] + j[10]), j[1], j[0])
    return out


def _first_finite(*points: np.ndarray) -> np.ndarray:
    for p in points:
        if np.all(np.isfinite(p)):
            return p
    return np.full(3, np.nan)


def body25_to_shelf(joints: np.ndarray, head_rule: str = "4da") -> np.ndarray:
    """BODY25 joints (25, >=3; NaN = missing) -> Shelf 15 joints (15, 3).

    ``head_rule`` picks how the head part is made (appliance.evaluation.head_rules):
    ``"4da"`` (default; described below) or ``"studio"`` (datasets of ``appliance sim``:
    :func:`~appliance.evaluation.head_rules.studio_head_joints`; limbs and pelvis as below).

    The 4DA rule with the BODY25 joints that play the SKEL19 roles: pelvis = hip midpoint
    (else ``mid_hip``), neck = ``neck``, ear centre = mean of the ears. Fallbacks for missing
    joints: one ear alone, else the eye centre, else the nose stands in for the ear centre;
    a missing neck is replaced by the shoulder centre. Missing limb joints stay NaN.
    """
    j = np.asarray(joints, dtype=np.float64)[:, :3]
    idx = B.JOINT_INDEX
    out = np.full((15, 3), np.nan)
    out[:12] = j[list(S.LIMB_FROM_BODY25)]
    pelvis = _first_finite(0.5 * (j[idx["r_hip"]] + j[idx["l_hip"]]), j[idx["mid_hip"]])
    out[14] = pelvis
    if head_rule == "studio":
        from appliance.evaluation.head_rules import studio_head_joints

        out[12], out[13] = studio_head_joints(j)
        return out
    if head_rule != "4da":
        raise ValueError(f"unknown head rule {head_rule!r} ('4da' or 'studio')")
    sr, sl = j[idx["r_shoulder"]], j[idx["l_shoulder"]]
    ear_c = _first_finite(
        0.5 * (j[idx["r_ear"]] + j[idx["l_ear"]]), j[idx["r_ear"]], j[idx["l_ear"]],
        0.5 * (j[idx["r_eye"]] + j[idx["l_eye"]]), j[idx["nose"]],
    )
    neck = _first_finite(j[idx["neck"]], 0.5 * (sr + sl))
    out[12], out[13] = _head_joints(sr, sl, ear_c, neck, pelvis)
    return out


def _part_correct(pred15: np.ndarray, gt15: np.ndarray) -> np.ndarray:
    """(10,) bool: averaged-endpoint PCP per part; NaN prediction endpoints are wrong."""
    parts = np.asarray(S.PCP_PARTS)
    a, b = parts[:, 0], parts[:, 1]
    da = np.linalg.norm(pred15[a] - gt15[a], axis=1)
    db = np.linalg.norm(pred15[b] - gt15[b], axis=1)
    length = np.linalg.norm(gt15[a] - gt15[b], axis=1)
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(da + db, nan=np.inf) < length


def evaluate_pcp_shelf15(pred_frames: list[list[np.ndarray]], gt_frames: list[dict[int, np.ndarray]],
                         actors: tuple[int, ...] = (0, 1, 2)) -> dict:
    """PCP of predictions already in the Shelf 15-joint layout (list per frame of (15, 3))."""
    if len(pred_frames) < len(gt_frames):
        pred_frames = list(pred_frames) + [[] for _ in range(len(gt_frames) - len(pred_frames))]
    correct = {a: np.zeros(10) for a in actors}
    scored = {a: 0 for a in actors}      # lenient denominator (matched frames)
    present = {a: 0 for a in actors}     # strict denominator (frames with the GT person)
    per_part = {a: np.zeros(10) for a in actors}
    missed = {a: {pn: [] for pn in S.PCP_PART_NAMES} for a in actors}   # frames of each wrong part
    for t, (preds, gts) in enumerate(zip(pred_frames, gt_frames)):
        gt_ids = sorted(gts)
        for gid in gt_ids:
            if gid in present:
                present[gid] += 1
        if not gt_ids or not preds:
            continue
        gt15 = [np.asarray(gts[g], dtype=np.float64)[:, :3] for g in gt_ids]
        cost = np.empty((len(preds), len(gt_ids)))
        for i, p in enumerate(preds):
            for k, g in enumerate(gt15):
                d = np.linalg.norm(p - g, axis=1)
                cost[i, k] = np.nan_to_num(d, nan=_MISSING_COST).sum()
        rows, cols = linear_sum_assignment(cost)
        for i, k in zip(rows, cols):
            gid = gt_ids[k]
            if gid not in correct:
                continue
            ok = _part_correct(preds[i], gt15[k])
            correct[gid] += ok
            per_part[gid] += ok
            scored[gid] += 1
            for i_part in np.flatnonzero(~ok):
                missed[gid][S.PCP_PART_NAMES[i_part]].append(t)

    def pct(num: float, den: int) -> float:
        return float(100.0 * num / den) if den else float("nan")

    names = [f"actor{a + 1}" for a in actors]
    lenient = {n: pct(correct[a].sum(), 10 * scored[a]) for n, a in zip(names, actors)}
    strict = {n: pct(correct[a].sum(), 10 * present[a]) for n, a in zip(names, actors)}
    lenient["average"] = float(np.nanmean([lenient[n] for n in names]))
    strict["average"] = float(np.nanmean([strict[n] for n in names]))
    parts = {
        n: {pn: pct(per_part[a][i], scored[a]) for i, pn in enumerate(S.PCP_PART_NAMES)}
        for n, a in zip(names, actors)
    }
    return {
        "pcp": lenient,
        "pcp_strict": strict,
        "frames_scored": {n: scored[a] for n, a in zip(names, actors)},
        "frames_present": {n: present[a] for n, a in zip(names, actors)},
        "pcp_parts": parts,
        # per actor, per part: the frames (0-based) where the matched prediction got it wrong
        "missed_parts": {n: {pn: f for pn, f in missed[a].items() if f} for n, a in zip(names, actors)},
    }


def scored_actors(gt_frames: list[dict[int, np.ndarray]], which: str) -> tuple[int, ...]:
    """GT ids to score: ``"shelf"`` -> (0, 1, 2) (Actors 1-3 of the Shelf protocol), ``"all"`` ->
    every id in ``gt_frames`` (e.g. the six people of the simulated crowd)."""
    if which == "shelf":
        return (0, 1, 2)
    if which == "all":
        return tuple(sorted({g for frame in gt_frames for g in frame}))
    raise ValueError(f"unknown actor set {which!r} (shelf or all)")


def evaluate_pcp(pred_frames: list[dict[int, np.ndarray]], gt_frames: list[dict[int, np.ndarray]],
                 protocol: str = "4da", head_rule: str = "4da", actors: tuple[int, ...] = (0, 1, 2)) -> dict:
    """Shelf PCP of BODY25 predictions.

    Args:
        pred_frames: per frame, person id -> (25, >=3) BODY25 joints in metres (NaN = missing).
        gt_frames: per frame, GT id -> (15, 4) Shelf joints (``read_skeleton_file`` of gt.txt).
        protocol: only ``"4da"`` (the 4D Association authors' protocol) is implemented.
        head_rule: how predicted heads are made, ``"4da"`` (Shelf) or ``"studio"`` (datasets of
            ``appliance sim``); see appliance.evaluation.head_rules (``choose_head_rule``).
        actors: GT ids scored, reported as ``actor<id+1>`` (Shelf: 0-2; the fourth Shelf person,
            id 3, is not part of the protocol). Every GT person takes part in the matching.

    Returns:
        ``{"pcp": {"actor1", "actor2", "actor3", "average"}, "pcp_strict": {...}, ...}`` in percent.
    """
    if protocol != "4da":
        raise ValueError(f"unknown PCP protocol {protocol!r} (only '4da')")
    shelf = [[body25_to_shelf(j, head_rule) for _, j in sorted(frame.items())] for frame in pred_frames]
    return evaluate_pcp_shelf15(shelf, gt_frames, actors=tuple(actors))


def evaluate_pcp_skel19(path: str | Path, gt_frames: list[dict[int, np.ndarray]],
                        actors: tuple[int, ...] = (0, 1, 2)) -> dict:
    """Shelf PCP of a SKEL19 skeleton file in the 4D Association layout (the public C++
    release's ``skel.txt``), scored like :func:`evaluate_pcp` (its head from its own joints,
    :func:`skel19_to_shelf`)."""
    from appliance.datasets.groundtruth import read_skeleton_file

    joints, frames = read_skeleton_file(path)
    if joints != 19:
        raise DataFormatError(f"{path}: {joints} joints per skeleton, a SKEL19 file has 19")
    shelf = [[skel19_to_shelf(np.asarray(p)) for _, p in sorted(frame.items())] for frame in frames]
    return evaluate_pcp_shelf15(shelf, gt_frames, actors=tuple(actors))


def read_replay_jsonl(path: str | Path) -> list[dict[int, np.ndarray]]:
    """Read ``appliance replay`` output (JSONL) into pred_frames for :func:`evaluate_pcp`.

    Line 1: ``{"joint_names": [25 BODY25 names]}``; then one object per frame:
    ``{"frame": k, "people": [{"id": int, "joints": [[x, y, z, conf] or null, ...]}]}``.
    Frames are placed at index ``frame``; missing frames are empty. Null joints become NaN.
    Raises :class:`DataFormatError` naming the file and line on malformed content.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read replay output ({exc.strerror})") from exc
    except UnicodeDecodeError:
        raise DataFormatError(f"{path}: not a text file (expected the JSON lines of appliance replay)") from None
    lines = [(n + 1, s) for n, s in enumerate(lines) if s.strip()]
    if not lines:
        raise DataFormatError(f"{path}: empty replay output")

    def parse(lineno: int, text: str):
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataFormatError(f"{path}:{lineno}: not valid JSON ({exc.msg})") from None

    header = parse(*lines[0])
    names = header.get("joint_names") if isinstance(header, dict) else None
    if not isinstance(names, list) or len(names) != B.NUM_JOINTS:
        raise DataFormatError(f"{path}:{lines[0][0]}: first line must be {{\"joint_names\": [25 BODY25 names]}}")
    order = []
    for n in names:
        if n not in B.JOINT_INDEX:
            raise DataFormatError(f"{path}:{lines[0][0]}: unknown joint name {n!r}")
        order.append(B.JOINT_INDEX[n])
    frames: dict[int, dict[int, np.ndarray]] = {}
    for lineno, text in lines[1:]:
        rec = parse(lineno, text)
        try:
            k = int(rec["frame"])
            people = {}
            for person in rec["people"]:
                joints = np.full((B.NUM_JOINTS, 4), np.nan)
                joints[:, 3] = 0.0
                values = person["joints"]
                if len(values) != B.NUM_JOINTS:
                    raise ValueError(f"person {person.get('id')} has {len(values)} joints, expected 25")
                for src, v in enumerate(values):
                    if v is None:
                        continue
                    v = [float(x) if x is not None else np.nan for x in v]
                    joints[order[src], : len(v[:4])] = v[:4]
                people[int(person["id"])] = joints
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"{path}:{lineno}: malformed frame record ({exc})") from None
        if k < 0:
            raise DataFormatError(f"{path}:{lineno}: negative frame index {k}")
        frames[k] = people
    n = max(frames) + 1 if frames else 0
    return [frames.get(k, {}) for k in range(n)]
