"""Two-stage total fitting (the paper's third stage): tracked 3D skeletons, associated 2D hand
keypoints and face landmarks in, SMPL-X-layout parameters per person out.

- :mod:`~appliance.fitting.layout`: the SMPL-X-layout parameters and their anny bones
- :mod:`~appliance.fitting.kinematics`: forward kinematics, landmarks, analytic Jacobians
- :mod:`~appliance.fitting.shape`: shape from skeleton bone lengths
- :mod:`~appliance.fitting.fitter`: :class:`TotalFitter` (stage 1 + stage 2, Levenberg-Marquardt)
- :mod:`~appliance.fitting.stream`, :mod:`~appliance.fitting.posing`: the ``smplx`` stream
  record and posing a model from it (what a client does)
"""

from appliance.fitting.config import FittingConfig
from appliance.fitting.fitter import TotalFitter
from appliance.fitting.observations import FaceView, FitResult, HandObservation, HandView, PersonObservation

__all__ = ["FittingConfig", "TotalFitter", "PersonObservation", "HandObservation", "HandView", "FaceView", "FitResult"]
