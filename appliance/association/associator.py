"""The 4D association stage: multi-view 2D detections in, tracked 3D BODY25 skeletons out.

Per frame (Zhang et al., CVPR 2020): build the graph of 2D joint candidates (nodes) with
parsing (PAF), cross-view (epipolar) and temporal edges, enumerate and greedily assign
limb bundles to persons, triangulate each person, and update the tracks. The reported
skeletons then get their limbs fitted to fixed lengths (:mod:`appliance.association.limb_fit`,
the counterpart of the public release's skeleton solver); the tracks keep the triangulated
joints, so the fit never changes what is associated.

Inputs: :class:`~appliance.datasets.detections.ViewDetections` per camera (pixels,
OpenCV convention, raw PAF scores). Rays undo lens distortion as
:meth:`Camera.pixels_to_normalized` does (the same iteration, compiled). Output: :class:`Person3D` (world metres).
Works with any number of cameras, people and image sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.association import edges, limb_fit, solver, triangulation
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
        # pixels -> normalized coordinates: Camera.pixels_to_normalized for cameras with lens
        # distortion; the (identical) inverse-K map, compiled, for those without
        self._Kinv = np.ascontiguousarray(np.stack([np.linalg.inv(c.K) for c in cameras]))
        self._distorted = np.array([c.has_distortion for c in cameras], np.bool_)
        self._dist = np.ascontiguousarray(np.stack([np.asarray(c.dist, np.float64) for c in cameras]))
        pairs = body25.paf_pairs_array()
        self._paf_a = np.ascontiguousarray(pairs[:, 0])
        self._paf_b = np.ascontiguousarray(pairs[:, 1])
        j2p = [[p for p in range(len(pairs)) if j in pairs[p]] for j in range(J)]
        self._j2p_off = np.cumsum([0] + [len(x) for x in j2p]).astype(np.int64)
        self._j2o = np.asarray([pairs[p, 0] + pairs[p, 1] - j for j, x in enumerate(j2p) for p in x], np.int64)
        self._pairs = np.ascontiguousarray(pairs.astype(np.int64))
        depth = triangulation.tree_depths(np.asarray(body25.PARENTS, dtype=np.int64))
        hier = np.minimum(depth[self._paf_a], depth[self._paf_b]).astype(np.float64)
        self._hier = 1.0 - (hier / max(hier.max(), 1.0)) ** 4
        cfg = self.config
        self._params = np.concatenate([[cfg.w_epi, cfg.w_temp, cfg.w_paf, cfg.w_view, cfg.w_hier,
                                        cfg.view_count_welsch], self._hier]).astype(np.float64)
        self._min_paf = cfg.min_paf ** cfg.paf_power if cfg.min_paf > 0 else 0.0
        self._parents = np.asarray(body25.PARENTS, np.int64)
        self._limb_chains = limb_fit.chains_array()
        self._limb_template = limb_fit.template_array()
        self.tracker = Tracker(cfg)
        self._edges = edges.EdgeMatrixBuffer()
        self._last = None
        #: figures of the last step: ``bundles`` proposed, ``capped`` enumerations (greedy cover)
        self.stats: dict = {}

    def reset(self) -> None:
        """Forget all tracks (ids restart at 0)."""
        self.tracker.reset()
        self._last = None

    # ------------------------------------------------------------------------------
    def _pack(self, frame: MultiViewDetections):
        """Flatten one frame (see :mod:`appliance.association.edges` for the node layout)."""
        V = self.V
        if len(frame) != V:
            raise DataFormatError(f"detections: got {len(frame)} views, the rig has {V} cameras")
        joints = [x for vd in frame for x in vd.joints]
        pafs = [x for vd in frame for x in vd.pafs]
        if len(joints) != V * J or len(pafs) != V * body25.NUM_PAFS:
            for v, vd in enumerate(frame):
                vd.validate(f"detections view {v}")
        cnt = np.fromiter(map(len, joints), np.int64, V * J).reshape(V, J)
        uv = np.concatenate(joints) if len(joints) else np.zeros((0, 3))
        if uv.ndim != 2 or uv.shape[1] != 3:
            for v, vd in enumerate(frame):
                vd.validate(f"detections view {v}")
        paf_sizes = np.fromiter((x.size for x in pafs), np.int64, len(pafs))
        expected = (cnt[:, self._paf_a] * cnt[:, self._paf_b]).ravel()
        if not np.array_equal(paf_sizes, expected):
            bad = int(np.nonzero(paf_sizes != expected)[0][0])
            raise DataFormatError(
                f"detections view {bad // body25.NUM_PAFS}: PAF {bad % body25.NUM_PAFS} has "
                f"{paf_sizes[bad]} values, expected {expected[bad]}")
        paf_raw = np.concatenate([x.ravel() for x in pafs]).astype(np.float64, copy=False)
        uv = np.ascontiguousarray(uv, dtype=np.float64)
        if not np.isfinite(uv).all():
            raise DataFormatError("detections: non-finite joint coordinates or scores")
        off, node_view, node_joint, rays, paf_flat, paf_off = edges.prepare_nodes(
            uv, cnt, paf_raw, paf_sizes, self.config.paf_power, self._Kinv, self._R, self._distorted, self._dist)
        return cnt, off, uv, rays, node_view, node_joint, paf_flat, paf_off

    def step(self, frame: MultiViewDetections, visibility=None) -> list[Person3D]:
        """Associate one frame and return the reported tracks.

        Args:
            frame: one ViewDetections per camera, in rig order.
            visibility: optional :class:`~appliance.feedback.masks.FeedbackMasks` of the
                previous frame's tracks (one row per track, in ``tracker`` slot order), e.g.
                rendered from the fitted models; they reweight the temporal edges. Without it,
                ``config.feedback = 1`` renders the tracks' capsule proxies here.
        """
        cfg = self.config
        cnt, off, uv, rays, node_view, node_joint, paf_flat, paf_off = self._pack(frame)
        track_joints, track_valid = self.tracker.previous()
        T = track_joints.shape[0]
        bone_a, bone_b, bone_paf, boff = edges.limb_nodes(off, cnt, paf_flat, paf_off, self._paf_a,
                                                          self._paf_b, self._min_paf, cfg.max_limb_partners)
        E = self._edges.compute(off, cnt, rays, self._centers, cfg.max_epi_dist, bone_a, bone_b, bone_paf)
        temp = edges.temporal_edges(node_view, node_joint, rays, self._centers, track_joints, track_valid,
                                    cfg.max_temp_dist)
        if T and (visibility is not None or cfg.feedback):
            from appliance.feedback.masks import render_feedback, reweight_temporal_edges

            if visibility is None:
                visibility = render_feedback(self.cameras, np.where(track_valid[..., None], track_joints, np.nan),
                                             cfg.feedback_scale, cfg.feedback_falloff_px)
            if not hasattr(visibility, "tau") or not hasattr(visibility, "at"):
                raise DataFormatError(f"feedback masks: expected FeedbackMasks, got {type(visibility).__name__}")
            if len(visibility.tau) != self.V or any(len(t) != T for t in visibility.tau):
                raise DataFormatError(f"feedback masks: {[len(t) for t in visibility.tau]} tracks per view, "
                                      f"the associator has {T} tracks and {self.V} views")
            reweight_temporal_edges(temp, node_view, uv, visibility)
        pn, ptrk, alive, owner = solver.solve_bundles(
            T, off, cnt, boff, bone_a, bone_b, bone_paf, node_view, self._pairs, self._j2p_off, self._j2o, E, temp,
            self._params, cfg.min_check_count, cfg.min_assign_count, bool(cfg.maximal_bundles), track_valid,
            cfg.fragment_max_joints, cfg.max_bundles, cfg.track_claim, self.stats)
        scores = np.ascontiguousarray(uv[:, 2])
        X, conf, used = triangulation.triangulate_persons(pn, alive, node_view, rays, self._centers, scores,
                                                          cfg.min_views, cfg.triangulate_thresh)
        multi = used.sum(axis=2) >= 3  # joints trusted for bone-length statistics
        if T and cfg.single_view_confidence > 0:
            triangulation.complete_single_view(pn, alive, ptrk, X, conf, node_view, rays, self._centers, scores,
                                               self._parents, self.tracker.bone, track_joints, track_valid,
                                               cfg.single_view_confidence, cfg.bone_tolerance)
        X_raw = X.copy()  # the young tracks' bone statistics (Tracker.update)
        if T and cfg.bone_clamp > 0:
            # the clamped bones also feed the running bone lengths: a slowly adapting shape prior
            triangulation.clamp_bones(X, alive, ptrk, self._parents, self.tracker.bone, cfg.bone_clamp)
        person_id = self.tracker.update(X, conf, multi, ptrk, alive, X_raw=X_raw)
        self._last = (owner, person_id, cnt, off)
        slots = self.tracker.reported_slots()
        out = self.tracker.joints_of(slots)
        if cfg.limb_fit and len(slots):
            # on the reported skeletons only: the tracks (and so the temporal edges) keep the
            # triangulated joints
            xyz = np.ascontiguousarray(out[:, :, :3])
            limb_fit.fit_limbs(xyz, np.ascontiguousarray(out[:, :, 3]), np.ones(len(slots), np.bool_), slots,
                               self.tracker.bone, self._limb_template, self._limb_chains, cfg.limb_fit_sweeps,
                               limb_fit.MIN_SCALE_BONES)
            out[:, :, :3] = xyz
        return [Person3D(id=int(self.tracker.ids[s]), joints=j) for s, j in zip(slots, out)]

    @property
    def last_assignment(self) -> list[list[np.ndarray]]:
        """Per view, per joint: (n_j,) int array, the person id of each 2D candidate or -1."""
        if self._last is None:
            return []
        owner, person_id, cnt, off = self._last
        ids = np.where(owner >= 0, person_id[np.maximum(owner, 0)] if len(person_id) else -1, -1)
        return [[ids[off[v, j]: off[v, j] + cnt[v, j]] for j in range(J)] for v in range(self.V)]
