"""Head rules: how the PCP evaluation makes a predicted head (bottom, top) from BODY25 joints.

A Shelf-layout ground truth has a head part (bottom of head -> top of head) that BODY25 has
no joints for, so the evaluation synthesises it from the predicted face and shoulder joints.
What the two head points mean depends on who annotated the ground truth, so the rule is
per dataset family:

- ``"4da"``: the 4D Association authors' rule, tuned for Shelf's annotations (bottom halfway
  between the shoulder and ear centres, top 0.125 m forward + 0.145 m up;
  :func:`appliance.evaluation.shelf_pcp._head_joints`). Used for Shelf and for any dataset
  that was not written by ``appliance sim``.
- ``"studio"``: datasets written by ``appliance sim`` (their ``gt.txt`` holds the anatomical
  head: bottom = top of the neck, the anny ``head`` joint; top = the crown). Same form of
  rule -- each head point is a fixed linear combination of directions of a head-local frame
  -- with constants fitted once on the simulator's *ground-truth* BODY25 -> ground-truth head
  pairs (never on predictions): :data:`STUDIO_HEAD_BOTTOM`, :data:`STUDIO_HEAD_TOP`.

The head-local frame (:func:`head_frame`), all in world metres (z up), from BODY25 joints:

    o  origin: the ear centre (fallbacks: one ear, the eye centre, the nose; as the 4DA rule)
    l  unit left: left ear - right ear (fallbacks: the eyes, the shoulders)
    f  unit forward: nose - o, made perpendicular to l (fallback: the 4DA facing direction,
       cross(neck - pelvis, right shoulder - left shoulder))
    h  unit head-up: f x l
    z  world up (0, 0, 1)
    n  neck - o (a vector in metres, not normalised; fallback: shoulder centre - o)

and a head point is ``o + c_f f + c_l l + c_h h + c_z z + c_n n`` with the 5 coefficients
``(c_f, c_l, c_h, c_z, c_n)`` (metres for the unit directions, unitless for ``n``).

Refit (prints the constants to paste here and the residuals; JSON with ``--json``)::

    appliance sim --scene studio --frames 300 --seed 1 --out /tmp/fit_studio
    appliance sim --scene crowd --frames 300 --seed 1 --out /tmp/fit_crowd
    appliance eval fit-head-rule --data /tmp/fit_studio --data /tmp/fit_crowd

(:func:`fit_head_rule` on the datasets' ``groundtruth.npz`` BODY25 and ``gt.txt`` heads.)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from appliance.errors import DataFormatError
from appliance.skeletons import body25 as B

HEAD_RULES = ("4da", "studio")
_UP = np.array([0.0, 0.0, 1.0])
_I = B.JOINT_INDEX

#: Studio rule, bottom of head (top of the neck): (c_f, c_l, c_h, c_z, c_n), see the module doc.
#: Fitted by ``appliance eval fit-head-rule`` on the ground truth of studio + crowd, seed 1,
#: 300 frames (2400 GT (frame, person) pairs; 8 people; residual mean 2 mm, max 4 mm). Seed 1
#: so that the seed-0 figures in the notes are measured on scenes the fit did not see.
STUDIO_HEAD_BOTTOM: tuple[float, ...] = (-0.0008, 0.0, -0.0156, 0.016, 0.1397)
#: Studio rule, top of head (the crown): (c_f, c_l, c_h, c_z, c_n), fitted as above
#: (residual mean 4 mm, max 11 mm).
STUDIO_HEAD_TOP: tuple[float, ...] = (-0.0297, -0.0, 0.0788, -0.0726, -0.6979)


def _first_finite(*points: np.ndarray) -> np.ndarray:
    for p in points:
        if np.all(np.isfinite(p)):
            return p
    return np.full(3, np.nan)


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v)) if np.all(np.isfinite(v)) else 0.0
    return v / n if n > 1e-9 else None


def head_frame(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Head-local frame of one BODY25 skeleton (25, >=3; metres, world z up; NaN = missing).

    Returns ``(origin (3,), basis (5, 3))`` with basis rows ``f, l, h, z, n`` (module doc);
    all NaN when the head cannot be placed (no ear, eye or nose, or no direction).
    """
    j = np.asarray(joints, dtype=np.float64)[:, :3]
    nan = (np.full(3, np.nan), np.full((5, 3), np.nan))
    sr, sl = j[_I["r_shoulder"]], j[_I["l_shoulder"]]
    origin = _first_finite(
        0.5 * (j[_I["r_ear"]] + j[_I["l_ear"]]), j[_I["r_ear"]], j[_I["l_ear"]],
        0.5 * (j[_I["r_eye"]] + j[_I["l_eye"]]), j[_I["nose"]],
    )
    if not np.all(np.isfinite(origin)):
        return nan
    left = None
    for a, b in (("l_ear", "r_ear"), ("l_eye", "r_eye"), ("l_shoulder", "r_shoulder")):
        left = _unit(j[_I[a]] - j[_I[b]])
        if left is not None:
            break
    if left is None:
        return nan
    forward = None
    nose = j[_I["nose"]]
    if np.all(np.isfinite(nose)):
        v = nose - origin
        forward = _unit(v - np.dot(v, left) * left)
    if forward is None:
        pelvis = _first_finite(0.5 * (j[_I["r_hip"]] + j[_I["l_hip"]]), j[_I["mid_hip"]])
        neck = _first_finite(j[_I["neck"]], 0.5 * (sr + sl))
        v = np.cross(neck - pelvis, sr - sl)
        forward = _unit(v - np.dot(v, left) * left) if np.all(np.isfinite(v)) else None
    if forward is None:
        return nan
    head_up = np.cross(forward, left)
    neck = _first_finite(j[_I["neck"]], 0.5 * (sr + sl))
    if not np.all(np.isfinite(neck)):
        return nan
    return origin, np.stack([forward, left, head_up, _UP, neck - origin])


