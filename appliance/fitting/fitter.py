"""Two-stage total fitting of tracked people (the paper's section "Two-stage Parametric Fitting").

Per frame and person, warm-started from the person's previous frame:

- **Stage 1, local initialization**: body pose, global orientation and translation from the
  tracked 3D skeleton (E_b3d + E_pri + temporal); each hand's finger pose is set to the pose
  regression of the view with the highest zeta + xi (the bootstrap picks it). The shape is
  estimated from the skeleton's bone lengths over the track's first frames, then held
  (:mod:`appliance.fitting.shape`).
- **Stage 2, total optimization**: E_b3d + E_h2d + E_f2d + E_pri + E_theta,h + E_eps +
  temporal over every parameter; the 2D terms are summed over every view where the part was
  associated, hands weighted per view by (zeta + xi) / 2 and each keypoint by its score; the
  face landmarks drive the head, and the expression (anny: jaw opening and the other ARKit
  blendshapes).

Both stages are Levenberg-Marquardt on the Gauss-Newton normal equations with analytic
Jacobians (:mod:`appliance.fitting.kinematics`), robust (Cauchy) residual weights, batched
over the people of the frame. Everything is arrays in, arrays out.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from numba import njit

from appliance.fitting.config import FittingConfig
from appliance.fitting.kinematics import BodyShape, Kinematics, ShapeBatch, matrix_to_rotvec
from appliance.fitting.layout import ParamLayout, make_layout
from appliance.fitting.observations import FitResult, PersonObservation
from appliance.skeletons import body25 as B25

#: A new track's shape is estimated at these frames of it (from the median bone lengths so far)
#: and at its ``shape_frames``-th, then held: by the third frame the association's young-track
#: bone medians have outvoted a bad first frame (duo_close on the real networks: body 35.8 ->
#: 29.5 mm; Shelf fitted PCP unchanged; re-estimating at every one of the first 10 frames, or
#: at frames 1, 3, 6, lost 1-3 parts on Shelf).
SHAPE_FRAMES_AT = (1, 3)
#: landmark blocks of the fitter's landmark set, in order
BLOCKS = (("body25", 25), ("left_hand", 21), ("right_hand", 21), ("face68", 68))


def landmark_set(model):
    """BODY25 + left hand 21 + right hand 21 + face 68 as one regressor over the model's points."""
    from appliance.bodymodels.landmarks import concat

    regs = model_regressors(model)
    return concat([regs[name] for name, _ in BLOCKS])


def model_regressors(model) -> dict:
    """The landmark regressors of a backend: body25, left_hand, right_hand, face68, smplx55."""
    if hasattr(model, "regressors"):
        return model.regressors()
    from appliance.skeletons.face68 import face68_regressor
    from appliance.skeletons.hand21 import hand21_regressor
    from appliance.skeletons.smplx_layout import body25_regressor, smplx_regressor

    return {"body25": body25_regressor(model), "left_hand": hand21_regressor(model, "L"),
            "right_hand": hand21_regressor(model, "R"), "face68": face68_regressor(model),
            "smplx55": smplx_regressor(model)}


def canonical_axes(model) -> tuple[tuple[str, float], ...]:
    """What the body model's canonical x, y, z axes point at: anny x = own left, y = back,
    z = up; SMPL-X x = own left, y = up, z = forward."""
    if model.name == "anny":
        return (("left", 1.0), ("forward", -1.0), ("up", 1.0))
    return (("left", 1.0), ("up", 1.0), ("forward", 1.0))


def _block_slices() -> dict[str, slice]:
    out, start = {}, 0
    for name, n in BLOCKS:
        out[name] = slice(start, start + n)
        start += n
    return out


BLOCK = _block_slices()
NUM_LANDMARKS = sum(n for _, n in BLOCKS)


@dataclass
class TrackState:
    shape: BodyShape
    shape_out: BodyShape
    x: np.ndarray
    last_frame: int
    frames: int = 0
    shape_final: bool = False
    #: bone lengths of the first frames (frames x pairs), for the shape
    lengths: list = field(default_factory=list)
    #: the shape without the detector offsets; (K, 3) rest-frame landmark offsets (metres),
    #: their per-frame samples and whether they are held (config offset_frames)
    shape_base: BodyShape | None = None
    offsets: np.ndarray | None = None
    offset_samples: list = field(default_factory=list)
    offsets_final: bool = False


