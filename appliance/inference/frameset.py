"""All inference for one frame set (every view of one trigger), one batch per role.

:class:`FrameSetInference` owns the models of the roles and the crop tracking state:

1. ``body``: crops from the projections of the tracked 3D skeletons (:meth:`set_skeletons`),
   plus the person detector on the views where tracking gives no crop (and every
   ``detect_every`` frame sets on all views, for people who just came in); detector crops
   on a person that already has a crop are dropped. One ``pose_landmark_full`` batch for
   all crops of all views -> BODY25 candidates + crop-grouping PAFs per view
   (:mod:`appliance.inference.body`). A user OpenPose-style model (``body_kind =
   "openpose"``) instead runs once per view on the whole frame
   (:mod:`appliance.inference.openpose`).
2. ``face_landmarks``: one face crop per body crop whose face points are seen (or the
   previous landmarks of that person in that view), one ``face_landmark`` batch.
3. ``hand_keypoints`` / ``hand_regression`` / ``hand_box``: for the skeleton hand RoIs of a
   frame (:meth:`hands`), a crop per hand found in the RoI (the wrists of this frame's body
   landmarks inside the RoI, else the RoI square), one ``hand_landmark_lite`` batch that
   locates them, then ``hand_refine`` ``hand_landmark_full`` batches re-cropped on the
   previous pass's keypoints, which each hand's views first make consistent (triangulated and
   reprojected, :func:`appliance.inference.hands.multiview_points`). A hand seen in several
   views is located in its 3 best-shown views and run in its 2 best-located ones; every view
   then answers with its keypoints triangulated over those runs and projected there
   (:mod:`appliance.inference.hands`). Crops from the previous frame's hands were tried and
   scored worse on the studio (they lag the motion), also tracked in 3D.

Pixels are OpenCV pixels of each full camera image; 3D inputs are world metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from appliance.bootstrap.rois import wrist_index
from appliance.geometry.camera import triangulate_robust
from appliance.inference import body as B
from appliance.inference import face as F
from appliance.inference import hands as H
from appliance.inference.batching import RoleBatch
from appliance.inference.crops import Crop
from appliance.inference.engine import EngineConfig, Model, ModelError, check_model_file
from appliance.inference.models import DEFAULT_MODELS, MANIFEST, load_manifest, models_dir

#: role -> default model name (models manifest).
DEFAULT_ROLE_MODELS = {"person_detector": "pose_detection", "body": "pose_landmark_full",
                       "hand_locate": "hand_landmark_lite", "hand_keypoints": "hand_landmark_full",
                       "face_landmarks": "face_landmark"}
#: The roles whose batches are timed (heartbeat / benchmark names).
ROLES = ("person_detector", "body", "hand_locate", "hand_keypoints", "face_landmarks")


#: Weight, relative to its presence, of a view that was only located (not run through
#: ``hand_keypoints``) in the triangulation that answers a hand's views (``hand_consensus``).
LOCATED_WEIGHT = 0.3
#: Weight factor, in a hand's triangulations and view choice, of a view whose result lies off
#: the person's arm (``hand_arm_gate``): the network found another hand in that crop (0: left
#: out; 0.01, floored at 0.05 in the triangulation, gained half as much on duo_close).
OFF_ARM_WEIGHT = 0.0
#: Presence from which a located view counts as showing its hand (``hand_lift_near``).
LIFT_PRESENCE = 0.5


@dataclass
class InferenceSettings:
    """Settings of the frame set inference (defaults documented in services/inference.py)."""

    body_crop_scale: float = 1.0
    body_consensus: str = "outliers"
    body_consensus_residual: float = 0.02
    detect_every: int = 30
    detect_same_person: float = 0.08
    min_person_score: float = 0.2
    min_pose_flag: float = 0.5
    min_joint_score: float = 0.05
    hand_pose_scale: float = 4.0
    hand_pose_shift: float = 1.0
    hand_crop_scale: float = 1.6
    hand_refine: int = 1
    hand_multiview_views: int = 3
    hand_multiview_residual: float = 0.15
    hand_locate_views: int = 3
    hand_keypoint_views: int = 2
    hand_consensus: str = "unrun"
    hand_recheck: bool = True
    hand_arm_gate: float = 1.0
    hand_lift_near: float = 0.5
    face_pose_scale: float = 1.6
    face_track_scale: float = 1.5
    face_track: bool = False
    max_skeleton_age_s: float = 0.5
    max_batch: int = 32
    body_kind: str = "blazepose"
    user_models: dict = field(default_factory=dict)

    def __post_init__(self):
        for name, allowed in (("body_consensus", ("outliers", "all", "off")),
                              ("hand_consensus", ("all", "unrun", "off"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: one of {', '.join(allowed)}, got {getattr(self, name)!r}")


def load_role_models(cfg: EngineConfig, user_models: dict | None = None, root=None) -> dict[str, Model]:
    """The model of every role: the installed default (checked against the manifest) unless
    ``user_models[role] = {"path": ..., "sha256": ...?}`` names another ONNX file."""
    user_models = user_models or {}
    root = root or models_dir()
    manifest = load_manifest(root).get("models", {})
    out = {}
    for role, name in DEFAULT_ROLE_MODELS.items():
        if role in user_models:
            u = user_models[role]
            out[role] = Model(f"{role}:{u['path']}", u["path"], u.get("sha256"), cfg=cfg)
            continue
        entry = manifest.get(name)
        path = root / (entry["file"] if entry else f"{name}.onnx")
        if entry is None:
            check_model_file(path, None)     # names a missing file first
            raise ModelError(f"{path}: not in the models manifest {root / MANIFEST} (run `appliance models install`)")
        out[role] = Model(role, path, entry["sha256"], tuple(entry["input"][1:]), cfg=cfg)
    return out


@dataclass
class ViewBody:
    """One view's body result: landmarks per crop and the BODY25 message arrays."""

    landmarks: list
    joints: list
    pafs: list


