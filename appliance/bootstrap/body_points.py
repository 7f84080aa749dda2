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
    for k, pid in enumerate(person_ids):
        for jj, j in enumerate(joints):
            cand = np.asarray(candidates[jj], float).reshape(-1, 3)
            owner = np.asarray(owners[jj]).reshape(-1)
            mine = np.nonzero(owner == pid)[0] if len(owner) == len(cand) else np.zeros(0, np.int64)
            if len(mine):
                out[(int(pid), j)] = cand[mine[np.argmax(cand[mine, 2])], :2].copy()
                continue
            X = joints3d[k, j, :3] if len(joints3d) else np.full(3, np.nan)
            if np.isfinite(X).all():
                uv, z = camera.project(X[None], return_depth=True)
                if z[0] > 1e-3 and np.isfinite(uv).all():
                    out[(int(pid), j)] = uv[0]
    return out
