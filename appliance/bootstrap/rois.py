"""Coarse hand RoIs from 3D body skeletons (paper section "2D Hand Localization").

The hand centre ``O_p`` is extrapolated from the 3D elbow and wrist (world metres):
``O_p = wrist + ROI_FOREARM_EXTENSION (wrist - elbow)``. A sphere of constant radius ``R``
metres around it projects, in view ``c``, to a circle of centre ``o = P_c(O_p)`` px and radius
``r = f_c R / d_c(O_p)`` px (``f_c``: mean focal length px, ``d_c``: depth in front of the
camera, metres), so the RoI follows the hand's image size under perspective. The RoI is the
square of half-size ``r`` around ``o`` (OpenCV pixels, lens distortion applied to the centre).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.geometry import Camera

#: The hand centre lies this fraction of the forearm beyond the wrist (elbow -> wrist).
ROI_FOREARM_EXTENSION = 0.3
#: Sphere radius R (metres) of the paper's implementation details.
DEFAULT_RADIUS_M = 0.15
LEFT, RIGHT = 0, 1
#: BODY25 (elbow, wrist) of the left and right arm.
_ARMS = ((6, 7), (3, 4))


@dataclass
class HandRoi:
    """A coarse, skeleton-guided hand RoI in one view (pixels).

    Attributes:
        person: id of the skeleton the RoI comes from.
        side: chirality the skeleton assigns (0 left, 1 right).
        center: (2,) px; radius: half-size of the square RoI in px.
    """

    person: int
    side: int
    center: np.ndarray
    radius: float

    @property
    def box(self) -> np.ndarray:
        """(4,) x0, y0, x1, y1 px of the RoI square."""
        return np.concatenate([self.center - self.radius, self.center + self.radius])


def roi_from_arm(camera: Camera, elbow: np.ndarray, wrist: np.ndarray, radius_m: float = DEFAULT_RADIUS_M):
    """Coarse RoI (center px (2,), radius px) of the hand beyond ``wrist`` (world metres).

    None when the hand centre is behind the camera.
    """
    center3 = np.asarray(wrist, float) + ROI_FOREARM_EXTENSION * (np.asarray(wrist, float) - np.asarray(elbow, float))
    uv, z = camera.project(center3[None], return_depth=True)
    if not np.isfinite(uv).all() or z[0] <= 1e-3:
        return None
    f_px = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    return uv[0], float(f_px * radius_m / z[0])


def hand_rois_for_view(camera: Camera, joints_body25: np.ndarray, person_ids, radius_m: float = DEFAULT_RADIUS_M
                       ) -> list[HandRoi]:
    """Coarse RoIs (left, then right, per person) of one view from BODY25 skeletons.

    ``joints_body25``: (P, 25, >=3) world metres (NaN = missing); RoIs entirely outside
    the image or from missing arm joints are left out. Same result as :func:`roi_from_arm`
    per arm.
    """
    j = np.asarray(joints_body25, dtype=np.float64)
    if len(j) == 0:
        return []
    elbows = j[:, [_ARMS[LEFT][0], _ARMS[RIGHT][0]], :3]   # (P, 2, 3): left, right
    wrists = j[:, [_ARMS[LEFT][1], _ARMS[RIGHT][1]], :3]
    centers = wrists + ROI_FOREARM_EXTENSION * (wrists - elbows)
    uv, z = camera.project(centers, return_depth=True)
    f_px = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    rois = []
    for k, pid in enumerate(person_ids):
        for side in (LEFT, RIGHT):
            c = uv[k, side]
            if not (np.isfinite(centers[k, side]).all() and np.isfinite(c).all()) or z[k, side] <= 1e-3:
                continue
            rad = float(f_px * radius_m / z[k, side])
            if c[0] + rad < 0 or c[1] + rad < 0 or c[0] - rad > camera.width - 1 or c[1] - rad > camera.height - 1:
                continue
            rois.append(HandRoi(person=int(pid), side=side, center=c.copy(), radius=rad))
    return rois


def wrist_index(side: int) -> int:
    """BODY25 index of the wrist of ``side`` (0 left, 1 right)."""
    return _ARMS[side][1]
