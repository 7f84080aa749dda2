"""The 4D association stage: multi-view 2D detections in, tracked 3D BODY25 skeletons out.

Per frame (Zhang et al., CVPR 2020): build the graph of 2D joint candidates (nodes) with
parsing (PAF), cross-view (epipolar) and temporal edges, enumerate and greedily assign
limb bundles to persons, triangulate each person, and update the tracks.

Inputs: :class:`~appliance.datasets.detections.ViewDetections` per camera (pixels,
OpenCV convention, raw PAF scores). Rays come from :meth:`Camera.pixels_to_normalized`,
so lens distortion is honoured. Output: :class:`Person3D` (world metres).
Works with any number of cameras, people and image sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.association import edges, solver, triangulation
from appliance.association.config import AssociationConfig
from appliance.association.tracking import Tracker
from appliance.datasets.detections import MultiViewDetections
from appliance.errors import DataFormatError
from appliance.geometry import CameraGroup
from appliance.skeletons import body25

J = body25.NUM_JOINTS


@dataclass
class Person3D:
    """One tracked person in one frame.

    Attributes:
        id: stable track id.
        joints: (25, 4) float64 BODY25: x, y, z in metres (dataset world frame) and a
            confidence in [0, 1]; a missing joint has NaN xyz and confidence 0.
    """

    id: int
    joints: np.ndarray


def _joint_depths() -> np.ndarray:
    """Depth of each BODY25 joint in the kinematic tree (root mid_hip = 0)."""
    depth = np.zeros(J, np.int64)
    for j in range(J):
        d, k = 0, j
        while body25.PARENTS[k] >= 0:
            k = body25.PARENTS[k]
            d += 1
        depth[j] = d
    return depth


class Associator:
    """Stateful per-frame 4D association over one camera rig.

    Args:
        cameras: the rig; view ``v`` of every frame is ``cameras[v]``.
        config: settings (defaults: :class:`AssociationConfig`).
    """

    def __init__(self, cameras: CameraGroup, config: AssociationConfig | None = None):
        self.cameras = cameras
        self.config = config or AssociationConfig()
        self.config.validate()
        self.V = len(cameras)
        self._R = np.ascontiguousarray(np.stack([c.R for c in cameras]))
        self._centers = np.ascontiguousarray(np.stack([c.center for c in cameras]))
        pairs = body25.paf_pairs_array()
        self._paf_a = np.ascontiguousarray(pairs[:, 0])
        self._paf_b = np.ascontiguousarray(pairs[:, 1])
        j2p = [[p for p in range(len(pairs)) if j in pairs[p]] for j in range(J)]
        self._j2p_off = np.cumsum([0] + [len(x) for x in j2p]).astype(np.int64)
        self._j2p_idx = np.asarray([p for x in j2p for p in x], np.int64)
        depth = _joint_depths()
        hier = np.minimum(depth[self._paf_a], depth[self._paf_b]).astype(np.float64)
        self._hier = 1.0 - (hier / max(hier.max(), 1.0)) ** 4
        cfg = self.config
        self._w = np.array([cfg.w_epi, cfg.w_temp, cfg.w_paf, cfg.w_view, cfg.w_hier], np.float64)
        self._min_paf = cfg.min_paf ** cfg.paf_power if cfg.min_paf > 0 else 0.0
        self._parents = np.asarray(body25.PARENTS, np.int64)
        self.tracker = Tracker(cfg)
        self._last = None

    def reset(self) -> None:
        """Forget all tracks (ids restart at 0)."""
        self.tracker.reset()
        self._last = None

    # ------------------------------------------------------------------------------
    def _pack(self, frame: MultiViewDetections):
        V = self.V
        if len(frame) != V:
            raise DataFormatError(f"detections: got {len(frame)} views, the rig has {V} cameras")
        cnt = np.empty((V, J), np.int64)
        uv_views, xy_views, paf_views, paf_sizes = [], [], [], []
        for v, vd in enumerate(frame):
            if len(vd.joints) != J or len(vd.pafs) != body25.NUM_PAFS:
                raise DataFormatError(f"detections view {v}: expected 25 joints and 26 PAFs")
            for j in range(J):
                cnt[v, j] = len(vd.joints[j])
            uv = np.concatenate(vd.joints) if cnt[v].sum() else np.zeros((0, 3))
            uv_views.append(uv)
            xy_views.append(self.cameras[v].pixels_to_normalized(uv[:, :2]))
            paf_views.extend(p.ravel() for p in vd.pafs)
        sizes = (cnt[:, self._paf_a] * cnt[:, self._paf_b]).ravel()
        paf_flat = np.concatenate(paf_views) if paf_views else np.zeros(0)
        if paf_flat.size != sizes.sum() or any(x.size != s for x, s in zip(paf_views, sizes)):
            bad = next(i for i, (x, s) in enumerate(zip(paf_views, sizes)) if x.size != s)
            raise DataFormatError(
                f"detections view {bad // body25.NUM_PAFS}: PAF {bad % body25.NUM_PAFS} has "
                f"{paf_views[bad].size} values, expected {sizes[bad]}")
        paf_off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).reshape(V, body25.NUM_PAFS).astype(np.int64)
        paf_flat = np.power(np.maximum(paf_flat, 0.0), self.config.paf_power)
        off = np.concatenate([[0], np.cumsum(cnt.ravel())[:-1]]).reshape(V, J).astype(np.int64)
        uv = np.concatenate(uv_views)
        xy = np.ascontiguousarray(np.concatenate(xy_views))
        node_view = np.repeat(np.arange(V, dtype=np.int64), cnt.sum(axis=1))
        node_joint = np.tile(np.arange(J, dtype=np.int64), V).repeat(cnt.ravel())
        if not np.all(np.isfinite(uv)):
            raise DataFormatError("detections: non-finite joint coordinates")
        return cnt, off, uv, xy, node_view, node_joint, paf_flat, paf_off

    def step(self, frame: MultiViewDetections, visibility=None) -> list[Person3D]:
        """Associate one frame and return the reported tracks.

        Args:
            frame: one ViewDetections per camera, in rig order.
            visibility: optional per-view soft masks from the feedback stage (accepted,
                currently unused).
        """
        cfg = self.config
        cnt, off, uv, xy, node_view, node_joint, paf_flat, paf_off = self._pack(frame)
        N = uv.shape[0]
        rays = edges.world_rays(xy, node_view, self._R)
        track_joints, track_valid = self.tracker.previous()
        T = track_joints.shape[0]
        epi, eoff, jloc, jn = edges.epipolar_edges(off, cnt, rays, self._centers, cfg.max_epi_dist)
        temp = edges.temporal_edges(node_view, node_joint, rays, self._centers, track_joints, track_valid,
                                    cfg.max_temp_dist)
        bone_a, bone_b, bone_paf, boff = edges.limb_nodes(off, cnt, paf_flat, paf_off, self._paf_a,
                                                          self._paf_b, self._min_paf)
        pn, ptrk, alive, owner = solver.solve_bundles(
            self.V, J, T, N, off, cnt, node_view, boff, bone_a, bone_b, bone_paf, self._paf_a, self._paf_b,
            paf_flat, paf_off, self._j2p_off, self._j2p_idx, epi, eoff, jloc, jn, temp, self._hier, self._w,
            cfg.view_count_welsch, cfg.min_check_count, cfg.min_assign_count, bool(cfg.maximal_bundles))
        scores = np.ascontiguousarray(uv[:, 2])
        X, conf, used = triangulation.triangulate_persons(pn, alive, node_view, rays, self._centers, scores,
                                                          cfg.min_views, cfg.triangulate_thresh)
        multi = used.sum(axis=2) >= 3  # joints trusted for bone-length statistics
        if T and cfg.single_view_confidence > 0:
            triangulation.complete_single_view(pn, alive, ptrk, X, conf, node_view, rays, self._centers, scores,
                                               self._parents, self.tracker.bone, track_joints, track_valid,
                                               cfg.single_view_confidence, cfg.bone_tolerance)
        person_id = self.tracker.update(X, conf, multi, ptrk, alive)
        self._last = (owner, person_id, cnt, off)
        return [Person3D(id=i, joints=j) for i, j in self.tracker.reported()]

    @property
    def last_assignment(self) -> list[list[np.ndarray]]:
        """Per view, per joint: (n_j,) int array, the person id of each 2D candidate or -1."""
        if self._last is None:
            return []
        owner, person_id, cnt, off = self._last
        ids = np.where(owner >= 0, person_id[np.maximum(owner, 0)] if len(person_id) else -1, -1)
        return [[ids[off[v, j]: off[v, j] + cnt[v, j]] for j in range(J)] for v in range(self.V)]
