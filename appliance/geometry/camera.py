"""Pinhole cameras with OpenCV radial-tangential distortion, and the rig (CameraGroup).

Conventions (used everywhere in the appliance):

- World frame: metres, right-handed, z up (the Shelf world frame; the studio uses the same).
- Extrinsics map world to camera: ``x_cam = R @ X + t``; the camera looks along its +z,
  x right, y down (OpenCV). The camera centre is ``-R.T @ t``.
- Pixels: OpenCV convention, origin at the top-left corner of the top-left pixel's
  *centre* (pixel (0, 0) centre is at (0, 0)), x right, y down.
- Distortion: OpenCV ``(k1, k2, p1, p2, k3)`` applied to normalized camera coordinates.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from appliance.errors import DataFormatError


@njit(cache=True)
def _distort(xy, k1, k2, p1, p2, k3, out):
    """Brown-Conrady distortion of (n, 2) normalized points into ``out`` (NaN stays NaN)."""
    for i in range(xy.shape[0]):
        x, y = xy[i, 0], xy[i, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        out[i, 0] = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        out[i, 1] = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y


@njit(cache=True)
def _undistort(xyd, k1, k2, p1, p2, k3, iterations, out):
    """Its inverse by fixed-point iteration, (n, 2) -> ``out``."""
    for i in range(xyd.shape[0]):
        xd, yd = xyd[i, 0], xyd[i, 1]
        x, y = xd, yd
        for _ in range(iterations):
            x2, y2, xy2 = x * x, y * y, 2.0 * x * y
            r2 = x2 + y2
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            x, y = (xd - (p1 * xy2 + p2 * (r2 + 2.0 * x2))) / radial, (yd - (p1 * (r2 + 2.0 * y2) + p2 * xy2)) / radial
        out[i, 0] = x
        out[i, 1] = y


def warm_up_kernels() -> None:
    """Compile (or load from numba's cache) the distortion kernels (``appliance warmup``)."""
    pts, out = np.zeros((1, 2)), np.zeros((1, 2))
    _distort(pts, 0.1, 0.0, 0.0, 0.0, 0.0, out)
    _undistort(pts, 0.1, 0.0, 0.0, 0.0, 0.0, 8, out)


def _points(a) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1, 2))


