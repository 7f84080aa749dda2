"""Fitting inputs made straight from a simulated dataset's ground truth (no detector, no association).

For the fitting benchmark and tests: per frame and present person, the BODY25 skeleton
(ground truth + Gaussian noise ``body_noise_m``, confidence 1), every view's 21 hand
keypoints and 68 face landmarks where the depth buffer saw them (projected ground truth +
``pixel_noise_px``; score 1, 0 for hidden points), the hand pose regression (ground truth +
``pose_noise_rad``) and association scores zeta = xi = 1. Track id = person id. Units as the
fitter's inputs (metres, pixels of each camera).
"""

from __future__ import annotations

import numpy as np

from appliance.fitting.observations import FaceView, HandObservation, HandView, PersonObservation


def observations_from_groundtruth(ds, frame: int, rng: np.random.Generator | None = None,
                                  body_noise_m: float = 0.0, pixel_noise_px: float = 0.0,
                                  pose_noise_rad: float = 0.0, min_visible: int = 4) -> list[PersonObservation]:
    """PersonObservations of ``frame`` of a :class:`appliance.sim.export.SimDataset`."""
    rng = rng or np.random.default_rng(0)
    gt, vis = ds.groundtruth, ds.visibility
    out = []
    for k in np.nonzero(gt["present"][frame])[0]:
        joints = np.ones((25, 4))
        joints[:, :3] = gt["joints_body25"][frame, k] + rng.normal(0, body_noise_m, (25, 3)) * (body_noise_m > 0)
        obs = PersonObservation(int(gt["person_ids"][k]), joints)
        for s, side in enumerate(("left", "right")):
            views = []
            for v, cam in enumerate(ds.cameras):
                seen = vis["hands"][frame, v, k, s]
                if seen.sum() < min_visible:
                    continue
                uv = cam.project(gt["hands"][frame, k, s]) + rng.normal(0, pixel_noise_px, (21, 2)) * (pixel_noise_px > 0)
                views.append(HandView(v, np.concatenate([uv, seen[:, None].astype(float)], 1)))
            reg = gt["hand_pose"][frame, k, s].astype(np.float64)
            reg = reg + rng.normal(0, pose_noise_rad, reg.shape) * (pose_noise_rad > 0)
            obs.hands[side] = HandObservation(side, views, reg)
        for v, cam in enumerate(ds.cameras):
            seen = vis["face"][frame, v, k]
            if seen.sum() < 20:
                continue
            uv = cam.project(gt["face68"][frame, k]) + rng.normal(0, pixel_noise_px, (68, 2)) * (pixel_noise_px > 0)
            obs.face.append(FaceView(v, np.concatenate([uv, seen[:, None].astype(float)], 1)))
        out.append(obs)
    return out
