"""The ``charuco`` scene: a ChArUco board moving through the capture volume, rendered in every
camera of the synthetic rig with its lens distortion, so a calibration has ground truth.

Frames and units: world metres, z up (:mod:`appliance.sim.rig`); board frame as in
:mod:`appliance.calibration.board`; a board pose ``(R, t)`` maps board to world,
``X_world = R @ X_board + t``. Pixels are OpenCV pixels (pixel (u, v) centre at (u, v)).

Poses (:func:`board_poses`): frame 0 is the board lying face up on the floor with its pattern
centre at the world origin (it defines the world frame of a calibration), frames 1 and 2 show
it lying elsewhere on the floor (``floor_poses``: the floor plane is measured three times);
the other frames are
drawn from ``seed``: most hold the board in the capture volume (centre within
``volume_radius`` m of the origin, 0.5-1.8 m high) facing a random direction tilted up to 35
degrees, so two or three neighbouring cameras see it at once; one in five holds it 1.3-2.2 m in
front of one camera, anywhere in its field of view, so the corners also cover the image borders
(what the intrinsics need).

Rendering (:func:`render_view`) is exact to the camera model, not to a textured mesh: each
pixel is the mean of ``supersample`` x ``supersample`` samples on a regular sub-pixel grid;
each sample is undistorted with the camera's own radial-tangential model (fixed-point
iteration to 1e-12), its ray intersected with the board plane and the printed pattern looked
up (the OpenCV board image at 160 texels per square, so square edges fall on texel edges). The
board is one-sided: a camera behind it sees a plain light-grey back. Pixel values: black
``BLACK``, white ``WHITE``, background ``BACKGROUND`` (uint8 grey), plus optional Gaussian
sensor noise of ``noise`` grey levels in the box around the board (the flat background stays
flat, which keeps the PNGs small).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np

from appliance.calibration.board import BoardSpec, parse_board, world_from_floor_board
from appliance.geometry.camera import Camera, CameraGroup

BLACK, WHITE, BACKGROUND, BACKSIDE = 25.0, 230.0, 110.0, 180.0
#: Texels per board square of the rendered pattern.
TEXELS_PER_SQUARE = 160
#: Where the board lies in floor frames 1, 2, ...: (pattern centre x, y in metres, turn about
#: z in degrees).
FLOOR_PLACEMENTS = (((0.7, 0.3), 35.0), ((-0.4, -0.6), -60.0), ((-0.6, 0.5), 100.0), ((0.4, -0.5), 150.0))
#: Default sub-pixel samples per side.
DEFAULT_SUPERSAMPLE = 4


@dataclass(frozen=True)
class CharucoSceneConfig:
    """Settings of the charuco scene (all defaults documented).

    Attributes:
        frames: board poses (frame 0 the floor board).
        seed: seed of the poses and the sensor noise.
        floor_poses: frames 0 .. floor_poses-1 show the board lying on the floor (frame 0 at
            the origin, the others at :data:`FLOOR_PLACEMENTS`): together they give the floor plane.
        volume_radius: horizontal radius (m) of the capture volume the board moves in.
        near_fraction: share of poses held close in front of one camera.
        supersample: sub-pixel samples per side (4 -> 16 per pixel).
        noise: Gaussian sensor noise, grey levels (0: none).
    """

    frames: int = 150
    seed: int = 0
    floor_poses: int = 3
    volume_radius: float = 1.0
    near_fraction: float = 0.2
    supersample: int = DEFAULT_SUPERSAMPLE
    noise: float = 1.0


def _pose_facing(centre: np.ndarray, front: np.ndarray, spin: float, board: BoardSpec):
    """Board-to-world (R, t) with the pattern centre at ``centre`` and its printed face towards
    ``front`` (unit), rotated ``spin`` radians in its plane."""
    z = -front / np.linalg.norm(front)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(spin), np.sin(spin)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z], axis=1)
    w, h = board.size
    return R, centre - R @ np.array([w / 2, h / 2, 0.0])


def board_poses(rig: CameraGroup, board: BoardSpec, cfg: CharucoSceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(R (T, 3, 3), t (T, 3))`` board-to-world poses (see the module docstring)."""
    rng = np.random.default_rng([int(cfg.seed), 12])
    Rs, ts = [], []
    R0, t0 = world_from_floor_board(board)
    Rs.append(R0)
    ts.append(t0)
    w, h = board.size
    for k in range(1, min(int(cfg.floor_poses), int(cfg.frames))):
        (x, y), turn = FLOOR_PLACEMENTS[(k - 1) % len(FLOOR_PLACEMENTS)]
        c, s_ = np.cos(np.radians(turn)), np.sin(np.radians(turn))
        R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ R0
        Rs.append(R)
        ts.append(np.array([x, y, 0.0]) - R @ np.array([w / 2, h / 2, 0.0]))
    for _ in range(len(Rs), int(cfg.frames)):
        if rng.uniform() < cfg.near_fraction:
            cam = rig[int(rng.integers(len(rig)))]
            uv = np.array([rng.uniform(0.1, 0.9) * cam.width, rng.uniform(0.1, 0.9) * cam.height])
            ray = cam.rays(uv)
            centre = cam.center + ray * rng.uniform(1.3, 2.2)
            to_cam = -ray
            tilt = rng.normal(size=3) * 0.35
            front = to_cam + tilt - to_cam * (tilt @ to_cam)
        else:
            r = cfg.volume_radius * np.sqrt(rng.uniform())
            a = rng.uniform(0, 2 * np.pi)
            centre = np.array([r * np.cos(a), r * np.sin(a), rng.uniform(0.5, 1.8)])
            az = rng.uniform(0, 2 * np.pi)
            el = np.deg2rad(rng.uniform(-10.0, 35.0))
            front = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        R, t = _pose_facing(centre, front, rng.uniform(-0.7, 0.7), board)
        Rs.append(R)
        ts.append(t)
    return np.stack(Rs), np.stack(ts)