@dataclass
class Camera:
    """One calibrated camera.

    Attributes:
        name: camera name (the 4D Association calibration key, e.g. ``"0"``).
        K: (3, 3) intrinsic matrix in pixels.
        R: (3, 3) world-to-camera rotation.
        t: (3,) world-to-camera translation in metres.
        width, height: image size in pixels.
        dist: (5,) OpenCV distortion ``k1 k2 p1 p2 k3`` (zeros: none).
    """

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        d = np.zeros(5)
        dd = np.asarray(self.dist, dtype=np.float64).ravel()
        d[: min(5, dd.size)] = dd[:5]
        self.dist = d
        self.width = int(self.width)
        self.height = int(self.height)
        self._Kinv = np.linalg.inv(self.K)

    # -- derived -----------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates (metres), shape (3,)."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix ``K [R | t]`` (ignores distortion)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    # -- projection ---------------------------------------------------------------
    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        """World points (..., 3) in metres -> camera-frame points (..., 3) in metres."""
        X = np.asarray(X, dtype=np.float64)
        return X @ self.R.T + self.t

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply distortion to normalized camera coordinates (..., 2)."""
        if not self.has_distortion:
            return xy
        k1, k2, p1, p2, k3 = (float(c) for c in self.dist)
        pts = _points(xy)
        out = np.empty_like(pts)
        _distort(pts, k1, k2, p1, p2, k3, out)
        return out.reshape(np.shape(xy))

    def undistort_normalized(self, xyd: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Invert :meth:`distort_normalized` by fixed-point iteration (..., 2)."""
        if not self.has_distortion:
            return xyd
        k1, k2, p1, p2, k3 = (float(c) for c in self.dist)
        pts = _points(xyd)
        out = np.empty_like(pts)
        _undistort(pts, k1, k2, p1, p2, k3, int(iterations), out)
        return out.reshape(np.shape(xyd))

    def project(self, X: np.ndarray, return_depth: bool = False):
        """Project world points (..., 3) in metres to pixels (..., 2), with distortion.

        With ``return_depth`` also returns camera-frame depth z (..., ) in metres; points
        behind the camera (z <= 0) get NaN pixels.
        """
        Xc = self.world_to_camera(X)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = Xc[..., :2] / z[..., None]
        xy = np.where((z > 1e-9)[..., None], xy, np.nan)
        xy = self.distort_normalized(xy)
        uv = xy @ self.K[:2, :2].T + self.K[:2, 2]
        return (uv, z) if return_depth else uv

    def pixels_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) -> undistorted normalized camera coordinates (..., 2)."""
        uv = np.asarray(uv, dtype=np.float64)
        xyd = (uv - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T
        return self.undistort_normalized(xyd)

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit viewing-ray directions in world coordinates (..., 3) for pixels (..., 2).

        Every ray starts at :attr:`center`.
        """
        xy = self.pixels_to_normalized(uv)
        d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1) @ self.R  # R.T @ d
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) -> pixels of the ideal pinhole camera K (no distortion)."""
        xy = self.pixels_to_normalized(uv)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    # -- serialization (4D Association calibration.json entry) ---------------------
    def to_4da(self) -> dict:
        entry = {
            "K": [float(v) for v in self.K.ravel()],
            "RT": [float(v) for v in np.hstack([self.R, self.t[:, None]]).ravel()],
            "imgSize": [self.width, self.height],
        }
        if self.has_distortion:
            entry["distCoeff"] = [float(v) for v in self.dist]
        return entry


class CameraGroup:
    """The calibrated rig: owns calibration I/O and multi-view triangulation.

    Cameras keep the order of the calibration file (sorted by name when names are
    integers), and that order is the view index used by every other module.
    """

    def __init__(self, cameras: list[Camera]):
        if not cameras:
            raise ValueError("a CameraGroup needs at least one camera")
        self.cameras = list(cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __getitem__(self, i: int) -> Camera:
        return self.cameras[i]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def projections(self) -> np.ndarray:
        """(C, 3, 4) projection matrices."""
        return np.stack([c.P for c in self.cameras])

    # -- I/O ----------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> "CameraGroup":
        """Read a 4D Association ``calibration.json`` (optionally with ``distCoeff``).

        Raises :class:`DataFormatError` naming the file and the problem.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise DataFormatError(f"{path}: cannot read calibration ({exc.strerror})") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataFormatError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from exc
        if not isinstance(data, dict) or not data:
            raise DataFormatError(f"{path}: expected a non-empty object keyed by camera name")
        names = list(data.keys())
        if all(n.isdigit() for n in names):
            names.sort(key=int)
        cams = [_camera_from_4da(path, name, data[name]) for name in names]
        return cls(cams)

    def save(self, path: str | Path) -> None:
        """Write the rig as a 4D Association ``calibration.json``."""
        data = {c.name: c.to_4da() for c in self.cameras}
        Path(path).write_text(json.dumps(data, indent=1) + "\n")

    # -- triangulation --------------------------------------------------------------
    def triangulate(self, points: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        """Weighted linear (DLT) triangulation.

        Args:
            points: (C, N, 2) pixels per camera (NaN = not observed).
            weights: (C, N) non-negative weights (0 = not observed); default 1 where finite.

        Returns:
            (N, 3) world points in metres; NaN where fewer than 2 views have weight > 0.
        """
        pts = np.asarray(points, dtype=np.float64)
        C, N, _ = pts.shape
        if weights is None:
            weights = np.ones((C, N))
        w = np.where(np.isfinite(pts).all(-1), np.asarray(weights, dtype=np.float64), 0.0)
        xy = np.stack([c.pixels_to_normalized(np.nan_to_num(pts[i])) for i, c in enumerate(self.cameras)])
        Rt = np.stack([np.hstack([c.R, c.t[:, None]]) for c in self.cameras])  # (C,3,4)
        return triangulate_normalized(xy, w, Rt)


def triangulate_normalized(xy: np.ndarray, w: np.ndarray, Rt: np.ndarray) -> np.ndarray:
    """DLT from undistorted normalized coordinates.

    Args:
        xy: (C, N, 2) normalized camera coordinates; w: (C, N) weights; Rt: (C, 3, 4).

    Returns:
        (N, 3) points; NaN where fewer than two views have positive weight.
    """
    C, N, _ = xy.shape
    rows_x = xy[..., 0:1] * Rt[:, None, 2, :] - Rt[:, None, 0, :]  # (C,N,4)
    rows_y = xy[..., 1:2] * Rt[:, None, 2, :] - Rt[:, None, 1, :]
    A = np.concatenate([rows_x, rows_y], axis=0) * np.concatenate([w, w], axis=0)[..., None]
    A = np.transpose(A, (1, 0, 2))  # (N, 2C, 4)
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1, :]
    out = X[:, :3] / X[:, 3:4]
    ok = (w > 0).sum(axis=0) >= 2
    out[~ok] = np.nan
    return out


