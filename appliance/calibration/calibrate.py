"""Rig calibration from ChArUco detections: intrinsics, camera graph, extrinsics, bundle adjustment.

Input: per camera (by name) its image size and its board :class:`Detection` s, frame indices
shared by all cameras (frame ``k`` of every camera is the same instant). Steps:

1. **Intrinsics per camera**: ``cv2.calibrateCamera`` (pinhole, radial-tangential ``k1 k2 p1
   p2``, ``k3`` held at 0 unless ``fix_k3`` is off) on up to ``max_intrinsic_views`` of its
   views spread over the recording.
2. **Board pose per view** (``cv2.solvePnP`` IPPE + LM refinement); views seen more obliquely
   than ``max_view_angle_deg`` or fitting worse than ``max_view_rms_px`` are dropped.
3. **Camera graph**: two cameras are linked when they saw the board in the same frame in at
   least ``min_shared_views`` frames; cameras not connected to the reference camera are left
   out (with a warning).
4. **Extrinsics**: chained from the reference camera over the maximum spanning tree of the
   graph (most shared views first); each link is the robust mean of its per-frame relative
   poses. Each board pose starts from the camera that saw it with the most corners.
5. **Bundle adjustment** (:mod:`appliance.calibration.bundle`) of all cameras and board poses,
   Huber loss, each view's corners weighted by cos^4 of its view angle (``weight_oblique``: the
   corners of a foreshortened board are found less precisely); then corners farther than ``max(outlier_px, 5 sigma)`` from their reprojection
   are dropped and it runs again.
6. **World frame**: the board of frame ``floor_frame``, lying face up on the floor, gives the
   origin (its pattern centre), x (the board's x) and z up
   (:func:`appliance.calibration.board.world_from_floor_board`); with ``floor_frames`` > 1 the
   following frames show it lying elsewhere on the floor and the floor plane is their mean;
   without it the world is the reference camera's frame (z forward, not up). The metric scale is
   the board's.

Result: a :class:`Calibration` (the :class:`CameraGroup` and what the report needs).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from appliance.calibration.board import BoardSpec
from appliance.calibration.bundle import BundleResult, Observations, RigState, bundle_adjust, rotation_exp
from appliance.calibration.charuco import Detection, coverage_grid
from appliance.errors import ApplianceError
from appliance.geometry.camera import Camera, CameraGroup


@dataclass(frozen=True)
class CalibrationSettings:
    """Settings of :func:`calibrate` (defaults documented in the module docstring).

    Attributes:
        fix_k3: hold the sixth-order radial term at 0 (mild lenses; off for wide angles).
        max_intrinsic_views: views per camera given to ``cv2.calibrateCamera``.
        min_views: fewest usable views of a camera for its intrinsics.
        max_view_angle_deg: views of the board more oblique than this are dropped.
        max_view_rms_px: views whose own pose fits worse than this are dropped (bad detection).
        min_shared_views: frames two cameras must share to be linked in the graph.
        huber_px: Huber threshold of the bundle adjustment, pixels.
        outlier_px: corners farther than max(this, 5 sigma) after the first adjustment are dropped.
        floor_frame: frame whose board lies on the floor (world frame); None: the reference camera.
        floor_frames: frames floor_frame .. floor_frame + floor_frames - 1 all show the board lying
            on the floor (anywhere, any turn): the floor plane (z up, height 0) is their mean
            plane; the origin and x axis stay those of the first.
        reference_camera: name of the camera the extrinsics are chained from (None: the first).
        weight_oblique: weight each view's corners by cos^4 of its view angle in the adjustment
            (their detection error grows as 1 / cos^2: 0.07 px face on, 0.3 px at 65 degrees).
    """

    fix_k3: bool = True
    max_intrinsic_views: int = 60
    min_views: int = 5
    max_view_angle_deg: float = 70.0
    max_view_rms_px: float = 3.0
    min_shared_views: int = 3
    huber_px: float = 1.0
    outlier_px: float = 2.0
    floor_frame: int | None = 0
    floor_frames: int = 1
    reference_camera: str | None = None
    weight_oblique: bool = True


@dataclass
class CameraStats:
    """What one camera contributed: views with a detection, views and corners used, RMS
    reprojection error (pixels) after the adjustment, corner coverage grid (8 x 8 counts)."""

    name: str
    width: int
    height: int
    views_detected: int = 0
    views_used: int = 0
    corners_used: int = 0
    rms_px: float | None = None
    coverage: np.ndarray | None = None
    connected: bool = False
    corners_uv: np.ndarray | None = None
    errors_px: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {"views_detected": self.views_detected, "views_used": self.views_used,
                "corners_used": self.corners_used, "rms_px": self.rms_px, "connected": self.connected,
                "coverage_cells_pct": None if self.coverage is None else
                round(100.0 * float((self.coverage > 0).mean()), 1)}


@dataclass
class Calibration:
    """The result of :func:`calibrate`."""

    cameras: CameraGroup
    stats: dict[str, CameraStats]
    graph: dict[tuple[str, str], int]
    warnings: list[str]
    world: str
    rms_px: float
    board_poses: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    bundle: list[BundleResult] = field(default_factory=list)


# -- small geometry helpers -------------------------------------------------------------------

def _mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations (n, 3, 3)."""
    U, _, Vt = np.linalg.svd(Rs.sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _robust_pose(Rs: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robust mean of candidate poses: chordal mean, drop candidates far from it, again."""
    R = _mean_rotation(Rs)
    for _ in range(2):
        d = _angle_deg(Rs, R[None])
        keep = d <= max(3 * np.median(d), 0.5)
        R = _mean_rotation(Rs[keep])
    t = np.median(ts[keep], axis=0)
    return R, t


# -- the steps ---------------------------------------------------------------------------------

def _intrinsics(board: BoardSpec, views: list[Detection], size, s: CalibrationSettings):
    import cv2

    idx = np.linspace(0, len(views) - 1, min(len(views), s.max_intrinsic_views)).round().astype(int)
    idx = np.unique(idx)
    corners = board.corners()
    obj = [corners[views[i].ids].astype(np.float32) for i in idx]
    img = [views[i].uv.astype(np.float32) for i in idx]
    flags = cv2.CALIB_FIX_K3 if s.fix_k3 else 0
    _, K, dist, _, _ = cv2.calibrateCamera(obj, img, tuple(int(v) for v in size), None, None, flags=flags)
    return K, dist.ravel()[:5]


def _view_pose(board: BoardSpec, det: Detection, K, dist):
    """(R, t, rms px, view angle deg) of the board (board-to-camera) or None."""
    import cv2

    obj = board.corners()[det.ids]
    ok, rvec, tvec = cv2.solvePnP(obj, det.uv, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, det.uv, K, dist, rvec, tvec)
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.ravel()
    proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((proj - det.uv) ** 2, axis=1))))
    centre = R @ np.r_[np.array(board.size) / 2, 0.0] + t
    cosang = abs(R[:, 2] @ centre) / np.linalg.norm(centre)
    return R, t, rms, float(np.degrees(np.arccos(min(1.0, cosang))))


def calibrate(detections: dict[str, list[Detection]], sizes: dict[str, tuple[int, int]], board: BoardSpec,
              settings: CalibrationSettings | None = None) -> Calibration:
    """Calibrate the rig (see the module docstring).

    Args:
        detections: camera name -> its detections (any frame order).
        sizes: camera name -> (width, height) pixels.
        board: the board that was filmed.

    Raises :class:`ApplianceError` when fewer than two cameras can be calibrated and linked.
    """
    s = settings or CalibrationSettings()
    t0 = time.perf_counter()
    names = list(detections)
    warnings: list[str] = []
    stats = {n: CameraStats(n, *sizes[n]) for n in names}
    intr, views = {}, {}
    for n in names:
        dets = sorted(detections[n], key=lambda d: d.frame)
        stats[n].views_detected = len(dets)
        if len(dets) < s.min_views:
            warnings.append(f"camera {n}: too few views of the board ({len(dets)}, need {s.min_views}); "
                            "not calibrated")
            continue
        K, dist = _intrinsics(board, dets, sizes[n], s)
        kept = {}
        for d in dets:
            pose = _view_pose(board, d, K, dist)
            if pose is None or pose[2] > s.max_view_rms_px or pose[3] > s.max_view_angle_deg:
                continue
            kept[d.frame] = (d, pose[0], pose[1], pose[3])
        if len(kept) < s.min_views:
            warnings.append(f"camera {n}: too few usable views ({len(kept)} of {len(dets)}: too oblique or "
                            f"badly fitted); not calibrated")
            continue
        if len(kept) < 15:
            warnings.append(f"camera {n}: only {len(kept)} usable views; 30 or more give steadier intrinsics")
        intr[n], views[n] = (K, dist), kept
    t_intr = time.perf_counter() - t0

    # camera graph
    cal = [n for n in names if n in views]
    graph: dict[tuple[str, str], int] = {}
    for i, a in enumerate(cal):
        for b in cal[i + 1:]:
            shared = len(views[a].keys() & views[b].keys())
            if shared:
                graph[(a, b)] = shared
    ref = s.reference_camera if s.reference_camera is not None else (cal[0] if cal else None)
    if ref is None or ref not in views:
        raise ApplianceError(f"calibration: the reference camera {ref!r} has no usable views"
                             if ref else "calibration: no camera saw the board often enough")
    # maximum spanning tree from the reference camera (Prim), links of >= min_shared_views
    Rw = {ref: np.eye(3)}
    tw = {ref: np.zeros(3)}
    while True:
        best = None
        for (a, b), k in graph.items():
            if k < s.min_shared_views or ((a in Rw) == (b in Rw)):
                continue
            if best is None or k > best[2]:
                best = (a, b, k) if a in Rw else (b, a, k)
        if best is None:
            break
        a, b, _ = best
        Rs, ts = [], []
        for f in views[a].keys() & views[b].keys():
            _, Ra, ta, _ = views[a][f]
            _, Rb, tb, _ = views[b][f]
            # ref -> a -> board -> b
            R_ba = Rb @ Ra.T
            t_ba = tb - R_ba @ ta
            Rs.append(R_ba @ Rw[a])
            ts.append(R_ba @ tw[a] + t_ba)
        Rw[b], tw[b] = _robust_pose(np.stack(Rs), np.stack(ts))
    for n in cal:
        stats[n].connected = n in Rw
        if n not in Rw:
            links = {(a if b == n else b): k for (a, b), k in graph.items() if n in (a, b)}
            warnings.append(f"camera {n}: not connected to the camera graph (shares board views with "
                            f"{links or 'no camera'}; need {s.min_shared_views} with a connected one); "
                            "left out: film the board where it and its neighbours see it together")
    used = [n for n in cal if n in Rw]
    if len(used) < 2:
        raise ApplianceError("calibration: fewer than two cameras could be linked (see the warnings): "
                             + "; ".join(warnings))

    # board poses (board -> reference) and observations
    frames = sorted(set().union(*(views[n].keys() for n in used)))
    pose_of = {f: i for i, f in enumerate(frames)}
    Rp, tp = np.zeros((len(frames), 3, 3)), np.zeros((len(frames), 3))
    for f in frames:
        seen = [(len(views[n][f][0].ids), n) for n in used if f in views[n]]
        _, n = max(seen)
        _, Rb, tb, _ = views[n][f]
        Rp[pose_of[f]] = Rw[n].T @ Rb
        tp[pose_of[f]] = Rw[n].T @ (tb - tw[n])
    corners = board.corners()
    cam_l, pose_l, X_l, uv_l, w_l = [], [], [], [], []
    for c, n in enumerate(used):
        for f, (d, _, _, angle) in views[n].items():
            # corners of oblique views are found less precisely: sigma ~ 1 / cos^2 (view angle)
            w_l.append(np.full(len(d.ids), np.cos(np.radians(angle)) ** 4 if s.weight_oblique else 1.0))
            cam_l.append(np.full(len(d.ids), c))
            pose_l.append(np.full(len(d.ids), pose_of[f]))
            X_l.append(corners[d.ids])
            uv_l.append(d.uv)
    obs = Observations(np.concatenate(cam_l), np.concatenate(pose_l), np.concatenate(X_l), np.concatenate(uv_l),
                       np.concatenate(w_l))
    I = np.zeros((len(used), 9))
    for c, n in enumerate(used):
        K, dist = intr[n]
        I[c, :4] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        I[c, 4:9] = dist[0], dist[1], dist[2], dist[3], dist[4] if len(dist) > 4 else 0.0
    state = RigState(I, np.stack([Rw[n] for n in used]), np.stack([tw[n] for n in used]), Rp, tp)
    t_init = time.perf_counter() - t0 - t_intr

    # bundle adjustment, outlier rejection, again
    fixed = used.index(ref)
    r1 = bundle_adjust(state, obs, fixed_camera=fixed, fix_k3=s.fix_k3, huber_px=s.huber_px)
    sigma = float(np.median(r1.residuals)) / 1.1774  # 2-D Gaussian: median of the norm = 1.1774 sigma
    thresh = max(s.outlier_px, 5 * sigma)
    keep = r1.residuals <= thresh
    results = [r1]
    if not keep.all():
        obs = obs.subset(keep)
        results.append(bundle_adjust(r1.state, obs, fixed_camera=fixed, fix_k3=s.fix_k3, huber_px=s.huber_px))
    final = results[-1]
    st = final.state
    t_ba = sum(r.seconds for r in results)

    # world frame
    Rwr, twr = np.eye(3), np.zeros(3)  # X_world = Rwr X_ref + twr
    world = f"camera {ref}"
    if s.floor_frame is not None and s.floor_frame in pose_of:
        floors = [pose_of[f] for f in range(s.floor_frame, s.floor_frame + max(1, s.floor_frames)) if f in pose_of]
        Rwr, twr = _floor_world(board, st.Rp[floors], st.tp[floors])
        world = f"floor board (frame {s.floor_frame})"
        if len(floors) > 1:
            world += f", floor plane from {len(floors)} placements"
    else:
        warnings.append("no board on the floor (frame "
                        f"{s.floor_frame}) was seen: the world frame is camera {ref}'s (z forward, not up)")
    cams = []
    for c, n in enumerate(used):
        fx, fy, cx, cy, k1, k2, p1, p2, k3 = st.intr[c]
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        R = st.Rc[c] @ Rwr.T
        t = st.tc[c] - R @ twr
        cams.append(Camera(name=n, K=K, R=R, t=t, width=sizes[n][0], height=sizes[n][1],
                           dist=np.array([k1, k2, p1, p2, k3])))
    poses = {f: (Rwr @ st.Rp[i], Rwr @ st.tp[i] + twr) for f, i in pose_of.items()}

    # per-camera figures and warnings
    e = final.residuals
    for c, n in enumerate(used):
        m = obs.cam == c
        stt = stats[n]
        stt.views_used = int(len(np.unique(obs.pose[m])))
        stt.corners_used = int(m.sum())
        stt.rms_px = float(np.sqrt(np.mean(e[m] ** 2))) if m.any() else None
        stt.corners_uv = obs.uv[m]
        stt.errors_px = e[m]
        stt.coverage = coverage_grid([Detection(0, np.zeros(int(m.sum()), int), obs.uv[m])], stt.width, stt.height)
        lo, hi = np.percentile(obs.uv[m], 2, axis=0), np.percentile(obs.uv[m], 98, axis=0)
        span = (hi - lo) / np.array([stt.width, stt.height])
        if span.min() < 0.6 or (stt.coverage > 0).mean() < 0.4:
            warnings.append(f"camera {n}: corners only near the image centre (they span {100 * span[0]:.0f} % x "
                            f"{100 * span[1]:.0f} % of the image); hold the board near the image borders too, "
                            "or the lens distortion is guessed there")
        if stt.rms_px is not None and stt.rms_px > 1.0:
            warnings.append(f"camera {n}: reprojection RMS {stt.rms_px:.2f} px is high (blur, a bent board, "
                            "or unsynchronized frames)")
    seconds = {"intrinsics": round(t_intr, 3), "init": round(t_init, 3), "bundle": round(t_ba, 3),
               "total": round(time.perf_counter() - t0, 3)}
    return Calibration(cameras=CameraGroup(cams), stats=stats, graph=graph, warnings=warnings, world=world,
                       rms_px=final.rms, board_poses=poses, seconds=seconds, bundle=results)


def align_rigid(estimated: CameraGroup, truth: CameraGroup) -> CameraGroup:
    """The estimated rig moved by the rigid motion (no scale) that best puts its camera centres
    on the true ones (Kabsch): what is left is the rig's own geometry error, without the world
    frame's (for cameras named alike)."""
    names = [n for n in estimated.names if n in truth.names]
    A = np.stack([estimated[estimated.names.index(n)].center for n in names])
    B = np.stack([truth[truth.names.index(n)].center for n in names])
    ma, mb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ma).T @ (B - mb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T  # X_true = R X_est + t
    t = mb - R @ ma
    return CameraGroup([Camera(name=c.name, K=c.K, R=c.R @ R.T, t=c.t - c.R @ R.T @ t, width=c.width,
                               height=c.height, dist=c.dist) for c in estimated])


def _floor_world(board: BoardSpec, Rp: np.ndarray, tp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` with ``X_world = R X_ref + t`` from board-to-reference poses of boards lying on
    the floor (the first gives the origin and x axis, all of them the plane)."""
    up = -Rp[:, :, 2]  # board -z: out of the printed face, up
    up = up * np.sign(up @ up[0])[:, None]
    z = up.sum(axis=0)
    z /= np.linalg.norm(z)
    height = float(np.mean(tp @ z))  # every board origin lies on the plane z . X = height
    w, h = board.size
    centre = Rp[0] @ np.array([w / 2, h / 2, 0.0]) + tp[0]
    centre -= (centre @ z - height) * z
    x = Rp[0][:, 0] - (Rp[0][:, 0] @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ centre


def compare_rigs(estimated: CameraGroup, truth: CameraGroup) -> dict:
    """Errors of an estimated rig against the true one, camera by camera (same names, same
    world frame): ``rotation_error_deg_max`` (angle of R_est R_true^T), ``center_error_mm_max``,
    ``focal_error_pct_max`` (fx and fy), ``principal_point_error_px_max`` and per camera."""
    per = {}
    for cam in estimated:
        if cam.name not in truth.names:
            continue
        tr = truth[truth.names.index(cam.name)]
        per[cam.name] = {
            "rotation_error_deg": float(_angle_deg(cam.R, tr.R)),
            "center_error_mm": float(1000 * np.linalg.norm(cam.center - tr.center)),
            "focal_error_pct": float(100 * max(abs(cam.K[0, 0] / tr.K[0, 0] - 1), abs(cam.K[1, 1] / tr.K[1, 1] - 1))),
            "principal_point_error_px": float(np.linalg.norm(cam.K[:2, 2] - tr.K[:2, 2])),
        }
    def mx(k):
        return max((p[k] for p in per.values()), default=float("nan"))
    return {"rotation_error_deg_max": mx("rotation_error_deg"), "center_error_mm_max": mx("center_error_mm"),
            "focal_error_pct_max": mx("focal_error_pct"), "principal_point_error_px_max": mx("principal_point_error_px"),
            "cameras_missing": [n for n in truth.names if n not in estimated.names], "per_camera": per}


__all__ = ["CalibrationSettings", "Calibration", "CameraStats", "calibrate", "compare_rigs", "rotation_exp"]
