"""Settings of the two-stage fitting (the ``[fitting]`` table; defaults in configs/fitting.toml).

Weights are the paper's (section "Two-stage Parametric Fitting" and "Implementation"):
lambda_b3d = 10, lambda_h2d = 1e-4, lambda_f2d = 3e-4, lambda_pri = lambda_theta_h = 0.01,
lambda_beta = lambda_eps = 0.01. Units: the 3D term is in metres^2 per joint, the 2D terms
in pixels^2 per keypoint and view (ideal pinhole pixels of each camera), rotations in radians.

The pose prior is free (the paper's VPoser has a non-commercial licence): a zero-mean
Gaussian on every body joint's axis-angle (E_pri = sum_j |theta_j|^2 / sigma_j^2 with
``prior_sigma_rad``, the collars ``collar_sigma_rad``), the hand prior E_theta,h keeps the
finger rotations near the stage-1 pose regression (keypoints-only mode: near the rest hand),
E_eps = |expression|^2, E_beta = |shape - 0.5|^2 on anny's [0, 1] phenotype, and a
temporal term lambda_temporal |x_t - x_{t-1}|^2 on every parameter (warm start and damping).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from appliance.errors import ConfigError

MODES = ("two_stage", "regression_only", "keypoints_only")


@dataclass(frozen=True)
class FittingConfig:
    #: paper weights (see module docstring)
    lambda_b3d: float = 10.0
    lambda_h2d: float = 1e-4
    lambda_f2d: float = 3e-4
    lambda_pri: float = 0.01
    lambda_theta_h: float = 0.01
    lambda_beta: float = 0.01
    lambda_eps: float = 0.01
    #: temporal smoothness weight on every parameter (per radian^2 / metre^2 / weight^2)
    lambda_temporal: float = 1e-3
    #: std (radians) of the zero-mean body pose prior; collars are stiffer
    prior_sigma_rad: float = 3.0
    collar_sigma_rad: float = 0.15
    #: Levenberg-Marquardt iterations: stage 1 (body from the 3D skeleton; x3 for a new
    #: track), stage 1 of a track fitted before (it starts at its last pose), stage 2 (total)
    stage1_iterations: int = 10
    stage1_iterations_tracked: int = 1
    stage2_iterations: int = 20
    #: stop when the relative decrease of the energy falls below this
    tolerance: float = 3e-3
    #: robust (Cauchy) scales of the residuals: 3D joints (metres), 2D keypoints (pixels)
    robust_m: float = 0.05
    robust_px: float = 8.0
    #: 2D keypoints with a detector score below this are ignored
    min_keypoint_score: float = 0.2
    #: 3D skeleton joints with a confidence below this are ignored
    min_joint_confidence: float = 0.05
    #: shape: estimated from a track's first ``shape_frames`` frames, then held (0: never, keep default)
    shape_frames: int = 10
    #: detector observation model: per track, a constant offset of each BODY25 landmark in
    #: its bones' rest frame (where this person's detector puts the joint relative to the
    #: model's landmark, e.g. OpenPose's ears and shoulders sit centimetres from anny's),
    #: the median of the fitted residuals over a track's first ``offset_frames`` frames,
    #: updated every frame for the first ``offset_update_frames`` and then every
    #: ``offset_update_frames``, each at most ``max_offset_m`` long (0 frames: off)
    offset_frames: int = 30
    offset_update_frames: int = 5
    max_offset_m: float = 0.08
    #: terms on/off: 2D hand keypoints, face landmarks (body-only fitting: both false)
    hands: bool = True
    face: bool = True
    #: two_stage (the paper), regression_only (hands from the pose regression, its 2D joints
    #: in stage 2), keypoints_only (no regression: hands start from the rest pose)
    mode: str = "two_stage"
    #: forget a track not seen for this many frames
    forget_after_frames: int = 90
    #: body model: "anny" (free, embedded) or "smplx" (your own SMPLX_*.npz at smplx_path,
    #: non-commercial licence; appliance.bodymodels.smplx_model), with its numbers of shape and
    #: expression components and whether full meshes add its pose correctives
    body_model: str = "anny"
    smplx_path: str = ""
    smplx_betas: int = 10
    smplx_expressions: int = 10
    smplx_pose_correctives: bool = False

    @classmethod
    def from_table(cls, table: dict | None, where: str = "[fitting]") -> "FittingConfig":
        table = dict(table or {})
        known = {f.name: f for f in fields(cls)}
        out = {}
        for key, value in table.items():
            if key not in known:
                import difflib

                near = difflib.get_close_matches(key, known, n=1)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                raise ConfigError(f"{where}: unknown setting {key!r}{hint}")
            default = known[key].default
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, int):
                ok = isinstance(value, int) and not isinstance(value, bool)
            elif isinstance(default, float):
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            else:
                ok = isinstance(value, str)
            if not ok:
                raise ConfigError(f"{where} {key} = {value!r}: expected {type(default).__name__}")
            out[key] = type(default)(value) if isinstance(default, float) else value
        cfg = cls(**out)
        cfg.check(where)
        return cfg

    def body_model_table(self) -> dict:
        """The body-model keys, for :func:`appliance.bodymodels.smplx_model.load_body_model`."""
        from appliance.bodymodels.smplx_model import BODY_MODEL_SETTINGS

        return {k: getattr(self, k) for k in BODY_MODEL_SETTINGS}

    def check(self, where: str = "[fitting]") -> None:
        if self.body_model not in ("anny", "smplx"):
            raise ConfigError(f'{where} body_model = {self.body_model!r}: expected "anny" or "smplx"')
        if self.mode not in MODES:
            raise ConfigError(f"{where} mode = {self.mode!r}: expected one of {', '.join(MODES)}")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v < 0:
                raise ConfigError(f"{where} {f.name} = {v!r}: must be >= 0")
        if self.robust_m <= 0 or self.robust_px <= 0 or self.prior_sigma_rad <= 0 or self.collar_sigma_rad <= 0:
            raise ConfigError(f"{where}: robust scales and prior sigmas must be > 0")
