"""Simple closed meshes (world metres, outward winding) for tests and benchmarks.

:func:`synthetic_person` is a human-sized stand-in built from ellipsoids (head, torso,
limbs, hands, feet) with skin / shirt / trousers / shoe colours and about the vertex and
triangle count of a body model (~14k vertices, ~28k triangles at the default resolution).
It is not anatomically meaningful; it only gives the renderer a realistic load.
"""

from __future__ import annotations

import numpy as np

from appliance.render.mesh import Mesh

SKIN = (224, 172, 140)


def uv_ellipsoid(center, radii, n_lat: int = 16, n_lon: int = 24, axis=None):
    """Closed ellipsoid: vertices (V, 3) float32, faces (F, 3) int32 (outward winding).

    Args:
        center: (3,) metres. radii: (3,) semi-axes in metres along the local x, y, z.
        n_lat: rings from pole to pole (>= 2); n_lon: segments around (>= 3).
        axis: optional (3,) direction the local z axis is rotated onto (for limbs).

    V = (n_lat - 1) * n_lon + 2, F = 2 * n_lon * (n_lat - 1).
    """
    n_lat, n_lon = int(n_lat), int(n_lon)
    if n_lat < 2 or n_lon < 3:
        raise ValueError(f"uv_ellipsoid: need n_lat >= 2 and n_lon >= 3, got {n_lat}, {n_lon}")
    theta = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack([st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, (len(theta), n_lon))], -1).reshape(-1, 3)
    unit = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]])
    local = unit * np.asarray(radii, float)
    if axis is not None:
        local = local @ _rotation_z_to(np.asarray(axis, float)).T
    verts = local + np.asarray(center, float)
    faces = []
    top, bottom = 0, len(unit) - 1
    for j in range(n_lon):
        jn = (j + 1) % n_lon
        faces.append((top, 1 + j, 1 + jn))
    for i in range(n_lat - 2):
        r0, r1 = 1 + i * n_lon, 1 + (i + 1) * n_lon
        for j in range(n_lon):
            jn = (j + 1) % n_lon
            faces.append((r0 + j, r1 + j, r1 + jn))
            faces.append((r0 + j, r1 + jn, r0 + jn))
    last = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        jn = (j + 1) % n_lon
        faces.append((bottom, last + jn, last + j))
    return verts.astype(np.float32), np.asarray(faces, np.int32)


def box(center, size):
    """Closed axis-aligned box, 8 vertices, 12 triangles, outward winding (metres)."""
    c = np.asarray(center, float)
    h = np.asarray(size, float) / 2.0
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    verts = (c + corners * h).astype(np.float32)
    # corner index = 4*(x>0) + 2*(y>0) + (z>0)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = []
    for a, b, c_, d in quads:
        faces += [(a, b, c_), (a, c_, d)]
    return verts, np.asarray(faces, np.int32)


def subdivided_box(center, size, n: int = 8):
    """Closed box whose faces are each an n x n grid (small triangles; metres)."""
    c = np.asarray(center, float)
    h = np.asarray(size, float) / 2.0
    g = np.linspace(-1, 1, n + 1)
    verts, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a1, a2 = [a for a in range(3) if a != axis]
            uu, vv = np.meshgrid(g, g, indexing="ij")
            pts = np.zeros((n + 1, n + 1, 3))
            pts[..., axis] = sign
            pts[..., a1] = uu
            pts[..., a2] = vv
            base = sum(len(v) for v in verts)
            verts.append(pts.reshape(-1, 3))
            idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1) + base
            q0, q1, q2, q3 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            tri = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3),
                                  np.stack([q0, q2, q3], -1).reshape(-1, 3)])
            # (a1, a2, axis) right-handed? then (u, v) winding points along +axis
            right_handed = (a1, a2, axis) in ((0, 1, 2), (1, 2, 0), (2, 0, 1))
            if (sign > 0) != right_handed:
                tri = tri[:, ::-1]
            faces.append(tri)
    v = np.concatenate(verts) * h + c
    return v.astype(np.float32), np.concatenate(faces).astype(np.int32)