class FrameSetInference:
    """Runs the roles over frame sets; keeps the crop tracking state between frame sets."""

    def __init__(self, models: dict[str, Model], settings: InferenceSettings | None = None):
        self.models = models
        self.s = settings or InferenceSettings()
        rng = {r: DEFAULT_MODELS[n].input_range for r, n in DEFAULT_ROLE_MODELS.items()}
        self.ranges = rng
        self._skeletons: tuple[np.ndarray, np.ndarray] | None = None   # (P, 25, 3) world m, ids
        self._skeletons_ns: int | None = None                            # their trigger time
        self._frame_sets = 0
        self._prev_faces: dict[tuple[int, int], np.ndarray] = {}        # (view, person) -> (68, 3)
        self._last_body: list[ViewBody] = []
        if self.s.body_kind == "openpose":
            from appliance.inference.openpose import OpenPoseDecoder

            self.openpose = OpenPoseDecoder()

    # -- tracking inputs ----------------------------------------------------------------------
    def set_skeletons(self, joints: np.ndarray, ids, t_ns: int | None = None) -> None:
        """Latest tracked skeletons: (P, 25, 3) world metres (NaN = missing), ids (P,);
        ``t_ns``: the trigger time of their frame (None: always fresh enough)."""
        self._skeletons = (np.asarray(joints, float).reshape(-1, 25, 3), np.asarray(ids, np.int64).reshape(-1))
        self._skeletons_ns = None if t_ns is None else int(t_ns)

    def skeletons_fresh(self, t_ns: int | None) -> bool:
        """Whether the latest skeletons may place the body crops of a frame set triggered at
        ``t_ns``: at most ``max_skeleton_age_s`` older (a live system that fell behind would
        otherwise crop where people were seconds ago: every crop misses, and the misses make
        ghost tracks that make more crops)."""
        if self._skeletons is None:
            return False
        if t_ns is None or self._skeletons_ns is None:
            return True
        return (int(t_ns) - self._skeletons_ns) * 1e-9 <= self.s.max_skeleton_age_s

    # -- body -------------------------------------------------------------------------------------
    def _skeleton_crops(self, camera, t_ns: int | None = None) -> list[Crop]:
        if not self.skeletons_fresh(t_ns):
            return []
        joints, ids = self._skeletons
        out = []
        for pid, j in zip(ids, joints):
            uv = camera.project(j)
            inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] > -0.2 * camera.width) & (uv[:, 0] < 1.2 * camera.width) \
                & (uv[:, 1] > -0.2 * camera.height) & (uv[:, 1] < 1.2 * camera.height)
            uv = np.where(inside[:, None], uv, np.nan)
            c = B.crop_from_points(uv, self.s.body_crop_scale)
            if c is not None:
                c.tag = int(pid)
                out.append(c)
        return out

    def _detect(self, images: list[np.ndarray], views: list[int]) -> dict[int, list[Crop]]:
        det = self.models["person_detector"]

        def decode(outputs, crops, metas):
            return [B.decode_person_detections(outputs["Identity"][k], outputs["Identity_1"][k], c,
                                               self.s.min_person_score) for k, c in enumerate(crops)]

        batch = RoleBatch(det, decode, self.ranges["person_detector"], self.s.max_batch)
        for v in views:
            h, w = images[v].shape[:2]
            batch.submit(images[v], Crop(np.array([w / 2.0, h / 2.0]), float(max(w, h))))
        return {v: [B.crop_from_detection(d) for d in dets] for v, dets in zip(views, batch.run())}

    def body(self, images: list[np.ndarray], cameras, t_ns: int | None = None) -> list[ViewBody]:
        """BODY25 candidates and PAFs of every view (``images[v]`` RGB uint8 of ``cameras[v]``);
        ``t_ns``: the frame set's trigger time (skeletons too old for it place no crops)."""
        self._frame_sets += 1
        if self.s.body_kind == "openpose":
            return self._body_openpose(images)
        crops = [self._skeleton_crops(cam, t_ns) for cam in cameras]
        need = [v for v in range(len(images)) if not crops[v]
                or (self.s.detect_every > 0 and self._frame_sets % self.s.detect_every == 1)]
        if need:
            for v, dcrops in self._detect(images, need).items():
                for d in dcrops:
                    # the same person: centres closer than detect_same_person x the larger side
                    # (two people side by side are ~0.15 of a crop apart; the detector's own
                    # NMS already merged its boxes of one person)
                    if all(np.linalg.norm(d.center - c.center) > self.s.detect_same_person * max(c.size, d.size)
                           for c in crops[v]):
                        crops[v].append(d)
        batch = RoleBatch(self.models["body"], lambda o, c, m: B.decode_landmarks(o, c), self.ranges["body"],
                          self.s.max_batch)
        for v, cs in enumerate(crops):
            for c in cs:
                batch.submit(images[v], c, v)
        results = batch.run()
        per_view: list[list] = [[] for _ in images]
        k = 0
        for v, cs in enumerate(crops):
            per_view[v] = _distinct_people(results[k:k + len(cs)])
            k += len(cs)
        if self.s.body_consensus != "off":
            self._body_consensus(per_view, cameras)
        out = []
        for lms in per_view:
            joints, pafs = B.body_view(lms, self.s.min_pose_flag, self.s.min_joint_score)
            out.append(ViewBody(lms, joints, pafs))
        self._last_body = out
        return out

    def _body_consensus(self, per_view: list[list[B.BodyLandmarks]], cameras) -> None:
        """BODY25 joints of each tracked person made consistent over the views (in place).

        The landmarks of the crops placed by one track (``crop.tag``) in at least 3 distinct
        views, pose flag >= ``min_pose_flag``, are triangulated per joint robustly (weights: the
        joint scores; :func:`appliance.geometry.camera.triangulate_robust`, errors in units of
        each crop's side); with ``body_consensus`` "outliers" a view's joint farther than
        ``body_consensus_residual`` x its crop side from the projection takes the projection
        (a limb taken for the other one, a joint guessed behind an occluder), with "all" every
        joint does. Detector crops (new people, no track) keep their own joints."""
        people: dict[int, list[tuple[int, B.BodyLandmarks]]] = {}
        for v, lms in enumerate(per_view):
            for lm in lms:
                tag = getattr(lm.crop, "tag", None)
                if tag is not None and lm.flag >= self.s.min_pose_flag:
                    people.setdefault(int(tag), []).append((v, lm))
        thr = self.s.body_consensus_residual
        for items in people.values():
            views = [v for v, _ in items]
            if len(items) < 3 or len(set(views)) != len(views):
                continue
            cams = [cameras[v] for v in views]
            xy = np.stack([c.pixels_to_normalized(lm.body25[:, :2]) for c, (_, lm) in zip(cams, items)])
            w = np.stack([np.maximum(lm.body25[:, 2], 0.05) for _, lm in items])
            Rt = np.stack([np.hstack([c.R, c.t[:, None]]) for c in cams])
            side = np.array([max(lm.crop.size, 1.0) for _, lm in items])
            scale = np.array([0.5 * (c.K[0, 0] + c.K[1, 1]) for c in cams]) / side
            X = triangulate_robust(xy, w, Rt, scale, thr)
            if X is None:
                continue
            for (_, lm), cam, sd in zip(items, cams, side):
                uv = cam.project(X)
                take = np.isfinite(uv).all(axis=1)
                if self.s.body_consensus == "outliers":
                    take &= np.linalg.norm(uv - lm.body25[:, :2], axis=1) > thr * sd
                lm.body25[take, :2] = uv[take]

    def _body_openpose(self, images):
        model = self.models["body"]
        out = []
        for img in images:
            joints, pafs = self.openpose.run(model, img)
            out.append(ViewBody([], joints, pafs))
        self._last_body = out
        return out

    # -- faces ------------------------------------------------------------------------------------
    def faces(self, images: list[np.ndarray], bodies: list[ViewBody]) -> list[list[F.FaceResult]]:
        """68 landmarks of every face seen by a body crop, per view."""
        batch = RoleBatch(self.models["face_landmarks"], lambda o, c, m: F.decode_faces(o, c, m),
                          self.ranges["face_landmarks"], self.s.max_batch)
        index = []
        for v, vb in enumerate(bodies):
            for lm in vb.landmarks:
                if lm.flag < self.s.min_pose_flag:
                    continue
                vis = lm.visibility[list(F.POSE_FACE_POINTS)]
                if vis.mean() < 0.5:
                    continue
                prev = (self._prev_faces.get((v, lm.crop.tag))
                        if (self.s.face_track and lm.crop.tag is not None) else None)
                c = F.crop_from_landmarks(prev, self.s.face_track_scale) if prev is not None else \
                    F.crop_from_pose(lm.points, self.s.face_pose_scale)
                batch.submit(images[v], c, float(vis.mean()))
                index.append((v, lm.crop.tag))
        results = batch.run()
        out: list[list] = [[] for _ in images]
        seen = set()
        for (v, tag), r in zip(index, results):
            out[v].append(r)
            if tag is not None:
                self._prev_faces[(v, tag)] = r.landmarks
                seen.add((v, tag))
        for key in [k for k in self._prev_faces if k not in seen]:
            del self._prev_faces[key]
        return out

    # -- hands ------------------------------------------------------------------------------------
    def hands(self, images: list[np.ndarray], rois_per_view: list, bodies: list[ViewBody] | None = None,
              cameras=None):
        """Answers to skeleton hand RoIs: per view a list of (roi, [HandResult, ...]).

        ``rois_per_view[v]``: :class:`appliance.bootstrap.rois.HandRoi` list of view v;
        ``bodies``: this frame's body results (default: the last :meth:`body` call);
        ``cameras``: the rig (CameraGroup). With it, a hand (one person's one side) seen in at
        least ``hand_multiview_views`` views is located in its ``hand_locate_views`` best
        views, re-cropped in every view on its located keypoints triangulated and reprojected,
        run through ``hand_keypoints`` in its ``hand_keypoint_views`` best-located views, and
        (``hand_consensus``) answered in every view with the projection of its keypoints
        triangulated over those runs (:func:`appliance.inference.hands.multiview_points`)."""
        bodies = bodies if bodies is not None else self._last_body
        batch = self._hand_batch("hand_keypoints")
        # the first pass only places the re-crop: the cheaper locate model when there is a re-crop
        use_locate = self.s.hand_refine >= 1 and "hand_locate" in self.models
        first = self._hand_batch("hand_locate") if use_locate else batch
        # one crop per hand: a wrist inside two RoIs (the person's two RoIs overlap when the hands
        # are close, or another person's RoI) is run once and answers both
        index: dict[tuple, int] = {}
        crops: list[tuple[int, Crop]] = []
        rank: list[float] = []     # how well a view shows the hand: crop side (px) x pose visibility
        slots = []          # (view, roi index, crop index)

        def crop_of(key, v, make) -> int:
            if key not in index:
                index[key] = len(crops)
                crop, r = make()
                crops.append((v, crop))
                rank.append(r)
            return index[key]

        for v, rois in enumerate(rois_per_view):
            lms = bodies[v].landmarks if v < len(bodies) else []
            for ri, roi in enumerate(rois):
                found = False
                for li, lm in enumerate(lms):
                    if lm.flag < self.s.min_pose_flag:
                        continue
                    for side in (0, 1):
                        idx = list(H.POSE_HAND_POINTS[side])
                        w, pk, ix = (lm.points[i] for i in idx)
                        if np.all(np.abs(w - roi.center) <= roi.radius):
                            slots.append((v, ri, crop_of((v, li, side), v, lambda w=w, pk=pk, ix=ix, lm=lm, idx=idx: (
                                c := H.crop_from_pose(w, pk, ix, self.s.hand_pose_scale, self.s.hand_pose_shift),
                                c.size * float(np.mean(lm.visibility[idx]))))))
                            found = True
                if not found:
                    slots.append((v, ri, crop_of((v, "roi", ri), v, lambda roi=roi: (
                        Crop(np.asarray(roi.center, float), 2.0 * roi.radius), 0.0))))
        groups, keys = [], []
        if cameras is not None:
            groups, slots, keys = self._hand_groups(crops, slots, rois_per_view, rank)
        arms = self._arm_points(cameras, crops, groups, keys)
        # the located views: all, but a grouped hand's best-shown hand_locate_views (and no crop
        # folded into another)
        located = {q for _, _, q in slots}
        if self.s.hand_locate_views > 0:
            for qs in groups:
                located -= set(sorted(qs, key=lambda q: -rank[q])[self.s.hand_locate_views:])
        located = sorted(located)
        for q in located:
            first.submit(images[crops[q][0]], crops[q][1])
        results: list[H.HandResult | None] = [None] * len(crops)
        for q, r in zip(located, first.run()):
            results[q] = r
        # refinement passes: re-crop every hand on its keypoints of this frame, made consistent
        # over its views (a crop from the previous frame lags the motion; one from the body
        # points is loose; one view's located keypoints put the centre ~6 % of the crop off)
        run = located
        for _ in range(int(self.s.hand_refine)):
            points = [r.crop_points if r is not None else None for r in results]
            on_arm = self._on_arm(groups, arms, results)
            weights = [[0.0 if results[q] is None else results[q].score * f for q, f in zip(qs, fs)]
                       for qs, fs in zip(groups, on_arm)]
            for qs, proj in zip(groups, self._multiview(cameras, crops, groups, results, "crop_points", weights)):
                if proj is not None:
                    for q, p in zip(qs, proj):
                        points[q] = p
            lifted = self._lift_single_views(cameras, crops, groups, keys, results, on_arm, points, rank)
            run = [q for q in sorted({q for _, _, q in slots}) if points[q] is not None]
            if self.s.hand_keypoint_views > 0:
                # a grouped hand runs in its best-located views only (presence x size, views
                # apart: each next one also weighted by the sine of its ray's angle to the others)
                best = {q for gi, (qs, fs) in enumerate(zip(groups, on_arm))
                        for q in (lifted[gi] if gi in lifted else self._pick_views(cameras, crops, qs, results, fs))}
                grouped = {q for qs in groups for q in qs}
                run = [q for q in run if q not in grouped or q in best]
            for q in run:
                batch.submit(images[crops[q][0]], H.crop_from_keypoints(points[q], self.s.hand_crop_scale))
            for q, r in zip(run, batch.run()):
                results[q] = r
        final, proj = set(run), None
        on_arm = self._on_arm(groups, arms, results)
        if groups and self.s.hand_refine >= 1 and self.s.hand_keypoint_views > 0:
            proj = self._final_projections(cameras, crops, groups, results, final, on_arm)
            extra = self._rechecks(groups, proj, results, final) if self.s.hand_recheck else []
            if extra:
                # a hand whose runs disagree: its other located views too (they outvote a wrong one)
                for q in extra:
                    batch.submit(images[crops[q][0]], H.crop_from_keypoints(points[q], self.s.hand_crop_scale))
                for q, r in zip(extra, batch.run()):
                    results[q] = r
                final |= set(extra)
                on_arm = self._on_arm(groups, arms, results)
                # again for the hands that had a recheck
                again = [g for g, qs in enumerate(groups) if set(qs) & set(extra)]
                for g, p in zip(again, self._final_projections(cameras, crops, [groups[g] for g in again], results,
                                                              final, [on_arm[g] for g in again])):
                    proj[g] = p
        if self.s.hand_consensus != "off" and groups:
            if proj is None:
                proj = self._final_projections(cameras, crops, groups, results, final, on_arm)
            self._answer_from_views(groups, results, final, proj, on_arm)
        out = [[(roi, []) for roi in rois] for rois in rois_per_view]
        for v, ri, q in slots:
            if results[q] is not None:
                out[v][ri][1].append(results[q])
        for v, rois in enumerate(rois_per_view):
            for ri, roi in enumerate(rois):
                # drop duplicates (two crops on the same hand) and keep the best first
                kept = []
                for r in sorted(out[v][ri][1], key=lambda r: -r.score):
                    if all(_iou(r.box, q.box) < 0.5 for q in kept):
                        kept.append(r)
                out[v][ri] = (roi, kept)
        return out

    def _hand_batch(self, role: str) -> RoleBatch:
        """A batch of a hand role (``hand_keypoints`` or ``hand_locate``) decoded as HandResults."""
        return RoleBatch(self.models[role], lambda o, c, m: H.decode_hands(o, c), self.ranges[role], self.s.max_batch)

    def _hand_groups(self, crops, slots, rois_per_view, rank) -> tuple[list[list[int]], list, list[tuple]]:
        """(groups, slots, keys): the crop indices of each hand (one person's one side) seen in at
        least ``hand_multiview_views`` distinct views, the slots with duplicates folded, and
        each group's (person id, side).

        A crop answering RoIs of two hands (hands close together) belongs to the hand whose RoI
        centre is nearest (relative to its radius); of a hand's crops in one view the best shown
        (``rank``) is in the group and one on the same place (centres within half its side) is
        not run: its slots answer with the kept crop."""
        if self.s.hand_multiview_views < 2:
            return [], slots, []
        near: dict[int, tuple[float, tuple]] = {}
        for v, ri, q in slots:
            roi = rois_per_view[v][ri]
            d = float(np.linalg.norm(crops[q][1].center - np.asarray(roi.center, float))) / max(float(roi.radius), 1e-6)
            if q not in near or d < near[q][0]:
                near[q] = (d, (int(roi.person), int(roi.side)))
        per_view: dict[tuple, dict[int, list[int]]] = {}
        for q in sorted(near):
            per_view.setdefault(near[q][1], {}).setdefault(crops[q][0], []).append(q)
        groups, keys, fold = [], [], {}
        for key, views in per_view.items():
            qs = []
            for v, cands in views.items():
                cands = sorted(cands, key=lambda q: -rank[q])
                qs.append(cands[0])
                for q in cands[1:]:
                    keep = crops[cands[0]][1]
                    if np.linalg.norm(crops[q][1].center - keep.center) < 0.5 * keep.size:
                        fold[q] = cands[0]
            if len(qs) >= self.s.hand_multiview_views:
                groups.append(qs)
                keys.append(key)
        return groups, list(dict.fromkeys((v, ri, fold.get(q, q)) for v, ri, q in slots)), keys

    def _arm_points(self, cameras, crops, groups, keys) -> list:
        """Per group, per view, the person's skeleton wrist projected there (px; None where the
        skeletons lack the person, the joint or ``hand_arm_gate`` is 0)."""
        out = []
        for qs, (pid, side) in zip(groups, keys):
            row = [None] * len(qs)
            wrist = self._skeleton_wrist(pid, side) if self.s.hand_arm_gate > 0 else None
            if wrist is not None:
                for i, q in enumerate(qs):
                    uv = cameras[crops[q][0]].project(wrist[None])[0]
                    row[i] = uv if np.all(np.isfinite(uv)) else None
            out.append(row)
        return out

    def _skeleton_wrist(self, pid: int, side: int) -> np.ndarray | None:
        """(3,) world m: the wrist of ``side`` of track ``pid`` in the latest skeletons (None
        where they lack the person or the joint)."""
        if self._skeletons is None or not np.any(self._skeletons[1] == pid):
            return None
        wrist = self._skeletons[0][int(np.flatnonzero(self._skeletons[1] == pid)[0]), wrist_index(side)]
        return wrist if np.all(np.isfinite(wrist)) else None

    def _on_arm(self, groups, arms, results) -> list[list[float]]:
        """Per group, per view, a weight factor: 1, or ``OFF_ARM_WEIGHT`` where the result's
        wrist lies farther than ``hand_arm_gate`` x its hand's side from the person's skeleton
        wrist (the crop held two hands, a handshake, and the network answered with the other)."""
        out = []
        for qs, row in zip(groups, arms):
            fs = []
            for q, wr in zip(qs, row):
                r = results[q]
                off = (r is not None and wr is not None and np.linalg.norm(r.keypoints[0, :2] - wr)
                       > self.s.hand_arm_gate * max(r.side_px, 1.0))
                fs.append(OFF_ARM_WEIGHT if off else 1.0)
            out.append(fs)
        return out

    def _lift_single_views(self, cameras, crops, groups, keys, results, on_arm, points, rank) -> dict[int, list[int]]:
        """Close interaction: re-crops of the hands that one located view alone shows.

        A grouped hand whose person's skeleton wrist is within ``hand_lift_near`` metres of a
        joint of another person's skeleton, and of whose located views exactly one (on the
        arm) has presence >= ``LIFT_PRESENCE``, is placed in its other views from that view:
        its located keypoints (``crop_points``) are lifted along their rays to the depth of the
        skeleton wrist in that camera plus the network's relative depths (world landmarks,
        metres) and projected (``points[q]``, in place). The weak views are left out: in a
        handshake they hold the other person's hand, and triangulated with them the hand lands
        at a wrong depth that the one good view cannot see. Returns, per such group (index),
        the two views to run ``hand_keypoints`` in: the good one and the other view that shows
        the hand best (``rank``)."""
        out: dict[int, list[int]] = {}
        if self.s.hand_lift_near <= 0 or self._skeletons is None or cameras is None:
            return out
        joints, ids = self._skeletons
        for gi, (qs, fs, (pid, side)) in enumerate(zip(groups, on_arm, keys)):
            good = [q for q, f in zip(qs, fs) if results[q] is not None and f == 1.0
                    and results[q].score >= LIFT_PRESENCE]
            wrist = self._skeleton_wrist(pid, side) if len(good) == 1 else None
            if wrist is None:
                continue
            near = np.linalg.norm(joints[ids != pid].reshape(-1, 3) - wrist, axis=1)
            if not np.any(near[np.isfinite(near)] < self.s.hand_lift_near):
                continue
            q0 = good[0]
            cam, r = cameras[crops[q0][0]], results[q0]
            depth = float(cam.world_to_camera(wrist[None])[0, 2]) + (r.world[:, 2] - r.world[0, 2])
            if np.any(depth <= 0):
                continue
            xy = cam.pixels_to_normalized(np.asarray(r.crop_points, float))
            X = (np.concatenate([xy * depth[:, None], depth[:, None]], axis=1) - cam.t) @ cam.R   # world m
            for q in qs:
                if q != q0:
                    uv = cameras[crops[q][0]].project(X)
                    if np.all(np.isfinite(uv)):
                        points[q] = uv
            rest = [q for q in qs if q != q0 and points[q] is not None]
            if rest:
                out[gi] = [q0, max(rest, key=lambda q: rank[q])]
        return out

    def _multiview(self, cameras, crops, groups, results, field: str, weights=None) -> list:
        """Per group the projection, into each of its views, of its results' ``field``
        keypoints triangulated (views without a result or of weight 0 left out)."""
        items = []
        for gi, qs in enumerate(groups):
            w = [0.0 if results[q] is None else (results[q].score if weights is None else weights[gi][i])
                 for i, q in enumerate(qs)]
            items.append(([crops[q][0] for q in qs],
                          [getattr(results[q], field) if results[q] is not None else np.zeros((21, 2)) for q in qs],
                          w, [results[q].side_px if results[q] is not None else 1.0 for q in qs]))
        # (a group has hand_multiview_views views; any two with a result triangulate it)
        return H.multiview_points(cameras, items, self.s.hand_multiview_residual, min_views=2)

    def _pick_views(self, cameras, crops, qs, results, on_arm=None) -> list[int]:
        """The ``hand_keypoint_views`` crops of a hand's located ones to run ``hand_keypoints``
        on: the best located first (presence x size, px), then greedily the one that maximises
        presence x size x the sine of the smallest angle between its ray to the hand (through
        its located wrist) and those of the views taken (two views side by side triangulate
        depth badly)."""
        factor = dict(zip(qs, on_arm if on_arm is not None else [1.0] * len(qs)))
        located = [q for q in qs if results[q] is not None]
        k = self.s.hand_keypoint_views
        if len(located) <= k:
            return located
        good = np.array([results[q].score * results[q].side_px * factor[q] for q in located])
        rays = []
        for q in located:
            cam = cameras[crops[q][0]]
            x = cam.pixels_to_normalized(np.asarray(results[q].crop_points[:1], float))[0]
            d = cam.R.T @ np.array([x[0], x[1], 1.0])
            rays.append(d / np.linalg.norm(d))
        rays = np.asarray(rays)
        taken = [int(np.argmax(good))]
        while len(taken) < k:
            cos = np.abs(rays @ rays[taken].T).max(axis=1)
            gain = good * np.sqrt(np.clip(1.0 - cos ** 2, 0.0, 1.0))
            gain[taken] = -1.0
            taken.append(int(np.argmax(gain)))
        return [located[i] for i in taken]

    def _final_projections(self, cameras, crops, groups, results, final: set, on_arm=None) -> list:
        """Per group, into each of its views, its final keypoints triangulated over the views (the
        views of the last pass at their presence, the views only located at ``LOCATED_WEIGHT`` x
        theirs) and projected (None: not triangulated)."""
        on_arm = on_arm if on_arm is not None else [[1.0] * len(qs) for qs in groups]
        weights = [[f * (results[q].score if q in final else LOCATED_WEIGHT * results[q].score)
                    if results[q] is not None else 0.0 for q, f in zip(qs, fs)] for qs, fs in zip(groups, on_arm)]
        return self._multiview(cameras, crops, groups, results, "keypoints", weights)

    def _rechecks(self, groups, projections, results, final: set) -> list[int]:
        """The located views not run yet of every hand whose views disagree: one of them (run or
        only located) has a median distance to the triangulation's projection above
        ``hand_multiview_residual`` x its hand's side, or there is no triangulation. (Two runs
        alone always nearly agree: an error along their epipolar line moves the point, not
        the residual; a third view is the check.)"""
        extra = []
        for qs, proj in zip(groups, projections):
            rest = [q for q in qs if q not in final and results[q] is not None]
            if not rest:
                continue
            bad = proj is None or any(
                np.median(np.linalg.norm(p - results[q].keypoints[:, :2], axis=1))
                > self.s.hand_multiview_residual * max(results[q].side_px, 1.0)
                for q, p in zip(qs, proj) if results[q] is not None)
            if bad:
                extra.extend(rest)
        return extra

    def _answer_from_views(self, groups, results, final: set, projections: list, on_arm=None) -> None:
        """Every view of a grouped hand answered from ``projections`` (:meth:`_final_projections`):
        a view the network did not run in gets a HandResult of ``source`` "views" (the hand's
        presence, handedness and world shape), and so does a view it ran in whose result lies off
        the person's arm (``on_arm``) while another run is on it; with ``hand_consensus`` "all"
        the views it ran in take the projected keypoints too."""
        on_arm = on_arm if on_arm is not None else [[1.0] * len(qs) for qs in groups]
        for qs, proj, fs in zip(groups, projections, on_arm):
            if proj is None:
                continue
            ran = [results[q] for q, f in zip(qs, fs) if q in final and results[q] is not None and f == 1.0]
            off = {q for q, f in zip(qs, fs) if f != 1.0} if ran else set()
            if not ran:
                ran = [results[q] for q in qs if q in final and results[q] is not None]
            if not ran:
                continue
            score = float(np.mean([r.score for r in ran]))
            right = float(np.mean([r.right_prob for r in ran]))
            for q, uv in zip(qs, proj):
                r = results[q]
                if r is None or q not in final or q in off:
                    lo, hi = uv.min(axis=0), uv.max(axis=0)
                    m = H.BOX_MARGIN * (hi - lo)
                    results[q] = H.HandResult(
                        np.concatenate([uv, np.full((21, 1), score)], axis=1), np.concatenate([lo - m, hi + m]),
                        score, right, ran[0].world, H.crop_from_keypoints(uv, self.s.hand_crop_scale),
                        float(np.ptp(uv, axis=0).max()), None, uv, "views")
                elif self.s.hand_consensus == "all":
                    r.keypoints = np.concatenate([uv, r.keypoints[:, 2:]], axis=1)

    def hands_on_crops(self, images: list[np.ndarray], crops_per_view: list[list[Crop]]) -> list[list]:
        """``hand_keypoints`` on given crops, one pass (no locate, no re-crop): per view a
        HandResult per crop. For evaluation: crops made from the ground-truth keypoints bound
        what better crop placement could give (``appliance eval inference --hand-crops
        ground-truth``)."""
        batch = self._hand_batch("hand_keypoints")
        for v, crops in enumerate(crops_per_view):
            for c in crops:
                batch.submit(images[v], c)
        results = iter(batch.run())
        return [[next(results) for _ in crops] for crops in crops_per_view]

    def timings(self) -> dict[str, dict[str, float]]:
        """{role: {batch size: median ms}} of the runs so far."""
        return {role: m.times.summary() for role, m in self.models.items()}


def _distinct_people(landmarks: list[B.BodyLandmarks], same: float = 0.05) -> list[B.BodyLandmarks]:
    """One view's body landmarks without a second answer for one person: of two crops whose
    BODY25 joints lie a median of less than ``same`` x the larger crop side apart (two crops on
    one person, or BlazePose answering with the neighbour of the person it was centred on), the
    one placed by a track is kept, else the surer one."""
    kept: list[B.BodyLandmarks] = []
    for lm in sorted(landmarks, key=lambda b: (getattr(b.crop, "tag", None) is None, -b.flag)):
        if all(np.median(np.linalg.norm(lm.body25[:, :2] - o.body25[:, :2], axis=1))
               >= same * max(lm.crop.size, o.crop.size) for o in kept):
            kept.append(lm)
    return kept


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    lo, hi = np.maximum(a[:2], b[:2]), np.minimum(a[2:], b[2:])
    inter = float(np.prod(np.clip(hi - lo, 0, None)))
    union = float(np.prod(a[2:] - a[:2]) + np.prod(b[2:] - b[:2])) - inter
    return inter / union if union > 0 else 0.0