@nb.njit(cache=True, nogil=True)
def _render_kernel(out, u0, u1, v0, v1, fx, fy, cx, cy, skew, dist, Ginv, tex, texel_per_m,
                   width_m, height_m, margin, back, n):
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    th, tw = tex.shape
    inv = 1.0 / (n * n)
    for v in range(v0, v1):
        for u in range(u0, u1):
            # undistort the pixel centre, then step to the sub-pixel samples with the inverse
            # Jacobian of the distortion there (second-order error, < 1e-6 px within a pixel)
            yd0 = (v - cy) / fy
            xd0 = (u - cx - skew * yd0) / fx
            x, y = xd0, yd0
            for _ in range(40):
                r2 = x * x + y * y
                rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
                dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
                xn = (xd0 - dx) / rad
                yn = (yd0 - dy) / rad
                done = abs(xn - x) < 1e-14 and abs(yn - y) < 1e-14
                x, y = xn, yn
                if done:
                    break
            xu, yu = x, y
            r2 = x * x + y * y
            rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d rad / d r2
            j00 = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
            j01 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
            j10 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
            j11 = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
            det = j00 * j11 - j01 * j10
            i00, i01, i10, i11 = j11 / det, -j01 / det, -j10 / det, j00 / det
            acc = 0.0
            for a in range(n):
                ddy = ((a + 0.5) / n - 0.5) / fy
                for b in range(n):
                    ddx = (((b + 0.5) / n - 0.5) - skew * ddy) / fx
                    x = xu + i00 * ddx + i01 * ddy
                    y = yu + i10 * ddx + i11 * ddy
                    w = Ginv[2, 0] * x + Ginv[2, 1] * y + Ginv[2, 2]
                    val = BACKGROUND
                    if w > 0.0:
                        bx = (Ginv[0, 0] * x + Ginv[0, 1] * y + Ginv[0, 2]) / w
                        by = (Ginv[1, 0] * x + Ginv[1, 1] * y + Ginv[1, 2]) / w
                        if -margin <= bx < width_m + margin and -margin <= by < height_m + margin:
                            if back:
                                val = BACKSIDE
                            elif 0.0 <= bx < width_m and 0.0 <= by < height_m:
                                c = min(int(bx * texel_per_m), tw - 1)
                                r = min(int(by * texel_per_m), th - 1)
                                val = BLACK + (WHITE - BLACK) * tex[r, c] / 255.0
                            else:
                                val = WHITE
                    acc += val
            out[v - v0, u - u0] = acc * inv