def mesh_from_parts(parts, instance: int) -> Mesh:
    """Merge ``[(vertices, faces, rgb), ...]`` into one :class:`Mesh`."""
    verts, faces, colors = [], [], []
    offset = 0
    for v, f, rgb in parts:
        verts.append(v)
        faces.append(f + offset)
        colors.append(np.broadcast_to(np.asarray(rgb, np.uint8), v.shape))
        offset += len(v)
    return Mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(colors), instance=instance)


def synthetic_person(position=(0.0, 0.0), yaw: float = 0.0, height: float = 1.75, instance: int = 0,
                     shirt=(40, 90, 200), trousers=(60, 60, 70), skin=SKIN, shoes=(30, 25, 25),
                     detail: int = 1) -> Mesh:
    """A standing human-sized ellipsoid figure on the floor (z = 0) at ``position`` (x, y metres).

    ``yaw`` (radians) turns it about the vertical; ``detail`` scales the tessellation
    (1: ~14k vertices / ~28k triangles; use a smaller value for tests).
    """
    s = height / 1.75
    # (center in body frame (x right, y forward, z up), radii, axis, colour, n_lat, n_lon)
    def seg(a, b, r):
        a, b = np.asarray(a, float), np.asarray(b, float)
        return (a + b) / 2, (r, r, np.linalg.norm(b - a) / 2 + r * 0.5), b - a

    spec = []
    spec.append(((0, 0, 1.62), (0.095, 0.11, 0.125), None, skin, 36, 48))  # head
    spec.append(((0, 0, 1.48), (0.055, 0.055, 0.07), None, skin, 20, 24))  # neck
    spec.append(((0, 0, 1.22), (0.19, 0.12, 0.27), None, shirt, 44, 64))  # torso
    spec.append(((0, 0, 0.93), (0.17, 0.11, 0.12), None, trousers, 28, 48))  # hips
    for side in (-1, 1):
        sh, el, wr = (side * 0.23, 0, 1.42), (side * 0.28, 0.02, 1.13), (side * 0.30, 0.06, 0.87)
        c, r, ax = seg(sh, el, 0.05)
        spec.append((c, r, ax, shirt, 30, 36))  # upper arm
        c, r, ax = seg(el, wr, 0.042)
        spec.append((c, r, ax, skin, 30, 36))  # forearm
        spec.append(((side * 0.31, 0.07, 0.80), (0.03, 0.045, 0.07), None, skin, 20, 24))  # hand
        hip, knee, ank = (side * 0.1, 0, 0.9), (side * 0.11, 0.01, 0.49), (side * 0.11, 0, 0.09)
        c, r, ax = seg(hip, knee, 0.075)
        spec.append((c, r, ax, trousers, 34, 40))  # thigh
        c, r, ax = seg(knee, ank, 0.055)
        spec.append((c, r, ax, trousers, 34, 40))  # shin
        spec.append(((side * 0.11, 0.06, 0.045), (0.05, 0.12, 0.045), None, shoes, 16, 24))  # foot
    cy, sy = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    pos = np.array([position[0], position[1], 0.0])
    parts = []
    for center, radii, axis, color, n_lat, n_lon in spec:
        n_lat = max(3, int(round(n_lat * detail * 0.9)))
        n_lon = max(4, int(round(n_lon * detail * 0.9)))
        v, f = uv_ellipsoid(np.asarray(center, float) * s, np.asarray(radii, float) * s, n_lat, n_lon, axis=axis)
        v = (v.astype(np.float64) @ Rz.T + pos).astype(np.float32)
        parts.append((v, f, color))
    return mesh_from_parts(parts, instance)


def _rotation_z_to(direction: np.ndarray) -> np.ndarray:
    """Rotation matrix taking +z onto ``direction``."""
    d = direction / np.linalg.norm(direction)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    c = float(z @ d)
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))
