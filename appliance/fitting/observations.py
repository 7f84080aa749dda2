"""What the fitter gets per person and frame (arrays; no bus types).

Pixels are the camera's own (distorted) OpenCV pixels, as detectors report them; the fitter
undistorts them with the calibration. 3D joints are metres in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class HandView:
    """One view of one hand: the kept box's 21 keypoints and its association scores."""

    camera: int
    #: (21, 3) x px, y px, score (OpenPose hand order, appliance.skeletons.hand21)
    keypoints: np.ndarray
    #: cross-modality (zeta) and cross-scale (xi) consistency of the kept box
    zeta: float = 1.0
    xi: float = 1.0
    #: (21, 2) px: the pose regression's 2D joints in this view, when the detector gives them
    joints_2d: np.ndarray | None = None

    @property
    def weight(self) -> float:
        """The paper's per-view weight of the 2D hand term: (zeta + xi) / 2."""
        return 0.5 * (float(self.zeta) + float(self.xi))


@dataclass
class HandObservation:
    side: str  # "left" | "right" (the person's own)
    views: list[HandView] = field(default_factory=list)
    #: (45,) regressed finger rotations (rad; anny local-ref, SMPL-X finger order) of the
    #: view with the highest zeta + xi, when available
    regression: np.ndarray | None = None


@dataclass
class FaceView:
    camera: int
    #: (68, 3) x px, y px, score (iBUG order, appliance.skeletons.face68)
    keypoints: np.ndarray


@dataclass
class PersonObservation:
    """One tracked person of one frame."""

    track_id: int
    #: (25, 4) BODY25 x y z metres + confidence (NaN / 0 when missing)
    joints: np.ndarray
    hands: dict[str, HandObservation] = field(default_factory=dict)
    face: list[FaceView] = field(default_factory=list)


@dataclass
class FitResult:
    """One fitted person: SMPL-X-layout parameters and the joints they give."""

    track_id: int
    #: named parameters (appliance.fitting.layout.ParamLayout.unpack), float64
    params: dict
    #: the backend's shape (anny: phenotype) and whether it is still being estimated
    shape: np.ndarray
    shape_final: bool
    #: per part confidence in [0, 1]: body, left_hand, right_hand, face
    confidence: dict
    #: (55, 3) SMPL-X-layout joints; (25, 3) BODY25; (2, 21, 3) hands [left, right]; (68, 3) face
    joints55: np.ndarray
    body25: np.ndarray
    hands: np.ndarray
    face68: np.ndarray
    #: energy after each stage and iterations used
    energy: dict = field(default_factory=dict)
