"""2D body keypoints of tracked people in one view, for the cross-scale consistency scores.

The paper's ``S^b``: for a person and a BODY25 joint, the 2D detection the association
assigned to that person (the highest-scoring one if several), else the projection of the
person's triangulated 3D joint (pixels; NaN/absent when neither exists).
"""

from __future__ import annotations

import numpy as np


def body_points_2d(camera, person_ids, joints3d: np.ndarray, joints: tuple[int, ...], candidates, owners
                   ) -> dict[tuple[int, int], np.ndarray]:
    """(person id, BODY25 joint) -> (2,) px for the given ``joints`` of every person.

    Args:
        camera: the view's :class:`~appliance.geometry.Camera`.
        person_ids: (P,) track ids; joints3d: (P, 25, >=3) world metres (NaN = missing).
        joints: BODY25 indices wanted.
        candidates: per entry of ``joints``, (n, 3) x px, y px, score of the view's detections.
        owners: per entry of ``joints``, (n,) person id of each candidate (-1: unassigned).
    """
    out: dict[tuple[int, int], np.ndarray] = {}
    joints3d = np.asarray(joints3d, float)
    P, J = len(person_ids), len(joints)
    # every person's wanted joints projected at once (used where no detection is theirs)
    seen = np.zeros((P, J), dtype=bool)
    uv = np.zeros((P, J, 2))
    if P and J and len(joints3d):
        X = joints3d[:, list(joints), :3]
        finite = np.isfinite(X).all(-1)
        pix, z = camera.project(np.where(finite[..., None], X, 0.0).reshape(-1, 3), return_depth=True)
        uv = pix.reshape(P, J, 2)
        seen = finite & (z.reshape(P, J) > 1e-3) & np.isfinite(uv).all(-1)
    cands = [np.asarray(c, float).reshape(-1, 3) for c in candidates]
    owns = [np.asarray(o).reshape(-1) for o in owners]
    for k, pid in enumerate(person_ids):
        for jj, j in enumerate(joints):
            cand, owner = cands[jj], owns[jj]
            if len(owner) and len(owner) == len(cand):
                mine = np.nonzero(owner == pid)[0]
                if len(mine):
                    out[(int(pid), j)] = cand[mine[np.argmax(cand[mine, 2])], :2].copy()
                    continue
            if seen[k, jj]:
                out[(int(pid), j)] = uv[k, jj].copy()
    return out