def triangulate_robust(xy: np.ndarray, w: np.ndarray, Rt: np.ndarray, scale: np.ndarray, thr: float
                        ) -> np.ndarray | None:
    """Points seen in a few views, each triangulated robustly (MSAC over the pairs of views).

    Used for the hands' and bodies' keypoints of one person in the inference service
    (appliance.inference.frameset).

    ``xy`` (n, N, 2) undistorted normalized coordinates, ``w`` (n, N) weights (> 0), ``Rt``
    (n, 3, 4), ``scale`` (n,) converts a normalized error of each view to the unit of ``thr``.
    Every pair of views triangulates each point; the pair with the least sum over the views of
    weight x min(error, thr)^2 wins, and the point is triangulated again from the views it leaves
    within ``thr`` (weighted DLT). None when a point cannot be placed in front of the cameras."""
    from itertools import combinations

    n, N = w.shape
    if n < 3:
        X = triangulate_normalized(xy, w, Rt)
        return X if np.isfinite(X).all() else None
    I, J = (np.array(a) for a in zip(*combinations(range(n), 2)))
    rows_x = xy[..., 0:1] * Rt[:, None, 2, :] - Rt[:, None, 0, :]                              # (n, N, 4)
    rows_y = xy[..., 1:2] * Rt[:, None, 2, :] - Rt[:, None, 1, :]
    A = np.stack([rows_x[I], rows_y[I], rows_x[J], rows_y[J]], axis=2)                        # (P, N, 4, 4)
    Xp = _solve_dlt(A)                                                                         # (P, N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        Xc = np.einsum("nij,pkj->pnki", Rt[:, :, :3], Xp) + Rt[None, :, None, :, 3]              # (P, n, N, 3)
        z = Xc[..., 2]
        err = np.linalg.norm(Xc[..., :2] / z[..., None] - xy[None], axis=-1) * scale[None, :, None]
    err = np.where(z > 1e-6, err, np.inf)
    P = len(I)
    cost = np.sum(w[None] * np.minimum(err, thr) ** 2, axis=1)                                 # (P, N)
    own_ok = np.isfinite(err[np.arange(P), I]) & np.isfinite(err[np.arange(P), J])            # (P, N)
    cost = np.where(own_ok, cost, np.inf)
    best = np.argmin(cost, axis=0)                                                            # (N,)
    cols = np.arange(N)
    if not np.isfinite(cost[best, cols]).all():
        return None
    inlier = err[best, :, cols].T < thr                                                       # (n, N)
    inlier[I[best], cols] = True
    inlier[J[best], cols] = True
    wi = np.where(inlier, w, 0.0)[..., None]                                                    # (n, N, 1)
    X = _solve_dlt(np.concatenate([rows_x * wi, rows_y * wi], axis=0).transpose(1, 0, 2))
    return X if np.isfinite(X).all() else None


def _solve_dlt(A: np.ndarray) -> np.ndarray:
    """Points (..., 3) from DLT rows A (..., m, 4) with the homogeneous coordinate fixed to 1:
    the least-squares solution of A[:, :3] X = -A[:, 3] (normal equations; NaN where singular).
    Much cheaper than an SVD per point, and the same for points in front of the cameras."""
    M = np.einsum("...mi,...mj->...ij", A, A)
    lhs, rhs = M[..., :3, :3], -M[..., :3, 3]
    ok = np.abs(np.linalg.det(lhs)) > 1e-18
    safe = np.where(ok[..., None, None], lhs, np.eye(3))
    X = np.linalg.solve(safe, rhs[..., None])[..., 0]
    return np.where(ok[..., None], X, np.nan)


def _camera_from_4da(path: Path, name: str, entry) -> Camera:
    where = f"{path}: camera {name!r}"
    if not isinstance(entry, dict):
        raise DataFormatError(f"{where}: expected an object")

    def numbers(key: str, sizes: tuple[int, ...]) -> np.ndarray:
        if key not in entry:
            raise DataFormatError(f"{where}: missing {key!r}")
        try:
            arr = np.asarray(entry[key], dtype=np.float64).ravel()
        except (TypeError, ValueError) as exc:
            raise DataFormatError(f"{where}: {key!r} is not a list of numbers") from exc
        if arr.size not in sizes:
            raise DataFormatError(f"{where}: {key!r} has {arr.size} numbers, expected {' or '.join(map(str, sizes))}")
        if not np.all(np.isfinite(arr)):
            raise DataFormatError(f"{where}: {key!r} contains non-finite values")
        return arr

    K = numbers("K", (9,)).reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], (0.0, 0.0, 1.0)) and abs(np.linalg.det(K)) > 1e-9):
        raise DataFormatError(f"{where}: 'K' is not a camera matrix (needs fx > 0, fy > 0, last row 0 0 1)")
    if "RT" in entry:
        RT = numbers("RT", (12,)).reshape(3, 4)
        R, t = RT[:, :3], RT[:, 3]
    else:
        r = numbers("R", (3, 9))
        if r.size == 3:
            import cv2

            R = cv2.Rodrigues(r)[0]
        else:
            R = r.reshape(3, 3)
        t = numbers("T", (3,))
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R.T @ R - np.eye(3)).max() > 1e-3:
        raise DataFormatError(f"{where}: rotation is not orthonormal (det {np.linalg.det(R):.4f})")
    size = numbers("imgSize", (2,))
    if np.any(size <= 0):
        raise DataFormatError(f"{where}: 'imgSize' must be positive")
    dist = numbers("distCoeff", (4, 5, 8)) if "distCoeff" in entry else np.zeros(5)
    return Camera(name=str(name), K=K, R=R, t=t, width=int(size[0]), height=int(size[1]), dist=dist[:5])
