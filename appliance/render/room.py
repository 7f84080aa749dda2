"""The studio room (tiled floor and four walls), drawn exactly per pixel.

The room is an axis-aligned box in world metres: floor ``z = 0`` over
``|x| <= half_x, |y| <= half_y``, walls at ``x = +-half_x`` and ``y = +-half_y`` up to
``wall_height``, no ceiling (rays leaving over the walls see the background: depth inf).
Every pixel's viewing ray is undistorted exactly (the inverse of the camera's distortion,
by fixed-point iteration) and intersected with the box faces, so the room has correct
depth and texture under distortion whatever the size of its faces, and cameras may stand
inside or outside it. The result (RGB + depth per camera) is static, so the renderer
caches it per camera.

The default room is 7 m x 7 m: a ~6 m studio plus margin so that the default rig (cameras
on a 3 m circle, +-5 % jitter) stands inside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from appliance.render.rasterizer import _FAST, AMBIENT, DIFFUSE, LIGHT_DIRECTION


@dataclass(frozen=True)
class Room:
    """Room geometry and look (metres, RGB 0..255)."""

    half_x: float = 3.5
    half_y: float = 3.5
    wall_height: float = 3.0
    floor_tile: float = 0.5
    floor_colors: tuple[tuple[int, int, int], tuple[int, int, int]] = ((178, 168, 150), (112, 104, 94))
    wall_colors: tuple[tuple[int, int, int], ...] = ((196, 200, 206), (190, 198, 186), (204, 196, 188), (186, 192, 204))
    wall_panel: float = 1.0
    background_color: tuple[int, int, int] = (34, 34, 40)

    def __post_init__(self) -> None:
        for name in ("half_x", "half_y", "wall_height", "floor_tile", "wall_panel"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"Room.{name} must be a positive number of metres, got {v!r}")
        if len(self.wall_colors) != 4:
            raise ValueError("Room.wall_colors needs 4 colours (walls -x, +x, -y, +y)")

    def contains(self, point: np.ndarray) -> bool:
        """True if the world point (metres) is strictly inside the box."""
        x, y, z = (float(v) for v in point)
        return abs(x) < self.half_x and abs(y) < self.half_y and 0.0 < z < self.wall_height

    def arrays(self):
        dims = np.array([self.half_x, self.half_y, self.wall_height, self.floor_tile, self.wall_panel])
        floor = np.asarray(self.floor_colors, np.float64)
        walls = np.asarray(self.wall_colors, np.float64)
        bg = np.asarray(self.background_color, np.float64)
        return dims, floor, walls, bg


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _plane_hit(cz, dz, level):
    """Ray parameter where c + s d crosses coordinate ``level`` (inf if none ahead)."""
    if dz == 0.0:
        return np.inf
    s = (level - cz) / dz
    return s if s > 1e-9 else np.inf


@njit(cache=True, error_model="numpy", fastmath=_FAST, parallel=True)
def shade_room(width, height, K, dist, R, center, dims, floor_colors, wall_colors, background,
               light, ambient, diffuse, rgb, depth):
    """Fill ``rgb`` (H, W, 3) uint8 and ``depth`` (H, W) float32 (camera z, metres) with the room."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    skew = K[0, 1]
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    has_dist = k1 != 0.0 or k2 != 0.0 or p1 != 0.0 or p2 != 0.0 or k3 != 0.0
    hx, hy, hz, tile, panel = dims[0], dims[1], dims[2], dims[3], dims[4]
    Cx, Cy, Cz = center[0], center[1], center[2]
    for v in prange(height):
        for u in range(width):
            yd = (v - cy) / fy
            xd = (u - cx - skew * yd) / fx
            x = xd
            y = yd
            if has_dist:
                for _ in range(20):
                    r2 = x * x + y * y
                    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                    dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
                    dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
                    x_new = (xd - dx) / radial
                    y_new = (yd - dy) / radial
                    step = abs(x_new - x) + abs(y_new - y)
                    x = x_new
                    y = y_new
                    if step < 1e-12:
                        break
            # world direction with camera-z component 1: d = R^T (x, y, 1); s is then camera z
            dwx = R[0, 0] * x + R[1, 0] * y + R[2, 0]
            dwy = R[0, 1] * x + R[1, 1] * y + R[2, 1]
            dwz = R[0, 2] * x + R[1, 2] * y + R[2, 2]
            best = np.inf
            face = -1
            # floor
            s = _plane_hit(Cz, dwz, 0.0)
            if s < best:
                px = Cx + s * dwx
                py = Cy + s * dwy
                if abs(px) <= hx and abs(py) <= hy:
                    best = s
                    face = 0
            # walls: 1 (-x), 2 (+x), 3 (-y), 4 (+y)
            for wall in range(4):
                if wall < 2:
                    level = -hx if wall == 0 else hx
                    s = _plane_hit(Cx, dwx, level)
                else:
                    level = -hy if wall == 2 else hy
                    s = _plane_hit(Cy, dwy, level)
                if s < best:
                    px = Cx + s * dwx
                    py = Cy + s * dwy
                    pz = Cz + s * dwz
                    if 0.0 <= pz <= hz and ((wall < 2 and abs(py) <= hy) or (wall >= 2 and abs(px) <= hx)):
                        best = s
                        face = wall + 1
            if face < 0:
                depth[v, u] = np.inf
                for ch in range(3):
                    rgb[v, u, ch] = np.uint8(background[ch])
                continue
            depth[v, u] = best
            px = Cx + best * dwx
            py = Cy + best * dwy
            pz = Cz + best * dwz
            if face == 0:
                parity = (np.int64(np.floor(px / tile)) + np.int64(np.floor(py / tile))) & 1
                lam = light[2]
                base0, base1, base2 = floor_colors[parity, 0], floor_colors[parity, 1], floor_colors[parity, 2]
                tint = 1.0
            else:
                w = face - 1
                if w == 0:
                    lam = light[0]
                    along = py
                elif w == 1:
                    lam = -light[0]
                    along = py
                elif w == 2:
                    lam = light[1]
                    along = px
                else:
                    lam = -light[1]
                    along = px
                base0, base1, base2 = wall_colors[w, 0], wall_colors[w, 1], wall_colors[w, 2]
                # vertical panels with slightly alternating brightness, a darker skirting band
                tint = 1.0 if (np.int64(np.floor(along / panel)) & 1) == 0 else 0.93
                if pz < 0.12:
                    tint = 0.7
            if lam < 0.0:
                lam = 0.0
            shade = (ambient + diffuse * lam) * tint
            for ch in range(3):
                base = base0 if ch == 0 else (base1 if ch == 1 else base2)
                val = base * shade + 0.5
                rgb[v, u, ch] = np.uint8(val if val < 255.0 else 255.0)


def render_room(camera, room: Room) -> tuple[np.ndarray, np.ndarray]:
    """Room RGB (H, W, 3) uint8 and depth (H, W) float32 (camera z, metres; inf = background)."""
    rgb = np.empty((camera.height, camera.width, 3), np.uint8)
    depth = np.empty((camera.height, camera.width), np.float32)
    dims, floor, walls, bg = room.arrays()
    shade_room(camera.width, camera.height, camera.K, camera.dist, camera.R, camera.center,
               dims, floor, walls, bg, LIGHT_DIRECTION, AMBIENT, DIFFUSE, rgb, depth)
    return rgb, depth