class BoardRenderer:
    """Renders one board into views of a rig (grey images, see the module docstring)."""

    def __init__(self, board: BoardSpec, supersample: int = DEFAULT_SUPERSAMPLE):
        self.board = board
        self.supersample = int(supersample)
        self.tex = np.ascontiguousarray(board.texture(TEXELS_PER_SQUARE))
        self.texel_per_m = TEXELS_PER_SQUARE / board.square

    def bbox(self, cam: Camera, R: np.ndarray, t: np.ndarray):
        """Pixel box ``(u0, u1, v0, v1)`` that holds the board (with margin) in ``cam``, or None
        when the board is not in front of the camera."""
        w, h = self.board.size
        m = self.board.margin
        s = np.linspace(0.0, 1.0, 24)
        edges = np.concatenate([
            np.stack([-m + s * (w + 2 * m), np.full_like(s, -m)], 1),
            np.stack([-m + s * (w + 2 * m), np.full_like(s, h + m)], 1),
            np.stack([np.full_like(s, -m), -m + s * (h + 2 * m)], 1),
            np.stack([np.full_like(s, w + m), -m + s * (h + 2 * m)], 1)])
        Xb = np.concatenate([edges, np.zeros((len(edges), 1))], 1)
        Xc = Xb @ (cam.R @ R).T + (cam.R @ t + cam.t)
        if np.any(Xc[:, 2] < 0.05):
            return None
        xy = Xc[:, :2] / Xc[:, 2:]
        if np.max(np.hypot(xy[:, 0], xy[:, 1])) > 1.5:  # beyond where the distortion is monotonic
            u0, u1, v0, v1 = 0, cam.width, 0, cam.height
        else:
            uv = cam.project(Xb @ R.T + t)
            u0 = int(np.floor(uv[:, 0].min())) - 2
            u1 = int(np.ceil(uv[:, 0].max())) + 3
            v0 = int(np.floor(uv[:, 1].min())) - 2
            v1 = int(np.ceil(uv[:, 1].max())) + 3
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, cam.width), min(v1, cam.height)
        if u0 >= u1 or v0 >= v1:
            return None
        return u0, u1, v0, v1

    def render(self, cam: Camera, R: np.ndarray, t: np.ndarray, noise: float = 0.0,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """(H, W) uint8 image of the board at board-to-world pose ``(R, t)`` seen by ``cam``."""
        img = np.full((cam.height, cam.width), int(BACKGROUND), dtype=np.uint8)
        box = self.bbox(cam, R, t)
        if box is None:
            return img
        u0, u1, v0, v1 = box
        Rc = cam.R @ R
        tc = cam.R @ t + cam.t
        G = np.stack([Rc[:, 0], Rc[:, 1], tc], axis=1)
        back = bool((-Rc.T @ tc)[2] > 0.0)
        w, h = self.board.size
        K = cam.K
        patch = np.empty((v1 - v0, u1 - u0))
        _render_kernel(patch, u0, u1, v0, v1, K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1], cam.dist,
                       np.linalg.inv(G), self.tex, self.texel_per_m, w, h, self.board.margin, back,
                       self.supersample)
        if noise > 0:  # sensor noise where the board may be (the flat background stays flat)
            rng = rng or np.random.default_rng(0)
            patch += rng.normal(scale=noise, size=patch.shape)
        img[v0:v1, u0:u1] = np.clip(np.rint(patch), 0, 255).astype(np.uint8)
        return img


def render_sequence(rig: CameraGroup, board: BoardSpec, cfg: CharucoSceneConfig, progress=None):
    """Yield ``(frame, view, image)`` for every board pose and camera (images uint8 (H, W))."""
    Rs, ts = board_poses(rig, board, cfg)
    ren = BoardRenderer(board, cfg.supersample)
    rng = np.random.default_rng([int(cfg.seed), 13])
    for f in range(len(Rs)):
        for v, cam in enumerate(rig):
            yield f, v, ren.render(cam, Rs[f], ts[f], cfg.noise, rng)
        if progress:
            progress(f + 1, len(Rs))


def write_scene(rig: CameraGroup, board: BoardSpec | str | None, cfg: CharucoSceneConfig, out_dir: str | Path,
                progress=None) -> dict:
    """Write the charuco scene to ``out_dir``:

    - ``calibration.json``: the true rig (4D Association layout, with ``distCoeff``);
    - ``board.json``: the board spec; ``board_poses.npz``: ``R`` (T, 3, 3), ``t`` (T, 3) board to world;
    - ``images/<camera>/<frame>.png``: 6-digit frame numbers, grey PNG (lossless);
    - ``scene.json``: the settings.

    Returns figures (frames, cameras, seconds).
    """
    import cv2

    board = parse_board(board)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rig.save(out / "calibration.json")
    (out / "board.json").write_text(json.dumps(board.to_dict(), indent=1) + "\n")
    Rs, ts = board_poses(rig, board, cfg)
    np.savez(out / "board_poses.npz", R=Rs, t=ts)
    for cam in rig:
        (out / "images" / cam.name).mkdir(parents=True, exist_ok=True)
    for f, v, img in render_sequence(rig, board, cfg, progress):
        cv2.imwrite(str(out / "images" / rig[v].name / f"{f:06d}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    scene = {"scene": "charuco", "frames": int(cfg.frames), "cameras": len(rig), "seed": int(cfg.seed),
             "board": board.to_dict(), "config": cfg.__dict__}
    (out / "scene.json").write_text(json.dumps(scene, indent=1) + "\n")
    return {"scene": "charuco", "out": str(out), "frames": int(cfg.frames), "cameras": len(rig),
            "seconds": round(time.perf_counter() - t0, 3)}
