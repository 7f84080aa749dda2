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


class _SquareRoi:
    """Methods of a square RoI of half-size ``radius`` px around ``center`` px."""

    center: np.ndarray
    radius: float

    @property
    def box(self) -> np.ndarray:
        """(4,) x0, y0, x1, y1 px of the RoI square."""
        return np.concatenate([self.center - self.radius, self.center + self.radius])

    def fraction_inside(self, box: np.ndarray) -> float:
        """Fraction of ``box``'s (x0, y0, x1, y1 px) area that lies inside the RoI square."""
        r0, r1 = self.center - self.radius, self.center + self.radius
        w = max(0.0, min(box[2], r1[0]) - max(box[0], r0[0]))
        h = max(0.0, min(box[3], r1[1]) - max(box[1], r0[1]))
        return float(w * h / max((box[2] - box[0]) * (box[3] - box[1]), 1e-9))


def _square_in_image(center: np.ndarray, radius: float, camera: Camera) -> bool:
    """Whether a square RoI overlaps the image at all."""
    return not (center[0] + radius < 0 or center[1] + radius < 0 or center[0] - radius > camera.width - 1
                or center[1] - radius > camera.height - 1)


@dataclass
class HandRoi(_SquareRoi):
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


def project_sphere(camera: Camera, center3: np.ndarray, radius_m: float):
    """Circle (center px (2,), radius px) of a sphere of ``radius_m`` metres around ``center3``
    (world metres) in ``camera``; None when the centre is behind the camera."""
    uv, z = camera.project(np.asarray(center3, float).reshape(1, 3), return_depth=True)
    if not np.isfinite(uv).all() or z[0] <= 1e-3:
        return None
    f_px = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    return uv[0], float(f_px * radius_m / z[0])


def roi_from_arm(camera: Camera, elbow: np.ndarray, wrist: np.ndarray, radius_m: float = DEFAULT_RADIUS_M):
    """Coarse RoI (center px (2,), radius px) of the hand beyond ``wrist`` (world metres).

    None when the hand centre is behind the camera.
    """
    center3 = np.asarray(wrist, float) + ROI_FOREARM_EXTENSION * (np.asarray(wrist, float) - np.asarray(elbow, float))
    return project_sphere(camera, center3, radius_m)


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
            if not _square_in_image(c, rad, camera):
                continue
            rois.append(HandRoi(person=int(pid), side=side, center=c.copy(), radius=rad))
    return rois


#: BODY25 joints whose mean is the head centre of a face RoI: nose, eyes, ears.
HEAD_JOINTS = (0, 15, 16, 17, 18)
#: Sphere radius (metres) of a face RoI around the head centre.
DEFAULT_FACE_RADIUS_M = 0.15


@dataclass
class FaceRoi(_SquareRoi):
    """A coarse, skeleton-guided face RoI in one view: square of half-size ``radius`` px
    around ``center`` px, of the skeleton ``person``."""

    person: int
    center: np.ndarray
    radius: float


def face_rois_for_view(camera: Camera, joints_body25: np.ndarray, person_ids,
                       radius_m: float = DEFAULT_FACE_RADIUS_M) -> list[FaceRoi]:
    """Face RoIs of one view: the projected sphere around the mean of each skeleton's head
    joints (nose, eyes, ears; those present). Skeletons without head joints, heads behind the
    camera and RoIs entirely outside the image are left out."""
    out = []
    j = np.asarray(joints_body25, dtype=np.float64).reshape(-1, 25, np.shape(joints_body25)[-1] if len(joints_body25) else 3)
    for k, pid in enumerate(person_ids):
        head = j[k, list(HEAD_JOINTS), :3]
        head = head[np.isfinite(head).all(axis=1)]
        if not len(head):
            continue
        circle = project_sphere(camera, head.mean(axis=0), radius_m)
        if circle is None:
            continue
        c, rad = circle
        if not _square_in_image(c, rad, camera):
            continue
        out.append(FaceRoi(person=int(pid), center=c, radius=rad))
    return out


def wrist_index(side: int) -> int:
    """BODY25 index of the wrist of ``side`` (0 left, 1 right)."""
    return _ARMS[side][1]
