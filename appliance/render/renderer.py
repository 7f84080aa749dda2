"""CPU renderer: RGB, instance mask and depth of people (+ the studio room) per camera view.

Conventions: meshes in world metres (z up); cameras are :class:`appliance.geometry.Camera`
(``x_cam = R X + t``, OpenCV pixels, pixel (u, v) centre at (u, v), distortion applied
to the vertices exactly as :meth:`Camera.project` does). Outputs per view:

- ``rgb`` (H, W, 3) uint8: Lambert-shaded vertex colours (one fixed world light +
  ambient), the room behind.
- ``instance`` (H, W) int16: the :attr:`Mesh.instance` of the visible mesh, -1 for room
  and background.
- ``depth`` (H, W) float32: camera-frame z in metres of the visible surface -- people *and*
  room (the room is geometry for depth and occlusion) -- ``inf`` where the ray meets
  nothing (above the walls, or everywhere without a room).

Rendering is deterministic and independent of the number of threads.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from dataclasses import dataclass

import numba
import numpy as np

from appliance.geometry.camera import Camera
from appliance.render import rasterizer as rz
from appliance.render.mesh import Mesh
from appliance.render.room import Room, render_room

#: Near clipping plane, metres of camera z.
DEFAULT_NEAR = 0.05
#: Cached room images are kept up to this many bytes in total.
ROOM_CACHE_BYTES = 256 * 2**20


@dataclass
class RenderResult:
    """One rendered view (see the module docstring for units).

    ``rgb`` is None for :meth:`Renderer.render_instance_depth`.
    """

    rgb: np.ndarray | None
    instance: np.ndarray
    depth: np.ndarray

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])


class Renderer:
    """Reusable renderer for ``width`` x ``height`` views.

    Args:
        width, height: image size in pixels; every camera rendered must have this size.
        room: True for the default :class:`Room`, a :class:`Room`, or False/None for none.
        near: near clipping distance (camera z, metres); triangles crossing it are clipped.
        cull_backfaces: skip back-facing triangles of meshes that are closed and
            consistently wound (checked once per faces array); identical images, less work.
            Open or inconsistently wound meshes are always drawn two-sided.
        threads: numba threads for the parallel kernels (default 1; None: numba's setting,
            i.e. all cores). Results do not depend on it. One thread is the default because
            the renderer shares the machine with the other services: on the 2-core dev box
            under load, 2 threads were 2-3x *slower* (OpenMP threads waiting on each other).
        reuse_outputs: return views of renderer-owned output buffers instead of fresh
            arrays (saves allocating ~9 MB per 1024^2 view); each call then overwrites the
            previous call's result, so copy what you keep.

    The scratch buffers (face ids, barycentrics, per-vertex and per-triangle arrays) are
    kept between calls; each call returns fresh output arrays unless ``reuse_outputs``.
    The room image and depth are cached per camera (keyed by its calibration), so a fixed
    rig pays for the room once per camera. A Renderer is not thread-safe: use one per thread.
    """

    def __init__(self, width: int, height: int, room: bool | Room | None = True, near: float = DEFAULT_NEAR,
                 cull_backfaces: bool = True, threads: int | None = 1, reuse_outputs: bool = False):
        if int(width) != width or int(height) != height or width < 1 or height < 1:
            raise ValueError(f"Renderer: width and height must be positive integers, got {width!r} x {height!r}")
        if not near > 0:
            raise ValueError(f"Renderer: near must be > 0 metres, got {near!r}")
        self.width = int(width)
        self.height = int(height)
        self.near = float(near)
        if room is True:
            room = Room()
        if room is not None and room is not False and not isinstance(room, Room):
            raise TypeError(f"Renderer: room must be True, False, None or a Room, got {type(room).__name__}")
        self.room: Room | None = room or None
        if threads is not None and not 1 <= int(threads) <= numba.config.NUMBA_NUM_THREADS:
            raise ValueError(f"Renderer: threads must be in [1, {numba.config.NUMBA_NUM_THREADS}], got {threads!r}")
        self.threads = None if threads is None else int(threads)
        self.cull_backfaces = bool(cull_backfaces)
        self.reuse_outputs = bool(reuse_outputs)
        self._outputs: tuple | None = None
        self._closed_cache: dict = {}
        self._face_id = np.full((self.height, self.width), -1, np.int32)  # kept all -1 between renders
        self._bary = np.empty((self.height, self.width, 2), np.float32)
        self._room_cache: OrderedDict = OrderedDict()
        self._vcap = 0
        self._tcap = 0
        self._ensure_capacity(1, 1)

    # -- public API -----------------------------------------------------------------
    def render(self, camera: Camera, meshes: list[Mesh]) -> RenderResult:
        """RGB + instance + depth of ``meshes`` (and the room) seen by ``camera``."""
        return self._render(camera, meshes, shaded=True)

    def render_instance_depth(self, camera: Camera, meshes: list[Mesh]) -> RenderResult:
        """Instance mask and depth only (no shading): the fast path for feedback/visibility."""
        return self._render(camera, meshes, shaded=False)

    def render_views(self, cameras, meshes: list[Mesh], shaded: bool = True) -> list[RenderResult]:
        """Render the same meshes into every camera (e.g. a CameraGroup), in camera order.

        With ``reuse_outputs`` the results would alias each other, so this always returns
        fresh arrays.
        """
        reuse, self.reuse_outputs = self.reuse_outputs, False
        try:
            draw = self.render if shaded else self.render_instance_depth
            return [draw(cam, meshes) for cam in cameras]
        finally:
            self.reuse_outputs = reuse

    def clear_cache(self) -> None:
        self._room_cache.clear()

    # -- internals ------------------------------------------------------------------
    def _ensure_capacity(self, nverts: int, nfaces: int) -> None:
        if nverts > self._vcap:
            cap = max(nverts, int(self._vcap * 1.5))
            self._uv = np.empty((cap, 2), np.float64)
            self._cam = np.empty((cap, 3), np.float64)
            self._ok = np.empty(cap, np.bool_)
            self._shaded = np.empty((cap, 3), np.float32)
            self._vcap = cap
        ntri = 2 * nfaces
        if ntri > self._tcap:
            cap = max(ntri, int(self._tcap * 1.5))
            self._coef = np.empty((cap, 9), np.float64)
            self._wv = np.empty((cap, 3), np.float64)
            self._bbox = np.empty((cap, 4), np.int32)
            self._attr = np.empty((cap, 9), np.float32)
            self._ident = np.empty(cap, np.bool_)
            self._parent = np.empty(cap, np.int32)
            self._tcap = cap

    def _room_images(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        key = (camera.width, camera.height, camera.K.tobytes(), camera.R.tobytes(),
               camera.t.tobytes(), camera.dist.tobytes())
        hit = self._room_cache.get(key)
        if hit is not None:
            self._room_cache.move_to_end(key)
            return hit
        images = render_room(camera, self.room)
        self._room_cache[key] = images
        per_entry = images[0].nbytes + images[1].nbytes
        while len(self._room_cache) > max(1, ROOM_CACHE_BYTES // per_entry):
            self._room_cache.popitem(last=False)
        return images

    def _is_closed(self, mesh: Mesh) -> bool:
        """Closed-and-oriented test, cached per faces array object (held by weak reference)."""
        faces = mesh.faces
        entry = self._closed_cache.get(id(faces))
        if entry is not None and entry[0]() is faces and entry[1] == mesh.num_vertices:
            return entry[2]
        closed = bool(rz.is_closed_oriented(faces, mesh.num_vertices))
        if len(self._closed_cache) > 256:
            self._closed_cache = {k: v for k, v in self._closed_cache.items() if v[0]() is not None}
        self._closed_cache[id(faces)] = (weakref.ref(faces), mesh.num_vertices, closed)
        return closed

    def _face_cull(self, meshes: list[Mesh]) -> np.ndarray:
        signs = []
        for m in meshes:
            sign = 0
            if self.cull_backfaces and self._is_closed(m):
                vol = rz.signed_volume(m.vertices, m.faces)
                sign = 1 if vol > 0 else (-1 if vol < 0 else 0)
            signs.append(sign)
        return np.repeat(np.array(signs, np.int8), [m.num_faces for m in meshes])

    def _check(self, camera: Camera, meshes) -> list[Mesh]:
        if not isinstance(camera, Camera):
            raise TypeError(f"Renderer: expected an appliance.geometry.Camera, got {type(camera).__name__}")
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError(f"Renderer: camera {camera.name!r} is {camera.width}x{camera.height} pixels, "
                             f"this renderer draws {self.width}x{self.height}")
        if isinstance(meshes, Mesh):
            meshes = [meshes]
        meshes = list(meshes)
        for i, m in enumerate(meshes):
            if not isinstance(m, Mesh):
                raise TypeError(f"Renderer: meshes[{i}] is a {type(m).__name__}, expected appliance.render.Mesh")
        return meshes

    def _render(self, camera: Camera, meshes, shaded: bool) -> RenderResult:
        meshes = self._check(camera, meshes)
        if self.threads is None:
            return self._render_impl(camera, meshes, shaded)
        previous = numba.get_num_threads()
        numba.set_num_threads(self.threads)
        try:
            return self._render_impl(camera, meshes, shaded)
        finally:
            numba.set_num_threads(previous)

    def _render_impl(self, camera: Camera, meshes: list[Mesh], shaded: bool) -> RenderResult:
        H, W = self.height, self.width
        if self.reuse_outputs:
            if self._outputs is None:
                self._outputs = (np.empty((H, W, 3), np.uint8), np.empty((H, W), np.int16),
                                 np.empty((H, W), np.float32))
            rgb, instance, depth = self._outputs
            rgb = rgb if shaded else None
        else:
            rgb = np.empty((H, W, 3), np.uint8) if shaded else None
            instance = np.empty((H, W), np.int16)
            depth = np.empty((H, W), np.float32)
        instance.fill(-1)
        if self.room is not None:
            room_rgb, room_depth = self._room_images(camera)
            np.copyto(depth, room_depth)
            if shaded:
                np.copyto(rgb, room_rgb)
        else:
            depth.fill(np.inf)
            if shaded:
                rgb.fill(0)
        meshes = [m for m in meshes if m.num_faces > 0]
        if not meshes:
            return RenderResult(rgb=rgb, instance=instance, depth=depth)

        if len(meshes) == 1:
            verts, faces = meshes[0].vertices, meshes[0].faces
        else:
            verts = np.concatenate([m.vertices for m in meshes])
            offsets = np.cumsum([0] + [m.num_vertices for m in meshes[:-1]])
            faces = np.concatenate([m.faces + np.int32(o) for m, o in zip(meshes, offsets)])
        face_instance = np.repeat(np.array([m.instance for m in meshes], np.int16),
                                  [m.num_faces for m in meshes])
        nv, nf = len(verts), len(faces)
        self._ensure_capacity(nv, nf)
        uv, cam, ok = self._uv[:nv], self._cam[:nv], self._ok[:nv]
        K = camera.K
        fx, fy, cx, cy, skew = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), float(K[0, 1])
        r2_limit = rz.distortion_r2_limit(camera.dist, W, H, K)
        rz.project_vertices(verts, camera.R, camera.t, fx, fy, cx, cy, skew, camera.dist, r2_limit, uv, cam, ok)
        face_cull = self._face_cull(meshes)
        ntri = rz.setup_triangles(faces, face_cull, uv, cam, ok, self.near, W, H, fx, fy, cx, cy, skew, camera.dist, r2_limit,
                                  self._coef, self._wv, self._bbox, self._attr, self._ident, self._parent)
        face_id = self._face_id
        rect = rz.covered_rect(ntri, self._bbox)
        if rect[0] > rect[1]:
            return RenderResult(rgb=rgb, instance=instance, depth=depth)
        rz.rasterize(ntri, self._coef, self._wv, self._bbox, self._attr, self._ident, self._parent,
                     self.near, rz.num_threads(), depth, face_id, self._bary)
        if shaded:
            shaded_colors = self._shaded[:nv]
            start = 0
            for m in meshes:
                rz.shade_vertices(m.vertices, m.faces, m.colors, rz.LIGHT_DIRECTION, rz.AMBIENT, rz.DIFFUSE,
                                  shaded_colors[start:start + m.num_vertices])
                start += m.num_vertices
            rz.resolve_shaded(face_id, self._bary, faces, shaded_colors, face_instance, rect, rgb, instance)
        else:
            rz.resolve_instance(face_id, face_instance, rect, instance)
        face_id[rect[2]:rect[3] + 1, rect[0]:rect[1] + 1] = -1
        return RenderResult(rgb=rgb, instance=instance, depth=depth)


def point_visibility(res: RenderResult, camera: Camera, points: np.ndarray, instance: int,
                     tolerance: float = 0.05) -> np.ndarray:
    """Which world points (N, 3) (metres) of person ``instance`` are visible in ``res``.

    A point is visible if it projects (with distortion, :meth:`Camera.project`) in front
    of the camera onto a pixel centre inside the image (nearest pixel) and is not
    occluded there: its camera z is at most the depth buffer + ``tolerance`` metres, or
    the pixel shows person ``instance`` itself (a joint inside its own body counts as
    visible unless another person or the room is in front). NaN points are not visible.

    Returns:
        (N,) bool.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"point_visibility: points must have shape (N, 3), got {pts.shape}")
    if (camera.width, camera.height) != (res.width, res.height):
        raise ValueError(f"point_visibility: camera {camera.name!r} is {camera.width}x{camera.height}, "
                         f"the render is {res.width}x{res.height}")
    uv, z = camera.project(pts, return_depth=True)
    with np.errstate(invalid="ignore"):
        u = np.rint(uv[:, 0])
        v = np.rint(uv[:, 1])
        inside = (np.isfinite(u) & np.isfinite(v) & (z > 0)
                  & (u >= 0) & (u <= res.width - 1) & (v >= 0) & (v <= res.height - 1))
    visible = np.zeros(len(pts), bool)
    idx = np.nonzero(inside)[0]
    if idx.size:
        ui = u[idx].astype(np.int64)
        vi = v[idx].astype(np.int64)
        buf = res.depth[vi, ui].astype(np.float64)
        own = res.instance[vi, ui] == int(instance)
        visible[idx] = (z[idx] <= buf + tolerance) | own
    return visible