def studio_head_joints(joints: np.ndarray, bottom: tuple[float, ...] = STUDIO_HEAD_BOTTOM,
                       top: tuple[float, ...] = STUDIO_HEAD_TOP) -> tuple[np.ndarray, np.ndarray]:
    """Bottom and top of the head (each (3,), world metres) by the studio rule; NaN if unplaceable."""
    origin, basis = head_frame(joints)
    return origin + np.asarray(bottom) @ basis, origin + np.asarray(top) @ basis


def is_sim_dataset(data_dir: str | Path) -> bool:
    """True when ``data_dir/scene.json`` says the dataset was written by ``appliance sim``
    (a JSON object with ``scene``, ``format_version`` and the ``sim`` settings table)."""
    path = Path(data_dir) / "scene.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and "scene" in info and "format_version" in info and isinstance(info.get("sim"), dict)


def choose_head_rule(data_dir: str | Path, requested: str = "auto") -> str:
    """``requested`` if it names a rule, else (``"auto"``) ``"studio"`` for an ``appliance sim``
    dataset and ``"4da"`` for everything else (Shelf included)."""
    if requested in HEAD_RULES:
        return requested
    if requested != "auto":
        raise ValueError(f"unknown head rule {requested!r} (auto, {', '.join(HEAD_RULES)})")
    return "studio" if is_sim_dataset(data_dir) else "4da"


def head_pairs(data_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth BODY25 (N, 25, 3) and ground-truth heads (N, 2, 3) [bottom, top] of every
    present (frame, person) of an ``appliance sim`` dataset (``groundtruth.npz`` + ``gt.txt``)."""
    from appliance.datasets.groundtruth import read_skeleton_file

    data_dir = Path(data_dir)
    npz_path = data_dir / "groundtruth.npz"
    try:
        gt_npz = np.load(npz_path)
        ids = [int(i) for i in gt_npz["person_ids"]]
        present = gt_npz["present"]
        b25 = gt_npz["joints_body25"].astype(np.float64)
    except (OSError, KeyError, ValueError) as exc:
        raise DataFormatError(f"{npz_path}: cannot read person_ids / present / joints_body25 ({exc})") from exc
    _, gt = read_skeleton_file(data_dir / "gt.txt")
    joints, heads = [], []
    for t, frame in enumerate(gt[: len(present)]):
        for p, pid in enumerate(ids):
            if present[t, p] and pid in frame:
                joints.append(b25[t, p])
                heads.append(np.asarray(frame[pid], dtype=np.float64)[12:14, :3])
    if not joints:
        raise DataFormatError(f"{data_dir}: no person present in both groundtruth.npz and gt.txt")
    return np.stack(joints), np.stack(heads)


def fit_head_rule(joints: np.ndarray, heads: np.ndarray) -> dict:
    """Least-squares constants of the studio rule from GT BODY25 (N, 25, 3) -> GT heads (N, 2, 3).

    Returns ``{"bottom": (5 floats), "top": (5 floats), "samples": N, "residual_m": {...}}``
    (residuals: mean / 95th percentile / max distance of the refitted points, metres).
    """
    frames = [head_frame(j) for j in joints]
    ok = np.array([np.all(np.isfinite(b)) for _, b in frames])
    origins = np.stack([o for (o, _), k in zip(frames, ok) if k])
    bases = np.stack([b for (_, b), k in zip(frames, ok) if k])          # (M, 5, 3)
    design = bases.transpose(0, 2, 1).reshape(-1, 5)                      # (3M, 5)
    out: dict = {"samples": int(ok.sum())}
    residual = {}
    for k, name in enumerate(("bottom", "top")):
        target = (heads[ok, k] - origins).reshape(-1)
        coef, *_ = np.linalg.lstsq(design, target, rcond=None)
        coef = tuple(float(round(c, 4)) for c in coef)
        pred = origins + np.einsum("c,mcd->md", np.asarray(coef), bases)
        err = np.linalg.norm(pred - heads[ok, k], axis=1)
        out[name] = coef
        residual[name] = {"mean": float(err.mean()), "p95": float(np.percentile(err, 95)), "max": float(err.max())}
    out["residual_m"] = residual
    return out
