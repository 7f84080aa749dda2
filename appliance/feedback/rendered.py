"""Soft masks of the fitted body meshes in every view (the paper's feedback, from the models).

The feedback renderer (``services/feedback_renderer.py``) poses every fitted person of a
``smplx`` frame, rasterizes the meshes of all people together into every view with the
studio's z-buffer rasterizer (:mod:`appliance.render`; the depth buffer decides who is seen
where people overlap), at ``scale`` x the image size, and softens each person's instance
mask into the occupancy ``tau`` in [0, 1] (:func:`appliance.feedback.masks.soft_occupancy`:
1 inside, falling linearly to 0 ``falloff_px`` full-resolution pixels outside).

Pixel convention (the same as :mod:`appliance.feedback.masks`): mask pixel (u, v) at
``scale`` covers the full-resolution pixel centre ((u + 0.5) / scale - 0.5, ...), so the
small camera is the full one with ``fx, fy`` x scale and ``c' = (c + 0.5) scale - 0.5``
(distortion unchanged: it acts on normalized coordinates).

Compact form (:func:`masks_to_views` / :func:`masks_from_views`): per view, per person, the
box of non-zero occupancy and ``tau`` on it quantized to uint8 (255 = 1), keyed by track id.
"""

from __future__ import annotations

import numpy as np

from appliance.feedback.masks import FeedbackMasks, Occupancy, soft_occupancy
from appliance.geometry import Camera
from appliance.render import Mesh, Renderer


def scaled_camera(camera: Camera, scale: float) -> Camera:
    """``camera`` seen at ``scale`` x its image size (see the module's pixel convention)."""
    w, h = max(1, int(round(camera.width * scale))), max(1, int(round(camera.height * scale)))
    K = np.array(camera.K, dtype=np.float64)
    K[0, 0] *= scale
    K[0, 1] *= scale
    K[1, 1] *= scale
    K[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
    return Camera(camera.name, K, camera.R, camera.t, w, h, camera.dist)


def decimate_faces(faces: np.ndarray, keep: float) -> np.ndarray:
    """Every ``1/keep``-th face (``keep`` in (0, 1]; 1 = all). At mask resolution a body
    triangle is far under a pixel, so a regular subset of faces still covers the silhouette
    (the distance transform closes any pinholes within the fall-off)."""
    if not 0 < keep <= 1:
        raise ValueError(f"decimate_faces: keep must be in (0, 1], got {keep!r}")
    if keep >= 1:
        return faces
    step = 1.0 / keep
    idx = np.unique(np.floor(np.arange(0, len(faces), step)).astype(np.int64))
    return np.ascontiguousarray(faces[idx])


class MeshMaskRenderer:
    """Renders meshes (one per person) into a rig's views as soft occupancy masks.

    Args:
        cameras: the rig's cameras (full resolution).
        scale: mask size / image size (0.125: 128 x 128 masks of 1024 x 1024 views).
        falloff_px: distance (full-resolution pixels) over which tau falls from 1 to 0.
    """

    def __init__(self, cameras, scale: float = 0.125, falloff_px: float = 40.0):
        if not 0 < scale <= 1:
            raise ValueError(f"MeshMaskRenderer: scale must be in (0, 1], got {scale!r}")
        if not falloff_px >= 0:
            raise ValueError(f"MeshMaskRenderer: falloff_px must be >= 0, got {falloff_px!r}")
        self.scale = float(scale)
        self.falloff_px = float(falloff_px)
        self.cameras = [scaled_camera(c, self.scale) for c in cameras]
        self._renderers: dict[tuple[int, int], Renderer] = {}

    def _renderer(self, cam: Camera) -> Renderer:
        key = (cam.width, cam.height)
        r = self._renderers.get(key)
        if r is None:
            r = self._renderers[key] = Renderer(cam.width, cam.height, room=False, reuse_outputs=True)
        return r

    def instance_masks(self, meshes: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        """Per view, the (h, w) int16 index (into ``meshes``) of the person seen at each mask
        pixel, -1 where nobody (a copy)."""
        ms = [Mesh(v, f, np.zeros(3, np.uint8), instance=i) for i, (v, f) in enumerate(meshes)]
        return [self._renderer(cam).render_instance_depth(cam, ms).instance.copy() for cam in self.cameras]

    def render(self, meshes: list[tuple[np.ndarray, np.ndarray]]) -> FeedbackMasks:
        """Soft occupancy of every mesh (``(vertices (V, 3) metres world, faces (F, 3))``) in
        every view; row i of each view is mesh i (None where it is not seen)."""
        ms = [Mesh(v, f, np.zeros(3, np.uint8), instance=i) for i, (v, f) in enumerate(meshes)]
        tau, shapes = [], []
        for cam in self.cameras:
            ids = self._renderer(cam).render_instance_depth(cam, ms).instance
            tau.append(soft_occupancy(ids, len(meshes), self.falloff_px, self.scale))
            shapes.append((cam.height, cam.width))
        return FeedbackMasks(tau, shapes, self.scale)


def masks_to_views(masks: FeedbackMasks, ids, names) -> list[dict]:
    """The compact per-view form of ``masks`` (rows = track ``ids``) for the
    ``feedback_masks`` message: per view {camera, height, width, people: [{id, y0, x0, tau
    uint8 (h, w)}]}; people not seen in a view are left out of it."""
    out = []
    for v, name in enumerate(names):
        h, w = masks.shapes[v]
        people = []
        for tid, occ in zip(ids, masks.tau[v]):
            if occ is None:
                continue
            q = np.rint(np.clip(occ.tau, 0.0, 1.0) * 255.0).astype(np.uint8)
            people.append({"id": int(tid), "y0": int(occ.y0), "x0": int(occ.x0), "tau": q})
        out.append({"camera": str(name), "height": int(h), "width": int(w), "people": people})
    return out


def masks_from_views(views: list[dict], scale: float, track_ids) -> tuple[FeedbackMasks, np.ndarray]:
    """FeedbackMasks with one row per ``track_ids`` (tracker slot order) from the compact
    views, and (T,) bool: which tracks had a mask in at least one view (a track the message
    does not name gets None everywhere)."""
    track_ids = [int(t) for t in track_ids]
    slot = {t: i for i, t in enumerate(track_ids)}
    found = np.zeros(len(track_ids), bool)
    tau, shapes = [], []
    for view in views:
        row: list[Occupancy | None] = [None] * len(track_ids)
        for p in view["people"]:
            i = slot.get(int(p["id"]))
            if i is None:
                continue
            row[i] = Occupancy(int(p["y0"]), int(p["x0"]), np.asarray(p["tau"], np.float32) / 255.0)
            found[i] = True
        tau.append(row)
        shapes.append((int(view["height"]), int(view["width"])))
    return FeedbackMasks(tau, shapes, float(scale)), found
