"""Two-stage total fitting (the paper's third stage): tracked 3D skeletons, associated 2D hand
keypoints and face landmarks in, SMPL-X-layout parameters per person out.

- :mod:`~appliance.fitting.layout`: the SMPL-X-layout parameters and their anny bones
- :mod:`~appliance.fitting.kinematics`: forward kinematics, landmarks, analytic Jacobians
- :mod:`~appliance.fitting.shape`: shape from skeleton bone lengths
- :mod:`~appliance.fitting.fitter`: :class:`TotalFitter` (stage 1 + stage 2, Levenberg-Marquardt)
- :mod:`~appliance.fitting.stream`, :mod:`~appliance.fitting.posing`: the ``smplx`` stream
  record and posing a model from it (what a client does)
"""

#: public name -> submodule; imported on first use (PEP 562), so that a client importing only
#: appliance.fitting.stream (labels) does not load torch and the fitter
_EXPORTS = {
    "FittingConfig": "config", "TotalFitter": "fitter", "PersonObservation": "observations",
    "HandObservation": "observations", "HandView": "observations", "FaceView": "observations",
    "FitResult": "observations",
}

__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"appliance.fitting.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'appliance.fitting' has no attribute {name!r}")
