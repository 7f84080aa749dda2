"""Per-camera reprojection residuals of associated people: is a camera off (bumped, refocused)?

The 4D association tells which 2D detection of each view belongs to which person. For every
frame, person and BODY25 joint seen (assigned a candidate) in at least three views, each such
view is checked *leave one out*: the joint is triangulated (weighted DLT, detection scores)
from the other views only and reprojected into the left-out one; the residual is the pixel
distance to that view's own detection. A camera whose calibration disagrees with the rest
shows large residuals, and it cannot pull the reference points toward itself.

A rig with consistent calibration has similar medians in all cameras (detector noise, a few
pixels); :func:`check_calibration` flags the cameras that stand out (``appliance eval
calibration``).
"""

from __future__ import annotations

import numpy as np


def observations(cameras, frames, config=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame, the associated detections of every (person, joint) seen in >= 3 views:
    ``(P (V, N, 2) pixels, NaN where unseen; W (V, N) detection scores, 0 where unseen)``."""
    from appliance.association import Associator

    assoc = Associator(cameras, config)
    V = len(cameras)
    out = []
    for frame in frames:
        people = assoc.step(frame)
        if not people:
            continue
        assignment = assoc.last_assignment
        pts, wts = [], []
        for p in people:
            for j in range(len(assignment[0])):
                uv = np.full((V, 2), np.nan)
                w = np.zeros(V)
                for v in range(V):
                    mine = np.nonzero(assignment[v][j] == p.id)[0]
                    if len(mine):
                        cand = frame[v].joints[j][mine]
                        best = int(np.argmax(cand[:, 2]))
                        uv[v], w[v] = cand[best, :2], max(float(cand[best, 2]), 1e-3)
                if (w > 0).sum() >= 3:
                    pts.append(uv)
                    wts.append(w)
        if pts:
            out.append((np.stack(pts, axis=1), np.stack(wts, axis=1)))
    return out


def leave_one_out_residuals(cameras, obs, exclude=()) -> dict[str, np.ndarray]:
    """Camera name -> (n, 2) pixel residuals (detection - reprojection): each view's detection
    against the joint triangulated from the *other* views, leaving out also the cameras in
    ``exclude`` (names)."""
    V = len(cameras)
    drop = np.array([c.name in set(exclude) for c in cameras])
    out: dict[str, list[np.ndarray]] = {c.name: [] for c in cameras}
    for P, W in obs:
        for v, cam in enumerate(cameras):
            Wv = W.copy()
            Wv[drop] = 0.0
            Wv[v] = 0.0
            use = (W[v] > 0) & ((Wv > 0).sum(axis=0) >= 2)
            if not use.any():
                continue
            X = cameras.triangulate(P[:, use], Wv[:, use])
            d = P[v, use] - cam.project(X)
            out[cam.name].append(d[np.isfinite(d).all(axis=1)])
    return {k: np.concatenate(x) if x else np.zeros((0, 2)) for k, x in out.items()}


def reprojection_residuals(cameras, frames, config=None) -> dict[str, np.ndarray]:
    """:func:`leave_one_out_residuals` of the :func:`observations` of ``frames``."""
    return leave_one_out_residuals(cameras, observations(cameras, frames, config))


def _bias(res: dict[str, np.ndarray]) -> dict[str, float]:
    """Camera -> length of the per-axis median of its signed residuals (pixels)."""
    return {n: float(np.linalg.norm(np.median(r, axis=0))) for n, r in res.items() if len(r)}


def check_calibration(cameras, frames, config=None, suspect_ratio: float = 2.0, min_bias_px: float = 5.0) -> dict:
    """Find the cameras whose calibration disagrees with the rest.

    Detector noise scatters the residuals around zero; a rotated or shifted camera moves them
    all one way. So the test statistic is each camera's **bias**, the length of the per-axis
    median of its signed leave-one-out residuals. The camera with the largest bias is suspect
    when it exceeds both ``min_bias_px`` and ``suspect_ratio`` x the median of the other
    (unflagged) cameras' biases; it is then left out of the reference triangulations and the
    rest is checked again (while at least three cameras remain), so one bad camera does not
    make its neighbours look bad.

    Returns ``{"cameras": {name: {samples, median_px, p90_px, bias_px}}, "worst", "suspect":
    [...], "suspect_ratio", "min_bias_px"}``: residual sizes of the first pass (all cameras as
    references), ``worst`` = largest bias, ``suspect`` in the order found.
    """
    obs = observations(cameras, frames, config)
    first = leave_one_out_residuals(cameras, obs)
    suspect: list[str] = []
    res = first
    while len(cameras) - len(suspect) >= 3:
        bias = {n: b for n, b in _bias(res).items() if n not in suspect}
        if len(bias) < 2:
            break
        worst = max(bias, key=bias.get)
        others = [b for n, b in bias.items() if n != worst]
        if bias[worst] <= max(min_bias_px, suspect_ratio * float(np.median(others))):
            break
        suspect.append(worst)
        res = leave_one_out_residuals(cameras, obs, exclude=suspect)
    bias = _bias(first)
    cams = {}
    for n, r in first.items():
        d = np.linalg.norm(r, axis=1)
        cams[n] = {"samples": int(len(d)), "median_px": float(np.median(d)) if len(d) else None,
                   "p90_px": float(np.percentile(d, 90)) if len(d) else None, "bias_px": bias.get(n)}
    return {"cameras": cams, "worst": max(bias, key=bias.get) if bias else None, "suspect": suspect,
            "suspect_ratio": suspect_ratio, "min_bias_px": min_bias_px}


def turned_camera(cameras, name: str, degrees: float):
    """A copy of the rig with camera ``name`` turned by ``degrees`` about its own vertical (y)
    axis, centre kept: what a bumped camera looks like (for checking the check)."""
    import dataclasses

    from appliance.geometry import CameraGroup

    if name not in cameras.names:
        raise ValueError(f"no camera named {name!r} (have {cameras.names})")
    a = np.deg2rad(degrees)
    dR = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    out = list(cameras)
    k = cameras.names.index(name)
    out[k] = dataclasses.replace(out[k], R=dR @ out[k].R, t=dR @ out[k].t)
    return CameraGroup(out)
