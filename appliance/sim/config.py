"""Settings of the detection simulator (:mod:`appliance.sim.detections`), every one documented.

All pixel figures are at the camera's full resolution; distances are metres from the
camera centre along its optical axis (camera-frame depth). Rates are probabilities per
item per view per frame unless stated otherwise. ``configs/sim.toml`` lists the same
defaults; :func:`load_sim_config` reads a ``[sim]`` table (or a whole file of them) and
rejects unknown keys with a :class:`ConfigError` naming the key.

Noise model (body, hands and face alike): a detection of a point at depth ``d`` gets
isotropic Gaussian pixel noise with standard deviation

    sigma_px = noise_px * (1 + noise_per_metre * max(d - noise_ref_depth_m, 0))

multiplied by ``occluded_noise_scale`` when the point is hidden in the depth buffer.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from appliance.errors import ConfigError


@dataclass
class VisibilitySimConfig:
    """How visibility is decided from the renderer's instance + depth buffer."""

    #: Render the instance/depth buffer at this fraction of the camera resolution (speed).
    depth_scale: float = 0.25
    #: Render a vertex-clustered copy of each body with cubes of this size (metres) for the
    #: visibility buffer (0: the full mesh). 0.02 m keeps limbs and the hand's shape at a
    #: fraction of the triangles.
    mesh_cell_m: float = 0.02
    #: A point counts as visible when the depth buffer at its (nearest, reduced-resolution)
    #: pixel is no nearer than the point's depth minus this tolerance (metres) ...
    depth_tolerance_m: float = 0.06
    #: ... or the pixel shows the point's own person no nearer than its depth minus this
    #: (metres): joints lie inside their own body (the hip centre is ~0.17 m deep seen from the
    #: side), but the far arm or a hand behind the torso is hidden.
    self_occlusion_m: float = 0.25


@dataclass
class BodySimConfig:
    """BODY25 joint candidates and PAF score matrices (the OpenPose stand-in)."""

    #: Base pixel noise (std, px) of a visible joint near the camera.
    noise_px: float = 1.5
    #: Relative noise growth per metre beyond ``noise_ref_depth_m``.
    noise_per_metre: float = 0.25
    #: Depth (m) up to which noise stays at ``noise_px``.
    noise_ref_depth_m: float = 2.0
    #: Noise multiplier for joints hidden in the depth buffer.
    occluded_noise_scale: float = 4.0
    #: Probability that a visible joint is not detected.
    miss_rate: float = 0.02
    #: Probability that a hidden (occluded) joint is still detected (OpenPose guesses).
    occluded_detect_rate: float = 0.6
    #: Score of a visible joint: uniform in this range, minus ``score_per_metre`` x depth.
    visible_score: tuple[float, float] = (0.75, 0.95)
    #: Score of an occluded joint that is still detected: uniform in this range.
    occluded_score: tuple[float, float] = (0.2, 0.5)
    #: Score loss per metre of depth (clipped so scores stay >= ``min_score``).
    score_per_metre: float = 0.02
    #: Scores below this are dropped (OpenPose's threshold in the Shelf files).
    min_score: float = 0.15
    #: Probability per person per view of a left/right swap of one limb chain
    #: (arm or leg: shoulder/elbow/wrist or hip/knee/ankle, picked at random).
    limb_swap_rate: float = 0.01
    #: Expected number of false-positive candidates per joint type per view.
    false_positive_rate: float = 0.02
    #: Score range of false positives.
    false_positive_score: tuple[float, float] = (0.15, 0.4)
    #: PAF: limb half-width in metres (projected to pixels at the limb's depth).
    paf_limb_halfwidth_m: float = 0.05
    #: PAF: field strength of a limb whose two endpoints are hidden in the depth buffer
    #: (1 for a limb with at least one endpoint seen): such limbs score low, not zero.
    paf_hidden_weight: float = 0.4
    #: PAF: sample points along a candidate segment (OpenPose uses 10).
    paf_samples: int = 10
    #: PAF: fraction of samples that must agree, else the score is 0 (OpenPose: 0.8).
    paf_min_inlier_fraction: float = 0.8
    #: PAF: multiplicative gain drawn per limb and view from N(1, paf_gain_std), giving
    #: raw scores up to about 1.2 as in the Shelf files.
    paf_gain_std: float = 0.06
    #: PAF: additive Gaussian noise std on every non-zero score.
    paf_noise_std: float = 0.03


