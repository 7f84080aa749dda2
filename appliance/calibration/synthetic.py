"""A bundle-adjustment problem with known answer, without images: the charuco scene's board
poses seen by the synthetic rig, corners projected exactly (plus Gaussian pixel noise), and a
perturbed starting point (for ``appliance bench bundle`` and the tests)."""

from __future__ import annotations

import numpy as np

from appliance.calibration.board import BoardSpec
from appliance.calibration.bundle import Observations, RigState, rotation_exp


def synthetic_problem(rig, board: BoardSpec, poses: int = 300, noise_px: float = 0.15, seed: int = 0,
                      perturb: bool = True):
    """``(truth RigState, start RigState, Observations)`` in the frame of camera 0.

    A corner counts as seen when it projects inside the image, in front of the camera, on the
    printed side of the board, no more than 70 degrees off its normal. The start is the truth
    with 1 degree / 2 cm of error per camera and pose, focal lengths off by 2 %, principal
    points by 5 px and no distortion.
    """
    from appliance.sim.charuco import CharucoSceneConfig, board_poses

    rng = np.random.default_rng(seed)
    Rw, tw = board_poses(rig, board, CharucoSceneConfig(frames=poses, seed=seed))
    X = board.corners()
    R0, t0 = rig[0].R, rig[0].t  # reference frame = camera 0
    cam_l, pose_l, X_l, uv_l = [], [], [], []
    for c, cam in enumerate(rig):
        for p in range(poses):
            Xw = X @ Rw[p].T + tw[p]
            uv, z = cam.project(Xw, return_depth=True)
            normal = -Rw[p][:, 2]
            view = cam.center - Xw
            cosang = (view @ normal) / np.linalg.norm(view, axis=1)
            ok = (z > 0.1) & (cosang > np.cos(np.radians(70))) & np.isfinite(uv).all(1)
            ok &= (uv[:, 0] > 0) & (uv[:, 1] > 0) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] < cam.height - 1)
            if ok.sum() < 8:
                continue
            cam_l.append(np.full(ok.sum(), c))
            pose_l.append(np.full(ok.sum(), p))
            X_l.append(X[ok])
            uv_l.append(uv[ok] + rng.normal(scale=noise_px, size=(ok.sum(), 2)))
    obs = Observations(np.concatenate(cam_l), np.concatenate(pose_l), np.concatenate(X_l), np.concatenate(uv_l))
    intr = np.array([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], *c.dist] for c in rig])
    Rc = np.stack([c.R @ R0.T for c in rig])
    tc = np.stack([c.t - c.R @ R0.T @ t0 for c in rig])
    Rp = np.einsum("ij,pjk->pik", R0, Rw)
    tp = tw @ R0.T + t0
    truth = RigState(intr, Rc, tc, Rp, tp)
    start = truth.copy()
    if perturb:
        d = np.radians(1.0)
        start.intr[:, :2] *= 1 + rng.uniform(-0.02, 0.02, size=(len(rig), 1))
        start.intr[:, 2:4] += rng.uniform(-5, 5, size=(len(rig), 2))
        start.intr[:, 4:] = 0.0
        start.Rc[1:] = rotation_exp(rng.normal(scale=d, size=(len(rig) - 1, 3))) @ start.Rc[1:]
        start.tc[1:] += rng.normal(scale=0.02, size=(len(rig) - 1, 3))
        start.Rp = rotation_exp(rng.normal(scale=d, size=(poses, 3))) @ start.Rp
        start.tp += rng.normal(scale=0.02, size=(poses, 3))
    return truth, start, obs