@njit(cache=True)
def _pixel_terms(L, ob, ol, ov, uv, w, R, t, K, sp2, E, Lam, g3):
    """The 2D keypoint terms, added in place: per observation i (person ob, landmark ol, camera
    ov, ideal pixel uv, weight w) the Cauchy energy w sp2 log(1 + |e|^2 / sp2) of the
    reprojection error e (pixels) to E[b], and its Gauss-Newton information wr A^T A and
    gradient wr A^T e to Lam[b, l], g3[b, l] (A = d pixel / d landmark, wr the Cauchy weight)."""
    for i in range(ob.shape[0]):
        b, l, v = ob[i], ol[i], ov[i]
        X = L[b, l]
        x = R[v, 0, 0] * X[0] + R[v, 0, 1] * X[1] + R[v, 0, 2] * X[2] + t[v, 0]
        y = R[v, 1, 0] * X[0] + R[v, 1, 1] * X[1] + R[v, 1, 2] * X[2] + t[v, 1]
        z = R[v, 2, 0] * X[0] + R[v, 2, 1] * X[1] + R[v, 2, 2] * X[2] + t[v, 2]
        z = max(z, 1e-3)
        fx, fy = K[v, 0, 0], K[v, 1, 1]
        e0 = fx * x / z + K[v, 0, 2] - uv[i, 0]
        e1 = fy * y / z + K[v, 1, 2] - uv[i, 1]
        d2 = e0 * e0 + e1 * e1
        E[b] += w[i] * sp2 * np.log1p(d2 / sp2)
        wr = w[i] / (1.0 + d2 / sp2)
        # A = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]] R
        a00, a02 = fx / z, -fx * x / (z * z)
        a11, a12 = fy / z, -fy * y / (z * z)
        A0 = np.empty(3)
        A1 = np.empty(3)
        for k in range(3):
            A0[k] = a00 * R[v, 0, k] + a02 * R[v, 2, k]
            A1[k] = a11 * R[v, 1, k] + a12 * R[v, 2, k]
        for r in range(3):
            for s in range(3):
                Lam[b, l, r, s] += wr * (A0[r] * A0[s] + A1[r] * A1[s])
            g3[b, l, r] += wr * (A0[r] * e0 + A1[r] * e1)


def warm_up_kernels() -> None:
    """Compile (or load from numba's cache) the fitter's kernels with the argument types it
    passes (``appliance warmup`` runs it)."""
    from appliance.fitting.kinematics import warm_up_kernels as kinematics_kernels

    kinematics_kernels()
    one = np.zeros(1, np.int64)
    _pixel_terms(np.ones((1, 1, 3)), one, one, one, np.zeros((1, 2)), np.ones(1), np.eye(3)[None], np.ones((1, 3)),
                 np.eye(3)[None], 64.0, np.zeros(1), np.zeros((1, 1, 3, 3)), np.zeros((1, 1, 3)))


class Cameras2D:
    """Per-camera projection data of the ideal pinhole (undistorted) cameras."""

    def __init__(self, cameras):
        self.cameras = list(cameras)
        self.R = np.stack([c.R for c in self.cameras]).astype(np.float64)
        self.t = np.stack([np.asarray(c.t, dtype=np.float64).reshape(3) for c in self.cameras])
        self.K = np.stack([c.K for c in self.cameras]).astype(np.float64)

    def undistort(self, v: int, uv: np.ndarray) -> np.ndarray:
        return self.cameras[v].undistort_pixels(uv)


@dataclass
class _Obs2D:
    """Flat 2D observations of a batch: person, landmark, camera, ideal pixel, weight, scale."""

    b: np.ndarray
    l: np.ndarray
    v: np.ndarray
    uv: np.ndarray
    w: np.ndarray

    @classmethod
    def empty(cls):
        z = np.zeros(0, dtype=np.int64)
        return cls(z, z, z, np.zeros((0, 2)), np.zeros(0))


