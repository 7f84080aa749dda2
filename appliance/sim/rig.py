"""Synthetic studio rig: N calibrated cameras placed around the capture area.

Frames and units (as everywhere in the appliance, see :mod:`appliance.geometry.camera`):
world metres, right-handed, z up, the capture-area centre at the world origin on the
floor (z = 0); ``x_cam = R @ X + t``; OpenCV pixels (pixel (u, v) centre at (u, v)).

Cameras are spread evenly on a circle of ``radius`` metres around the origin (azimuth,
radius and height get a small deterministic jitter from ``seed``), mounted between
``height_range`` metres and aimed at a point near ``(0, 0, 1 m)`` -- i.e. slightly
downward -- with a small random roll. Each camera gets a horizontal field of view drawn
from ``fov_deg_range`` (square pixels, principal point within 0.5 % of the image centre)
and, with ``distortion``, mild OpenCV radial-tangential distortion
(``k1`` in [-0.05, 0.05], ``k2`` in [-0.01, 0.01], ``p1``, ``p2`` in [-5e-4, 5e-4], ``k3`` = 0).

The result is an :class:`appliance.geometry.CameraGroup`; write it with
``CameraGroup.save(path)`` (the 4D Association ``calibration.json`` layout with
``distCoeff``, the one calibration format the appliance reads).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from appliance.errors import ConfigError
from appliance.geometry.camera import Camera, CameraGroup

#: Largest image side accepted (pixels).
MAX_IMAGE_SIDE = 4096
#: Point the cameras aim at, before jitter (world metres): the capture-area centre at 1 m height.
DEFAULT_TARGET = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class RigConfig:
    """Everything that defines a synthetic rig (all defaults are the issue's defaults).

    Attributes:
        num_cameras: number of cameras, named ``"0"`` .. ``"N-1"``.
        width, height: image size in pixels (default 1024 x 1024, up to 4096).
        seed: seed of the deterministic jitter (same seed -> identical rig).
        fov_deg_range: (min, max) horizontal field of view in degrees.
        height_range: (min, max) camera-centre height above the floor in metres.
        radius: nominal horizontal distance of the cameras from the capture-area centre in metres.
        distortion: give every camera mild radial-tangential distortion.
        target: (x, y, z) world point in metres the cameras aim at (jittered by up to 0.1 m).
        azimuth_jitter_deg: max deviation from the even azimuth spacing, degrees.
        radius_jitter: max relative deviation of each camera's radius (0.05 = 5 %).
        roll_deg: max camera roll about its optical axis, degrees.
    """

    num_cameras: int = 6
    width: int = 1024
    height: int = 1024
    seed: int = 0
    fov_deg_range: tuple[float, float] = (50.0, 70.0)
    height_range: tuple[float, float] = (1.5, 2.5)
    radius: float = 3.0
    distortion: bool = True
    target: tuple[float, float, float] = DEFAULT_TARGET
    azimuth_jitter_deg: float = 5.0
    radius_jitter: float = 0.05
    roll_deg: float = 1.0

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first invalid value."""
        if int(self.num_cameras) != self.num_cameras or self.num_cameras < 1:
            raise ConfigError(f"rig: num_cameras must be a positive integer, got {self.num_cameras!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or not 16 <= v <= MAX_IMAGE_SIDE:
                raise ConfigError(f"rig: {name} must be an integer in [16, {MAX_IMAGE_SIDE}] pixels, got {v!r}")
        lo, hi = _pair("fov_deg_range", self.fov_deg_range)
        if not 1.0 <= lo <= hi < 170.0:
            raise ConfigError(f"rig: fov_deg_range must satisfy 1 <= min <= max < 170 degrees, got {self.fov_deg_range!r}")
        lo, hi = _pair("height_range", self.height_range)
        if not 0.0 < lo <= hi:
            raise ConfigError(f"rig: height_range must satisfy 0 < min <= max metres, got {self.height_range!r}")
        if not np.isfinite(self.radius) or self.radius <= 0:
            raise ConfigError(f"rig: radius must be a positive number of metres, got {self.radius!r}")
        target = np.asarray(self.target, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise ConfigError(f"rig: target must be three finite numbers (metres), got {self.target!r}")
        if not 0 <= self.radius_jitter < 0.5:
            raise ConfigError(f"rig: radius_jitter must be in [0, 0.5), got {self.radius_jitter!r}")

    def make(self) -> CameraGroup:
        """Build the rig described by this configuration."""
        return make_rig(config=self)

    def to_dict(self) -> dict:
        return asdict(self)


def _pair(name: str, value) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"rig: {name} must be a (min, max) pair of numbers, got {value!r}") from exc
    return lo, hi


def look_at_rotation(center: np.ndarray, target: np.ndarray, roll_rad: float = 0.0,
                     up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at ``target`` (world metres).

    The camera's +z points at the target, +x to the right and +y downward in the image
    (OpenCV), then the camera is rolled by ``roll_rad`` about its optical axis.
    """
    forward = np.asarray(target, float) - np.asarray(center, float)
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise ConfigError("rig: camera centre and target coincide")
    forward /= norm
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight up/down
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return roll @ R


def make_rig(num_cameras: int = 6, width: int = 1024, height: int = 1024, seed: int = 0,
             fov_deg_range: tuple[float, float] = (50.0, 70.0),
             height_range: tuple[float, float] = (1.5, 2.5), radius: float = 3.0,
             distortion: bool = True, *, config: RigConfig | None = None, **extra) -> CameraGroup:
    """Build a synthetic rig (see the module docstring); deterministic for a given seed.

    Pass either the keyword arguments or a whole ``config`` (:class:`RigConfig`); extra
    keywords are :class:`RigConfig` fields (``target``, ``azimuth_jitter_deg``, ...).

    Returns:
        CameraGroup with cameras named ``"0"`` .. ``"N-1"`` in azimuth order.
    """
    if config is None:
        try:
            config = RigConfig(num_cameras=num_cameras, width=width, height=height, seed=seed,
                               fov_deg_range=tuple(fov_deg_range), height_range=tuple(height_range),
                               radius=radius, distortion=distortion, **extra)
        except TypeError as exc:
            raise ConfigError(f"rig: {exc}") from exc
    config.validate()
    rng = np.random.default_rng(int(config.seed))
    n = int(config.num_cameras)
    w, h = int(config.width), int(config.height)
    phase = rng.uniform(0.0, 2 * np.pi)
    cameras = []
    for i in range(n):
        azimuth = phase + 2 * np.pi * i / n + np.deg2rad(rng.uniform(-1, 1) * config.azimuth_jitter_deg)
        r = config.radius * (1.0 + rng.uniform(-1, 1) * config.radius_jitter)
        cam_height = rng.uniform(*config.height_range)
        center = np.array([r * np.cos(azimuth), r * np.sin(azimuth), cam_height])
        target = np.asarray(config.target, float) + rng.uniform(-0.1, 0.1, size=3)
        R = look_at_rotation(center, target, np.deg2rad(rng.uniform(-1, 1) * config.roll_deg))
        t = -R @ center
        fov = np.deg2rad(rng.uniform(*config.fov_deg_range))
        f = (w / 2.0) / np.tan(fov / 2.0)
        cx = (w - 1) / 2.0 + rng.uniform(-0.005, 0.005) * w
        cy = (h - 1) / 2.0 + rng.uniform(-0.005, 0.005) * h
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        d = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.01, 0.01),
                      rng.uniform(-5e-4, 5e-4), rng.uniform(-5e-4, 5e-4), 0.0])
        dist = d if config.distortion else np.zeros(5)
        cameras.append(Camera(name=str(i), K=K, R=R, t=t, width=w, height=h, dist=dist))
    return CameraGroup(cameras)


def horizontal_fov_deg(camera: Camera) -> float:
    """Horizontal field of view of the ideal pinhole (no distortion) in degrees."""
    return float(np.rad2deg(2 * np.arctan((camera.width / 2.0) / camera.K[0, 0])))
