"""Re-entries: is a person who comes back picked up at once, and under the id they had?

For every appearance of a ground-truth person after an absence (``present`` False, then
True; ``groundtruth.npz`` of ``appliance sim``), with the per-frame matching of
:func:`appliance.evaluation.tracking_metrics.tracking_metrics`:

- ``seen_frame``: the first frame of the appearance in which two views see the person:
  at least ``min_joints`` (the association's ``birth_min_joints``) of the 15 main BODY25
  joints (nose to ankles: :data:`MAIN_JOINTS`; feet and face details alone do not make a
  body) each visible (depth buffer, ``visibility.npz``) and inside the image in two views;
- ``reported_frame``: the first frame from ``seen_frame`` on in which the person is
  matched to a reported skeleton (None: never during the appearance);
- ``missed``: frames from ``seen_frame`` to ``reported_frame`` (the rest of the appearance
  if never reported): 0 means picked up in the frame two views see them;
- ``same_id``: the id reported then is the one the person had before leaving.
"""

from __future__ import annotations

import numpy as np

#: BODY25 joints counted for "two views see the person": nose, neck, shoulders, elbows, wrists,
#: mid hip, hips, knees, ankles (indices 0-14).
MAIN_JOINTS = tuple(range(15))


def two_view_frames(gt_joints: np.ndarray, gt_present: np.ndarray, visible: np.ndarray, cameras,
                    min_joints: int = 6) -> np.ndarray:
    """(T, P) bool: frames in which two views see the person (see the module docstring).

    Args:
        gt_joints: (T, P, 25, 3) ground-truth BODY25 joints (metres, world).
        gt_present: (T, P) bool.
        visible: (T, V, P, 25) bool depth-buffer visibility (``visibility.npz`` ``body``).
        cameras: the rig (CameraGroup, full resolution), views in ``visible``'s order.
        min_joints: joints that must be seen in two views.
    """
    T, P = gt_present.shape
    inside = np.zeros(visible.shape, bool)
    pts = np.asarray(gt_joints, np.float64).reshape(-1, 3)
    for v, cam in enumerate(cameras):
        uv, z = cam.project(pts, return_depth=True)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        inside[:, v] = ok.reshape(T, P, -1)
    views = (visible & inside).sum(axis=1)[..., list(MAIN_JOINTS)]  # (T, P, 15)
    return gt_present & ((views >= 2).sum(axis=2) >= min_joints)


def reentry_figures(matches: list[dict[int, int]], gt_present: np.ndarray, seen2: np.ndarray) -> dict:
    """Per re-entry figures and their totals.

    Args:
        matches: per frame, ground-truth person index -> matched reported id.
        gt_present: (T, P) bool; seen2: (T, P) bool from :func:`two_view_frames`.

    Returns:
        ``{"reentries": [{"person", "back_frame", "seen_frame", "reported_frame", "missed",
        "same_id"}], "count", "missed_total", "missed_max", "new_ids"}`` (``new_ids``: re-entries
        reported under another id than before).
    """
    T = min(len(matches), len(gt_present))
    out = []
    for p in range(gt_present.shape[1]):
        last_id = None
        t = 0
        while t < T:
            if not gt_present[t, p]:
                t += 1
                continue
            end = t
            while end < T and gt_present[end, p]:
                end += 1
            if t > 0 and last_id is not None:  # back after an absence, known before it
                seen = next((k for k in range(t, end) if seen2[k, p]), None)
                rep = next((k for k in range(seen, end) if p in matches[k]), None) if seen is not None else None
                out.append({"person": p, "back_frame": t, "seen_frame": seen, "reported_frame": rep,
                            "missed": (0 if seen is None else (rep if rep is not None else end) - seen),
                            "same_id": None if rep is None else bool(matches[rep][p] == last_id)})
            for k in range(t, end):
                if p in matches[k]:
                    last_id = matches[k][p]
            t = end
    missed = [r["missed"] for r in out]
    return {"reentries": out, "count": len(out), "missed_total": int(sum(missed)),
            "missed_max": int(max(missed)) if missed else 0,
            "new_ids": int(sum(1 for r in out if r["same_id"] is False))}