class TotalFitter:
    """Fits every tracked person of each frame (see module docstring).

    ``cameras``: a :class:`appliance.geometry.camera.CameraGroup` (or list of cameras), or
    None to build the fitter before the rig is known (:meth:`set_cameras` before fitting);
    ``config``: :class:`appliance.fitting.config.FittingConfig`; ``model``: a body-model
    backend (default: anny, :func:`appliance.bodymodels.anny_model.load_anny_model`).
    """

    def __init__(self, cameras, config: FittingConfig | None = None, model=None):
        from appliance.fitting.shape import ShapeEstimator

        if model is None:
            from appliance.bodymodels.anny_model import load_anny_model

            model = load_anny_model()
        self.model = model
        self.config = config or FittingConfig()
        has_jaw = "jaw" in model.bone_labels
        self.layout: ParamLayout = make_layout(len(model.expression_labels), has_jaw)
        regs = model_regressors(model)
        from appliance.bodymodels.landmarks import concat

        self.kin = Kinematics(model, concat([regs[n] for n, _ in BLOCKS]), self.layout)
        self.kin_out = Kinematics(model, regs["smplx55"], self.layout)
        from appliance.fitting.kinematics import plan_blocks

        self.blocks = dict(zip((n for n, _ in BLOCKS),
                               plan_blocks(self.kin, [np.r_[BLOCK[n]] for n, _ in BLOCKS])))
        self.shapes = ShapeEstimator(model, self.kin, self.config.lambda_beta, self.config.lambda_b3d)
        self.cams = Cameras2D(cameras) if cameras is not None else None
        self.tracks: dict[int, TrackState] = {}
        self._prior_w = self._prior_weights()

    # ------------------------------------------------------------------ set-up
    def set_cameras(self, cameras) -> None:
        self.cams = Cameras2D(cameras)

    def warm_up(self) -> None:
        """Pay the first fit's one-off costs now (lazy imports, the shape estimator's rest
        bodies, first use of the model's tensors: ~3 s of CPU for anny) with one fit of a
        synthetic person -- the default shape in its rest pose, 3D joints only, no 2D views,
        so no cameras are needed -- then forget it. A live service does this before it goes on
        the bus (appliance.service.base.Service.prepare)."""
        from appliance.fitting.threads import single_threaded_blas

        self.shapes.warm_up()
        shape = self.kin.body_shape(self.shapes.default_rest())
        pts = self.kin.points(ShapeBatch.stack([shape]), np.zeros((1, self.layout.size)))[0]
        joints = np.c_[pts[BLOCK["body25"]], np.ones(25)]
        with single_threaded_blas():
            self._fit(0, [PersonObservation(0, joints)])
        self.tracks.clear()

    def reset(self) -> None:
        """Forget every track: the track ids started again (a new tracking epoch), so an id
        seen from now on is a new person, with a new shape and no motion history."""
        self.tracks.clear()

    def renumber(self, frame: int) -> None:
        """The frame numbering started over (a trigger box restarted) and ``frame`` comes next:
        every track is kept (the ids did not change) with its age in frames, so it is still
        forgotten ``forget_after_frames`` after it was last seen."""
        newest = max((st.last_frame for st in self.tracks.values()), default=None)
        if newest is None:
            return
        shift = int(frame) - 1 - newest
        for st in self.tracks.values():
            st.last_frame += shift

    def _prior_weights(self) -> np.ndarray:
        """Per-parameter weight of the zero-mean pose prior and expression prior."""
        c, lay = self.config, self.layout
        w = np.zeros(lay.size)
        body = np.full((21, 3), c.lambda_pri / c.prior_sigma_rad ** 2)
        from appliance.fitting.layout import BODY_JOINTS

        for i, name in enumerate(BODY_JOINTS):
            if name.endswith("collar"):
                body[i] = c.lambda_pri / c.collar_sigma_rad ** 2
            if name.endswith("_foot"):
                body[i] = 1.0  # not estimated: held at zero
        w[lay.slice("body_pose")] = body.reshape(-1)
        w[lay.slice("leye_pose")] = c.lambda_pri
        w[lay.slice("reye_pose")] = c.lambda_pri
        w[lay.slice("expression")] = c.lambda_eps
        if lay.has_jaw:
            w[lay.slice("jaw_pose")] = c.lambda_pri
        return w

    def _new_track(self, obs: PersonObservation, frame: int) -> TrackState:
        rest = self.shapes.default_rest()
        shape = self.kin.body_shape(rest)
        st = TrackState(shape, self.kin_out.body_shape(rest), np.zeros(self.layout.size), frame,
                        shape_base=shape, offsets=np.zeros((NUM_LANDMARKS, 3)))
        st.x = self._initial_params(st.shape, obs.joints)
        return st

    def _initial_params(self, shape: BodyShape, joints: np.ndarray) -> np.ndarray:
        """Root orientation (yaw from the hips or shoulders) and translation of a new track."""
        x = np.zeros(self.layout.size)
        J = B25.JOINT_INDEX
        ok = np.isfinite(joints[:, :3]).all(1) & (joints[:, 3] > self.config.min_joint_confidence)
        left = None
        for a, b in (("l_hip", "r_hip"), ("l_shoulder", "r_shoulder")):
            if ok[J[a]] and ok[J[b]]:
                left = joints[J[a], :3] - joints[J[b], :3]
                break
        if left is not None:
            left[2] = 0.0
            left /= max(np.linalg.norm(left), 1e-9)
            up = np.array([0.0, 0.0, 1.0])
            world = {"left": left, "up": up, "forward": np.cross(left, up)}
            # the canonical frame's axes in the person's terms (anny: x left, y back, z up;
            # SMPL-X: x left, y up, z forward) -> the rotation taking them into the world
            axes = canonical_axes(self.model)
            R = np.stack([sign * world[name] for name, sign in axes], 1)
            x[3:6] = matrix_to_rotvec(R)
        else:
            R = np.eye(3)
        rest_pts = self.kin.points(ShapeBatch.stack([shape]), np.zeros((1, self.layout.size)))[0]
        anchor = [J[n] for n in ("mid_hip", "neck", "l_hip", "r_hip") if ok[J[n]]]
        if anchor:
            a = anchor[0]
            x[0:3] = joints[a, :3] - R @ rest_pts[a]
        return x

    # ------------------------------------------------------------------ per frame
    def fit(self, frame: int, people: list[PersonObservation]) -> list[FitResult]:
        """Fit the people of one frame; returns one :class:`FitResult` per person, in order.
        (BLAS runs single-threaded meanwhile: the matrices are small.)"""
        from appliance.fitting.threads import single_threaded_blas

        if self.cams is None:
            from appliance.errors import ApplianceError

            raise ApplianceError("TotalFitter.fit: no cameras yet (set_cameras first)")
        with single_threaded_blas():
            return self._fit(frame, people)

    def _fit(self, frame: int, people: list[PersonObservation]) -> list[FitResult]:
        c = self.config
        if not people:
            self._forget(frame)
            return []
        states = []
        for obs in people:
            st = self.tracks.get(obs.track_id)
            if st is None or frame - st.last_frame > c.forget_after_frames:
                st = self._new_track(obs, frame)
                self.tracks[obs.track_id] = st
            states.append(st)
        self._update_shapes(people, states)
        shapes = ShapeBatch.stack([s.shape for s in states])
        x_prev = np.stack([s.x for s in states])
        fresh = np.array([s.frames == 0 for s in states])
        x = x_prev.copy()
        lay = self.layout
        hand_prior = np.zeros((len(people), lay.size))
        hand_w = np.zeros(lay.size)
        for side in ("left", "right"):
            sl = lay.slice(f"{side}_hand_pose")
            hand_w[sl] = c.lambda_theta_h
            for b, obs in enumerate(people):
                h = obs.hands.get(side)
                if c.hands and c.mode != "keypoints_only" and h is not None and h.regression is not None:
                    reg = np.asarray(h.regression, dtype=np.float64).reshape(-1)[:45]
                    x[b, sl] = reg
                    hand_prior[b, sl] = reg
                else:
                    hand_prior[b, sl] = x_prev[b, sl] if c.mode != "keypoints_only" else 0.0
        # stage 1: body from the 3D skeleton
        body_target, body_w = self._body_targets(people)
        free1 = np.r_[0:lay.slice("body_pose").stop]
        active1 = np.zeros(NUM_LANDMARKS, dtype=bool)
        active1[BLOCK["body25"]] = True
        # a track fitted in the previous frames starts at that pose: one step towards the
        # skeleton, then stage 2 refines the body with everything else
        iters1 = np.where(fresh, 3 * c.stage1_iterations, c.stage1_iterations_tracked)
        x, e1, n1, _ = self._solve(shapes, x, x_prev, fresh, body_target, body_w, _Obs2D.empty(), None,
                                free1, active1, iters1)
        # stage 2: total
        obs2d = self._obs_2d(people)
        free2 = self._free_stage2()
        active2 = np.zeros(NUM_LANDMARKS, dtype=bool)
        active2[BLOCK["body25"]] = True
        if c.hands:
            active2[BLOCK["left_hand"]] = active2[BLOCK["right_hand"]] = True
        if c.face:
            active2[BLOCK["face68"]] = True
        x, e2, n2, ev = self._solve(shapes, x, x_prev, fresh, body_target, body_w, obs2d, (hand_prior, hand_w),
                                free2, active2, c.stage2_iterations)
        sampled = np.zeros(len(people), dtype=bool)
        if c.offset_frames > 0 and fresh.any():
            # a new track: its first detector offsets from this frame's residuals, then the
            # frame refitted with them (stage 2 again for the new tracks, from the solution)
            self._update_offsets(states, ev.posed, ev.landmarks, body_target, body_w, fresh)
            sampled = fresh
            shapes = ShapeBatch.stack([s.shape for s in states])
            x, e2f, n2, ev = self._solve(shapes, x, x_prev, fresh, body_target, body_w, obs2d,
                                     (hand_prior, hand_w), free2, active2,
                                     np.where(fresh, c.stage2_iterations, 0))
            e2 = np.where(fresh, e2f, e2)
        # results (the last solve's kinematics are those of x)
        posed, pts = ev.posed, ev.landmarks
        self._update_offsets(states, posed, pts, body_target, body_w, ~sampled)
        out_shapes = ShapeBatch.stack([s.shape_out for s in states])
        joints55 = self.kin_out.points(out_shapes, x)
        results = []
        for b, (obs, st) in enumerate(zip(people, states)):
            st.x = x[b].copy()
            st.last_frame = frame
            st.frames += 1
            results.append(FitResult(
                track_id=obs.track_id, params=lay.unpack(x[b].copy()), shape=st.shape.shape.copy(),
                shape_final=st.shape_final, confidence=self._confidence(obs),
                joints55=joints55[b], body25=pts[b, BLOCK["body25"]],
                hands=np.stack([pts[b, BLOCK["left_hand"]], pts[b, BLOCK["right_hand"]]]),
                face68=pts[b, BLOCK["face68"]],
                energy={"stage1": float(e1[b]), "stage2": float(e2[b]), "iterations": [int(n1), int(n2)]},
            ))
        self._forget(frame)
        return results

    def _forget(self, frame: int) -> None:
        old = [k for k, s in self.tracks.items() if frame - s.last_frame > self.config.forget_after_frames]
        for k in old:
            del self.tracks[k]

    def _free_stage2(self) -> np.ndarray:
        c, lay = self.config, self.layout
        free = [np.r_[0:lay.slice("body_pose").stop]]
        if c.face:
            free.append(np.r_[lay.slice("expression")])
        if c.hands:
            free.append(np.r_[lay.slice("left_hand_pose")])
            free.append(np.r_[lay.slice("right_hand_pose")])
        if lay.has_jaw and c.face:
            free.append(np.r_[lay.slice("jaw_pose")])
        return np.concatenate(free)

    def _confidence(self, obs: PersonObservation) -> dict:
        j = np.asarray(obs.joints)
        body = float(np.mean(np.where(np.isfinite(j[:, 3]), np.clip(j[:, 3], 0, 1), 0.0)))
        out = {"body": body}
        for side in ("left", "right"):
            h = obs.hands.get(side)
            if not self.config.hands or h is None or not h.views:
                out[f"{side}_hand"] = 0.0
            else:
                out[f"{side}_hand"] = float(min(1.0, max(v.weight for v in h.views)))
        out["face"] = float(min(1.0, len(obs.face) / 2.0)) if self.config.face else 0.0
        return out

    # ------------------------------------------------------------------ shape
    def _update_shapes(self, people: list[PersonObservation], states: list[TrackState]) -> None:
        """Shape from the median bone lengths of a track's skeletons so far: at its frames
        :data:`SHAPE_FRAMES_AT` and its ``shape_frames``-th, then held
        (:meth:`ShapeEstimator.estimate`)."""
        n = self.config.shape_frames
        for obs, st in zip(people, states):
            if st.shape_final or n <= 0:
                continue
            st.lengths.append(self.shapes.bone_lengths(obs.joints, self.config.min_joint_confidence))
            k = len(st.lengths)
            if k in SHAPE_FRAMES_AT or k >= n:
                rest = self.shapes.estimate(np.array(st.lengths))
                st.shape_base = self.kin.body_shape(rest)
                st.shape = self.kin.with_offsets(st.shape_base, st.offsets)  # keep the detector offsets
                st.shape_out = self.kin_out.body_shape(rest)
                if k >= n:
                    st.shape_final = True
                    st.lengths = []

    def _update_offsets(self, states, posed, pts, body_target, body_w, which: np.ndarray) -> None:
        """Detector observation model (config ``offset_frames``): from a track's first frame,
        sample each observed BODY25 landmark's fitted residual in its bones' rest frame (plus
        the offset already applied), and after each of the first ``offset_update_frames``
        samples, then every ``offset_update_frames``, set the offsets to the samples' median
        (each at most ``max_offset_m``); held after ``offset_frames`` samples. Residuals over 4 x max_offset_m are outliers, not samples.
        ``which`` (B,) bool: the people sampled."""
        c = self.config
        todo = [b for b, st in enumerate(states) if which[b] and c.offset_frames > 0 and not st.offsets_final]
        if not todo:
            return
        rows = np.r_[BLOCK["body25"]]
        M = self.kin.landmark_rotations(posed, rows)[todo]
        r = body_target[todo] - pts[todo][:, rows]
        local = (np.linalg.pinv(M) @ r[..., None])[..., 0]  # (n, 25, 3) rest frame (pinv: never raises)
        for i, b in enumerate(todo):
            st = states[b]
            bad = (body_w[b] <= 0) | (np.linalg.norm(r[i], axis=1) > 4.0 * c.max_offset_m)
            sample = st.offsets[rows] + local[i]
            sample[bad] = np.nan
            st.offset_samples.append(sample)
            n = len(st.offset_samples)
            if n > c.offset_update_frames and n % max(1, c.offset_update_frames) and n < c.offset_frames:
                continue
            with warnings.catch_warnings():  # a landmark never observed: all-NaN median -> 0
                warnings.simplefilter("ignore", RuntimeWarning)
                med = np.nanmedian(np.array(st.offset_samples), axis=0)
            med = np.nan_to_num(med)
            norm = np.linalg.norm(med, axis=1, keepdims=True)
            med *= np.minimum(1.0, c.max_offset_m / np.maximum(norm, 1e-12))
            st.offsets[rows] = med
            st.shape = self.kin.with_offsets(st.shape_base, st.offsets)
            if n >= c.offset_frames:
                st.offsets_final = True
                st.offset_samples = []

    # ------------------------------------------------------------------ terms
    def _body_targets(self, people) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        X = np.zeros((len(people), 25, 3))
        w = np.zeros((len(people), 25))
        for b, obs in enumerate(people):
            j = np.asarray(obs.joints, dtype=np.float64)
            ok = np.isfinite(j[:, :3]).all(1) & np.isfinite(j[:, 3]) & (j[:, 3] > c.min_joint_confidence)
            X[b, ok] = j[ok, :3]
            w[b, ok] = c.lambda_b3d * np.clip(j[ok, 3], 0.0, 1.0)
        return X, w

    def _obs_2d(self, people) -> _Obs2D:
        """Every 2D hand keypoint and face landmark of the frame, undistorted (one call per camera)."""
        c = self.config
        bs, ls, vs, kps, ws = [], [], [], [], []

        def add(b, first, kp, v, weight):
            kp = np.asarray(kp, dtype=np.float64)
            ok = np.isfinite(kp).all(1) & (kp[:, 2] >= c.min_keypoint_score)
            if not ok.any() or weight <= 0:
                return
            idx = np.nonzero(ok)[0]
            bs.append(np.full(len(idx), b))
            ls.append(first + idx)
            vs.append(np.full(len(idx), v))
            kps.append(kp[idx, :2])
            ws.append(weight * kp[idx, 2])

        for b, obs in enumerate(people):
            if c.hands:
                for side in ("left", "right"):
                    h = obs.hands.get(side)
                    if h is None:
                        continue
                    first = BLOCK[f"{side}_hand"].start
                    for hv in h.views:
                        if c.mode == "regression_only":
                            if hv.joints_2d is None:
                                continue
                            kp = np.concatenate([np.asarray(hv.joints_2d, float), np.ones((21, 1))], 1)
                        else:
                            kp = hv.keypoints
                        add(b, first, kp, hv.camera, c.lambda_h2d * hv.weight)
            if c.face:
                for fv in obs.face:
                    add(b, BLOCK["face68"].start, fv.keypoints, fv.camera, c.lambda_f2d)
        if not bs:
            return _Obs2D.empty()
        v = np.concatenate(vs)
        raw = np.concatenate(kps)
        uv = np.empty_like(raw)
        for cam in np.unique(v):
            sel = v == cam
            uv[sel] = self.cams.undistort(int(cam), raw[sel])
        i8 = np.int64
        return _Obs2D(np.concatenate(bs).astype(i8), np.concatenate(ls).astype(i8), v.astype(i8), uv,
                      np.concatenate(ws).astype(np.float64))

    # ------------------------------------------------------------------ solver
    def _energy_terms(self, L, body_target, body_w, obs: _Obs2D, x, x_prev, fresh, hand):
        """Per person energy, and the per-landmark information (Lambda, g3) of the data terms."""
        c = self.config
        B, K = L.shape[:2]
        E = np.zeros(B)
        Lam = np.zeros((B, K, 3, 3))
        g3 = np.zeros((B, K, 3))
        # 3D body joints (Cauchy in metres)
        r = L[:, :25] - body_target
        # a new track starts far from its pose: plain least squares first (a robust scale of
        # 10 x robust_m), so that large residuals pull instead of being ignored
        scale = np.where(fresh, 10.0 * c.robust_m, c.robust_m)
        s2 = (scale ** 2)[:, None]
        d2 = (r ** 2).sum(-1)
        E += (body_w * s2 * np.log1p(d2 / s2)).sum(1)
        wr = body_w / (1.0 + d2 / s2)
        Lam[:, :25] += wr[..., None, None] * np.eye(3)
        g3[:, :25] += wr[..., None] * r
        # 2D keypoints (Cauchy in pixels)
        if len(obs.b):
            cams = self.cams
            _pixel_terms(np.ascontiguousarray(L), obs.b, obs.l, obs.v, obs.uv, obs.w, cams.R, cams.t, cams.K,
                         float(c.robust_px) ** 2, E, Lam, g3)
        # priors (quadratic)
        pw = self._prior_w
        tw = np.full(x.shape[1], c.lambda_temporal)
        dt = np.where(fresh[:, None], 0.0, x - x_prev)
        E += (pw * x ** 2).sum(1) + (tw * dt ** 2).sum(1)
        if hand is not None:
            hp, hw = hand
            E += (hw * (x - hp) ** 2).sum(1)
        return E, Lam, g3

    @staticmethod
    def _free_plan(blocks, free: np.ndarray, N: int) -> list[tuple]:
        """Per block ``(sel, pos, place)``: its local columns that are free (None: all), their
        places in ``free`` (the (nf, nf) normal matrix's order) and how its (n, n) part is added:
        a list of contiguous runs ``(r0, r1, i0, i1)`` (free places r0:r1 = local i0:i1) when
        there are at most 4, else the flat (row * nf + col) places."""
        where = np.full(N, -1, dtype=np.int64)
        where[free] = np.arange(len(free))
        plan = []
        for blk in blocks:
            pos = where[blk.cols]
            sel = np.nonzero(pos >= 0)[0]
            pos = pos[sel]
            # contiguous runs of free places: a block of few runs is added slice by slice
            cuts = np.nonzero(np.diff(pos) != 1)[0] + 1
            runs = [(int(a[0]), int(a[-1]) + 1, int(i), int(i) + len(a))
                    for a, i in zip(np.split(pos, cuts), np.r_[0, cuts])]
            flat = (pos[:, None] * len(free) + pos[None, :]).reshape(-1)
            plan.append((None if len(sel) == len(blk.cols) else sel, pos, runs if len(runs) <= 4 else flat))
        return plan

    def _normal_equations(self, plan, Js, Lam, g3, nf, blocks):
        """Gauss-Newton H (B, nf, nf) and gradient g (B, nf) of the data terms over the free
        parameters (``plan``: :meth:`_free_plan`), block by block."""
        B = Lam.shape[0]
        H = np.zeros((B, nf, nf))
        Hf = H.reshape(B, nf * nf)
        g = np.zeros((B, nf))
        for blk, Jb, (sel, pos, place) in zip(blocks, Js, plan):
            k = Jb.shape[1]
            Jsel = Jb if sel is None else Jb[..., sel]
            n = Jsel.shape[-1]
            M = (Lam[:, blk.rows] @ Jsel).reshape(B, 3 * k, n)
            Jt = np.swapaxes(Jsel.reshape(B, 3 * k, n), 1, 2)
            Hb = Jt @ M
            if isinstance(place, list):
                for r0, r1, i0, i1 in place:
                    for c0, c1, j0, j1 in place:
                        H[:, r0:r1, c0:c1] += Hb[:, i0:i1, j0:j1]
            else:
                Hf[:, place] += Hb.reshape(B, -1)
            g[:, pos] += (Jt @ g3[:, blk.rows].reshape(B, 3 * k, 1))[..., 0]
        return H, g

    def _solve(self, shapes, x, x_prev, fresh, body_target, body_w, obs, hand, free, active, iterations):
        """Levenberg-Marquardt over the ``free`` parameters (indices) with the landmarks
        ``active``, at most ``iterations`` (an int, or one per person); returns (x, energy per
        person, iterations run, the kinematics at the returned x)."""
        from appliance.fitting.kinematics import block_jacobians

        c = self.config
        B = x.shape[0]
        N = self.layout.size
        blocks = [self.blocks[n] for n, _ in BLOCKS if active[BLOCK[n]].all()]
        mu = np.full(B, 1e-3)
        pw = self._prior_w[free]
        tw = np.where(fresh[:, None], 0.0, c.lambda_temporal) * np.ones((B, len(free)))
        if hand is not None:
            hp, hw = hand
            hwf = hw[free]
        plan = self._free_plan(blocks, free, N)
        ev = self.kin.evaluate(shapes, x)
        L, Js = block_jacobians(self.kin, shapes, x, blocks, ev)
        E, Lam, g3 = self._energy_terms(L, body_target, body_w, obs, x, x_prev, fresh, hand)
        n_run = 0
        limit = np.broadcast_to(np.asarray(iterations, dtype=np.int64), (B,))
        done = limit <= 0
        eye = np.eye(len(free))
        for it in range(int(limit.max(initial=0))):
            n_run = it + 1
            H, g = self._normal_equations(plan, Js, Lam, g3, len(free), blocks)
            xf = x[:, free]
            diag = pw + tw
            g = g + pw * xf + tw * (xf - x_prev[:, free])
            if hand is not None:
                diag = diag + hwf
                g = g + hwf * (xf - hp[:, free])
            H[:, np.arange(len(free)), np.arange(len(free))] += diag
            pending = ~done
            dg = np.diagonal(H, axis1=1, axis2=2)[:, :, None] + 1e-9
            for _ in range(6):
                step = -np.linalg.solve(H + mu[:, None, None] * eye * dg, g[..., None])[..., 0]
                step[~pending] = 0.0
                xn = x.copy()
                xn[:, free] += step
                ev_n = self.kin.evaluate(shapes, xn)
                En, Lam_n, g3_n = self._energy_terms(ev_n.landmarks, body_target, body_w, obs, xn,
                                                     x_prev, fresh, hand)
                better = pending & (En < E)
                rel = (E - En) / np.maximum(E, 1e-12)
                x[better] = xn[better]
                # the accepted people's kinematics and data terms are the trial's: kept, not recomputed
                ev = ev_n.where(better, ev)
                Lam = np.where(better[:, None, None, None], Lam_n, Lam)
                g3 = np.where(better[:, None, None], g3_n, g3)
                done |= better & (rel < c.tolerance)
                E = np.where(better, En, E)
                mu = np.where(better, mu * 0.3, np.where(pending, mu * 10.0, mu))
                pending &= ~better
                if not pending.any():
                    break
            done |= pending  # no step lowered the energy: converged
            done |= limit <= it + 1
            if done.all():
                break
            _, Js = block_jacobians(self.kin, shapes, x, blocks, ev)
        return x, E, n_run, ev