@dataclass
class HandSimConfig:
    """Hand detector inside skeleton-guided RoIs, keypoints, and pose regression."""

    #: Radius (m) of the 3D sphere around the hand centre that gives the coarse RoI
    #: (the paper's R = 0.15 m).
    roi_radius_m: float = 0.15
    #: A hand is detected in a view when at least this fraction of its 21 keypoints is
    #: visible in the depth buffer and inside the image.
    min_visible_fraction: float = 0.3
    #: The detector finds a hand in a coarse RoI when at least this fraction of the
    #: hand's tight box lies inside the RoI.
    min_box_overlap: float = 0.5
    #: Probability that a detectable hand is missed by the detector.
    miss_rate: float = 0.03
    #: Expected false-positive boxes per coarse RoI.
    false_positive_rate: float = 0.01
    #: Tight box: margin around the projected keypoints, as a fraction of the box size.
    box_margin: float = 0.15
    #: Tight box: corner jitter std as a fraction of the box size.
    box_jitter: float = 0.03
    #: Keypoint detector (heatmap): noise of visible keypoints, px (depth-scaled as body).
    keypoint_noise_px: float = 1.0
    noise_per_metre: float = 0.25
    noise_ref_depth_m: float = 2.0
    #: Keypoint detector: noise multiplier and score range of occluded keypoints.
    occluded_noise_scale: float = 6.0
    visible_score: tuple[float, float] = (0.6, 0.95)
    occluded_score: tuple[float, float] = (0.05, 0.3)
    #: Pose regression: std of the error added to each hand pose parameter (radians).
    pose_param_noise: float = 0.08
    #: Pose regression 2D joints: a smooth error (not pixel-aligned) made of a global
    #: shift (fraction of box size), a scale error, and per-joint noise (fraction of box).
    regression_shift: float = 0.06
    regression_scale_std: float = 0.05
    regression_joint_noise: float = 0.02
    #: Pose regression of a hand of the other chirality: joints mirrored in the box and
    #: pose parameters scrambled with this std (radians).
    wrong_chirality_pose_noise: float = 0.6


@dataclass
class FaceSimConfig:
    """68 face landmarks per visible face."""

    #: A face is detected when the head faces the camera (cosine between the facing
    #: direction and the direction to the camera above this) ...
    min_facing_cos: float = 0.0
    #: ... and at least this fraction of the 68 landmarks is visible.
    min_visible_fraction: float = 0.4
    #: Probability that a detectable face is missed.
    miss_rate: float = 0.03
    #: Landmark noise (std, px) near the camera, its growth per metre beyond the reference
    #: depth, and its multiplier for hidden landmarks (as for the body).
    noise_px: float = 1.0
    noise_per_metre: float = 0.25
    noise_ref_depth_m: float = 2.0
    occluded_noise_scale: float = 4.0
    #: Landmark score ranges of visible and hidden landmarks.
    visible_score: tuple[float, float] = (0.7, 0.95)
    occluded_score: tuple[float, float] = (0.1, 0.4)
    #: Box margin around the landmarks, fraction of the box size.
    box_margin: float = 0.1


@dataclass
class SimConfig:
    """Everything the detection simulator draws from (see the module docstring)."""

    visibility: VisibilitySimConfig = field(default_factory=VisibilitySimConfig)
    body: BodySimConfig = field(default_factory=BodySimConfig)
    hand: HandSimConfig = field(default_factory=HandSimConfig)
    face: FaceSimConfig = field(default_factory=FaceSimConfig)

    @classmethod
    def noiseless(cls) -> "SimConfig":
        """No noise, no misses, no false positives, no swaps (for tests and debugging)."""
        cfg = cls()
        b = cfg.body
        b.noise_px = 0.0
        b.miss_rate = b.limb_swap_rate = b.false_positive_rate = 0.0
        b.paf_gain_std = b.paf_noise_std = 0.0
        h = cfg.hand
        h.keypoint_noise_px = 0.0
        h.miss_rate = h.false_positive_rate = h.box_jitter = 0.0
        cfg.face.noise_px = 0.0
        cfg.face.miss_rate = 0.0
        return cfg

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_SECTIONS = {"visibility": VisibilitySimConfig, "body": BodySimConfig, "hand": HandSimConfig, "face": FaceSimConfig}


def sim_config_from_dict(data: dict, where: str = "sim config") -> SimConfig:
    """Build a :class:`SimConfig` from nested tables; unknown keys raise :class:`ConfigError`."""
    cfg = SimConfig()
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table")
    for section, values in data.items():
        if section not in _SECTIONS:
            raise ConfigError(f"{where}: unknown section [{section}] (expected one of {', '.join(_SECTIONS)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{section}] must be a table")
        target = getattr(cfg, section)
        known = {f.name: f for f in dataclasses.fields(target)}
        for key, value in values.items():
            if key not in known:
                raise ConfigError(f"{where}: unknown key {section}.{key}")
            default = getattr(target, key)
            setattr(target, key, _coerce(value, default, f"{where}: {section}.{key}"))
    return cfg


def _coerce(value, default, where: str):
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(default):
            raise ConfigError(f"{where}: expected a list of {len(default)} numbers")
        return tuple(float(v) for v in value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false")
        return value
    if isinstance(default, int):
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if value < 0:
            raise ConfigError(f"{where}: must be >= 0, got {value!r}")
        return float(value)
    return value


def load_sim_config(path: str | Path | None) -> SimConfig:
    """Read ``[sim]`` from a TOML file (a file without ``[sim]`` is read as the sim table itself)."""
    if path is None:
        return SimConfig()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    if "sim" in data:
        return sim_config_from_dict(data["sim"], f"{path} [sim]")
    return sim_config_from_dict({k: v for k, v in data.items() if k in _SECTIONS}, str(path))
