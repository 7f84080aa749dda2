"""Write a simulated dataset: calibration, ground truth, detections, optional images.

Layout of ``DIR`` (readable by :func:`appliance.datasets.fourda.load_dataset`, so
``appliance replay`` and ``appliance eval shelf`` take it as they take Shelf)::

    calibration.json          4D Association calibration (with distCoeff), cameras "0".."N-1"
    detection/<cam>.txt       BODY25 candidates + raw PAF scores, 4D Association text layout
    gt.txt                    Shelf-layout ground truth: 15 joints in Shelf order (bottom of
                              head = top of the neck, top of head = the crown, 15th = hip
                              midpoint), 4th row 1, ids = person ids, metres, world z up
    groundtruth.npz           full ground truth: person_ids (P,), present (T,P), joints_body25
                              (T,P,25,3), hands (T,P,2,21,3) [left,right], face68 (T,P,68,3)
                              (with the expressions: jaw, lips, lids), hand_pose (T,P,2,K);
                              float32 metres / radians. Anny scenes add the face and the
                              SMPL-X-layout joints (appliance.sim.face_motion):
                              joints_smplx (T,P,55,3) metres (appliance.skeletons.smplx_layout),
                              expression (T,P,52) weights in [0,1], expression_labels (52,)
                              their ARKit names, jaw_rotvec (T,P,3) radians (anny has no jaw
                              bone: the rotation about the SMPL-X jaw joint equivalent to the
                              jawOpen/jawLeft/jawRight blendshapes; head's local-ref axes, x the
                              person's left, y back, z up, + about x opens), eye_rotvec
                              (T,P,2,3) radians, local-ref rotation vectors of the anny bones
                              eye_bones (2,) = ["eye.L", "eye.R"] (left, right eye), gaze
                              (T,P,2,2) eye-in-head [yaw (own left +), pitch (up +)] degrees,
                              talking (T,P) bool
    visibility.npz            what the depth buffer showed: body (T,V,P,25), hands (T,V,P,2,21),
                              face (T,V,P,68) bool (P = all people; False when absent), so the
                              sim detector service can answer hand RoIs without the scene
    hands/<cam>.jsonl         one line per frame: the hand detector's answers to the coarse RoIs
                              of the ground-truth skeletons (see appliance.sim.hand_detections)
    faces/<cam>.jsonl         one line per frame: face boxes + 68 landmarks
    images/<cam>/<frame>.jpg  rendered RGB frames (with --images), 6-digit frame numbers, JPEG
                              quality 95 (PNG takes 8x longer to encode at 1024 x 1024); a
                              dataset written into the folder of an earlier one removes the old
                              images first (another scene's frames; a dataset's own:
                              appliance.sim.playback.rendered_images, from scene.json)
    scene.json                what made it: scene, seed, counts, sim settings

Pixels are OpenCV pixels of the full-resolution camera. Every file is written with fixed
number formatting (6 decimals in text files, 3 in JSON lines), so the same arguments give
the same bytes; visibility always comes from the reduced-resolution depth buffer, so the
detections do not depend on ``--images``.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from appliance.datasets.detections import write_detection_file
from appliance.datasets.groundtruth import write_skeleton_file
from appliance.errors import ApplianceError
from appliance.sim.config import SimConfig
from appliance.sim.detections import FrameDetections, FrameSimulator
from appliance.sim.playback import IMAGE_EXT
from appliance.skeletons import body25 as B

#: Bumped when what a dataset holds changes (2: faces that move, face ground truth), so
#: `appliance demo` regenerates an older studio dataset instead of reusing it.
FORMAT_VERSION = 2


@dataclass
class ExportSummary:
    """Figures of one export (seconds, counts)."""

    out: str
    frames: int
    cameras: int
    people: int
    seconds: float
    seconds_detections: float = 0.0
    seconds_images: float = 0.0
    body_candidates: int = 0
    hand_boxes: int = 0
    faces: int = 0
    files: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "files"}


def _r(a, nd: int = 3):
    """Array -> nested lists of rounded floats (deterministic JSON)."""
    return np.round(np.asarray(a, dtype=np.float64), nd).tolist()


def hands_record(fd: FrameDetections, view: int) -> dict:
    """One JSON-lines record of a view's hand answers (pixels)."""
    rois = []
    for res in fd.hands[view]:
        roi = res.roi
        rois.append({
            "person": int(roi.person), "side": "left" if roi.side == 0 else "right",
            "center": _r(roi.center, 2), "radius": round(float(roi.radius), 2),
            "hands": [{"box": _r(d.box, 2), "score": round(float(d.score), 3), "keypoints": _r(d.keypoints),
                       "pose": _r(d.pose, 4), "joints_2d": _r(d.joints2d)} for d in res.detections],
        })
    return {"frame": int(fd.frame), "rois": rois}


def faces_record(fd: FrameDetections, view: int) -> dict:
    return {"frame": int(fd.frame), "faces": [
        {"box": _r(f.box, 2), "score": round(float(f.score), 3), "keypoints": _r(f.landmarks)} for f in fd.faces[view]]}


def shelf_gt_frame(seq, t: int) -> dict:
    """Shelf-layout ground truth of frame ``t``: person id -> (15, 4), 4th row 1."""
    from appliance.sim.scenes import scene_gt_shelf15

    out = {}
    for pid, joints in scene_gt_shelf15(seq, t).items():
        m = np.ones((15, 4))
        m[:, :3] = joints
        out[int(pid)] = m
    return out


def export_sequence(seq, cameras, out_dir: str | Path, cfg: SimConfig | None = None, seed: int = 0,
                    images: bool = False, meta: dict | None = None, progress=None,
                    gt_frame=shelf_gt_frame) -> ExportSummary:
    """Simulate detections of every frame of ``seq`` for ``cameras`` and write ``out_dir``.

    Args:
        seq: a scene sequence (:func:`appliance.sim.scenes.build_scene`).
        cameras: the rig (CameraGroup), full resolution.
        cfg: simulator settings (default :class:`SimConfig`); seed: detection noise seed.
        images: also render and write RGB PNGs.
        meta: extra entries for ``scene.json``; progress: optional callable(frame, total).
        gt_frame: callable(seq, t) -> {person id: (15, 4)} for gt.txt.
    """
    cfg = cfg or SimConfig()
    out = Path(out_dir)
    t_start = time.perf_counter()
    try:
        out.mkdir(parents=True, exist_ok=True)
        for sub in ("detection", "hands", "faces"):
            (out / sub).mkdir(exist_ok=True)
        if (out / "images").is_dir():      # an earlier dataset's frames: not this one's
            shutil.rmtree(out / "images")
    except OSError as exc:
        raise ApplianceError(f"{out}: cannot create the dataset folder ({exc.strerror})") from exc
    T = int(np.asarray(seq.present).shape[0])
    V = len(cameras)
    sim = FrameSimulator(cameras, cfg, seed=seed)
    body = [[] for _ in range(V)]
    hand_lines = [[] for _ in range(V)]
    face_lines = [[] for _ in range(V)]
    gt_frames = []
    P_all = int(np.asarray(seq.person_ids).shape[0])
    vis_body = np.zeros((T, V, P_all, 25), bool)
    vis_hands = np.zeros((T, V, P_all, 2, 21), bool)
    vis_face = np.zeros((T, V, P_all, 68), bool)
    summary = ExportSummary(str(out), T, V, int(np.asarray(seq.person_ids).shape[0]), 0.0)
    renderer = None
    if images:
        from appliance.render import Renderer

        renderer = Renderer(cameras[0].width, cameras[0].height, room=True)
        for cam in cameras:
            (out / "images" / cam.name).mkdir(parents=True, exist_ok=True)
    t_img = 0.0
    for t in range(T):
        fd = sim.simulate(seq, t)
        idx = np.flatnonzero(np.asarray(seq.present[t], dtype=bool))
        vis_body[t][:, idx] = fd.visibility.body
        vis_hands[t][:, idx] = fd.visibility.hands
        vis_face[t][:, idx] = fd.visibility.face
        for v in range(V):
            body[v].append(fd.body[v])
            hand_lines[v].append(json.dumps(hands_record(fd, v), separators=(",", ":")))
            face_lines[v].append(json.dumps(faces_record(fd, v), separators=(",", ":")))
            summary.body_candidates += sum(len(c) for c in fd.body[v].joints)
            summary.hand_boxes += sum(len(r.detections) for r in fd.hands[v])
            summary.faces += len(fd.faces[v])
        gt_frames.append(gt_frame(seq, t))
        if renderer is not None:
            t0 = time.perf_counter()
            write_frame_images(renderer, cameras, seq, t, out / "images")
            t_img += time.perf_counter() - t0
        if progress is not None:
            progress(t + 1, T)
    for v, cam in enumerate(cameras):
        write_detection_file(out / "detection" / f"{cam.name}.txt", body[v], cam.width, cam.height)
        (out / "hands" / f"{cam.name}.jsonl").write_text("\n".join(hand_lines[v]) + "\n")
        (out / "faces" / f"{cam.name}.jsonl").write_text("\n".join(face_lines[v]) + "\n")
    cameras.save(out / "calibration.json")
    write_skeleton_file(out / "gt.txt", 15, gt_frames)
    write_full_groundtruth(out / "groundtruth.npz", seq)
    np.savez_compressed(out / "visibility.npz", body=vis_body, hands=vis_hands, face=vis_face)
    info = {"format_version": FORMAT_VERSION, "frames": T, "cameras": V, "seed": int(seed),
            "person_ids": [int(p) for p in np.asarray(seq.person_ids)], "images": bool(images),
            "sim": cfg.to_dict()}
    info.update(meta or {})
    (out / "scene.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    summary.seconds = time.perf_counter() - t_start
    summary.seconds_images = t_img
    summary.seconds_detections = summary.seconds - t_img
    summary.files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    return summary


def write_full_groundtruth(path: Path, seq) -> None:
    """``groundtruth.npz`` (see the module docstring); deterministic bytes."""
    arrays = {
        "person_ids": np.asarray(seq.person_ids, dtype=np.int32),
        "present": np.asarray(seq.present, dtype=bool),
        "joints_body25": np.asarray(seq.joints_body25, dtype=np.float32),
        "hands": np.asarray(seq.hands, dtype=np.float32),
        "face68": np.asarray(seq.face68, dtype=np.float32),
        "hand_pose": np.asarray(seq.hand_pose, dtype=np.float32),
    }
    params = getattr(seq, "params", None) or {}
    if "jaw_rotvec" in params:  # a scene with faces that move (anny scenes)
        from appliance.sim.face_motion import EYE_BONES

        arrays.update({
            "joints_smplx": np.asarray(seq.joints_smplx, dtype=np.float32),
            "expression": np.asarray(params["expression"], dtype=np.float32),
            "expression_labels": np.asarray(seq.expression_labels, dtype=str),
            "jaw_rotvec": np.asarray(params["jaw_rotvec"], dtype=np.float32),
            "eye_rotvec": np.asarray(params["eye_rotvec"], dtype=np.float32),
            "eye_bones": np.asarray(EYE_BONES, dtype=str),
            "gaze": np.asarray(params["gaze"], dtype=np.float32),
            "talking": np.asarray(params["talking"], dtype=bool),
        })
    np.savez_compressed(path, **arrays)


def person_meshes(seq, t: int):
    """Renderer meshes of the people present in frame ``t`` (instance = person index)."""
    from appliance.render import Mesh

    idx = np.flatnonzero(np.asarray(seq.present[t], dtype=bool))
    if len(idx) == 0:
        return []
    verts = seq.vertices(t)
    return [Mesh(verts[p], seq.faces, seq.vertex_colors[p], instance=int(p)) for p in idx]


def write_frame_images(renderer, cameras, seq, t: int, root: Path) -> None:
    """Render frame ``t`` in every camera and write ``root/<cam>/<t:06d>.jpg``."""
    import cv2

    meshes = person_meshes(seq, t)
    for cam in cameras:
        res = renderer.render(cam, meshes)
        ok = cv2.imwrite(str(root / cam.name / f"{t:06d}.{IMAGE_EXT}"), res.rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:
            raise ApplianceError(f"{root / cam.name}: cannot write image of frame {t}")


# -- pictures -------------------------------------------------------------------------------

#: BODY25 limbs drawn on pictures (the PAF tree without the feet details).
_DRAW_LIMBS = [pair for pair in B.PAF_PAIRS]
_PALETTE = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240),
            (240, 50, 230), (210, 245, 60), (250, 190, 190), (0, 128, 128)]


def contact_sheet(seq, cameras, t: int, path: str | Path, scale: float = 0.5) -> Path:
    """One frame set: every view rendered, ground-truth skeletons drawn, tiled into a PNG.

    ``scale`` shrinks each view (0.5: 512 px tiles for a 1024 px rig).
    """
    import cv2

    from appliance.render import Renderer

    if not 0 <= t < np.asarray(seq.present).shape[0]:
        raise ApplianceError(f"contact sheet: frame {t} is outside the sequence (0..{np.asarray(seq.present).shape[0] - 1})")
    renderer = Renderer(cameras[0].width, cameras[0].height, room=True)
    meshes = person_meshes(seq, t)
    idx = np.flatnonzero(np.asarray(seq.present[t], dtype=bool))
    joints = np.asarray(seq.joints_body25[t], dtype=np.float64)
    tiles = []
    for cam in cameras:
        img = np.ascontiguousarray(renderer.render(cam, meshes).rgb[..., ::-1])
        thick = max(2, int(round(cam.width / 300)))
        for k, p in enumerate(idx):
            color = _PALETTE[int(np.asarray(seq.person_ids)[p]) % len(_PALETTE)][::-1]
            uv, z = cam.project(joints[p], return_depth=True)
            for a, b in _DRAW_LIMBS:
                if z[a] > 0 and z[b] > 0 and np.isfinite(uv[[a, b]]).all():
                    pa = tuple(int(round(x)) for x in uv[a])
                    pb = tuple(int(round(x)) for x in uv[b])
                    cv2.line(img, pa, pb, color, thick, cv2.LINE_AA)
            for j in range(B.NUM_JOINTS):
                if z[j] > 0 and np.isfinite(uv[j]).all():
                    cv2.circle(img, tuple(int(round(x)) for x in uv[j]), thick + 1, color, -1, cv2.LINE_AA)
        if scale != 1.0:
            img = cv2.resize(img, (int(cam.width * scale), int(cam.height * scale)), interpolation=cv2.INTER_AREA)
        cv2.putText(img, f"camera {cam.name}  frame {t}", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2,
                    cv2.LINE_AA)
        tiles.append(img)
    cols = int(np.ceil(np.sqrt(len(tiles))))
    rows = int(np.ceil(len(tiles) / cols))
    h = max(t_.shape[0] for t_ in tiles)
    w = max(t_.shape[1] for t_ in tiles)
    sheet = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * h:r * h + tile.shape[0], c * w:c * w + tile.shape[1]] = tile
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), sheet):
        raise ApplianceError(f"{path}: cannot write the contact sheet")
    return path


def write_rrd(seq, cameras, path: str | Path, dataset_dir: str | Path | None = None, max_frames: int | None = None,
              fps: float = 30.0) -> Path:
    """A rerun recording of the scene, in the layout and entities of :mod:`appliance.viz.rerun_log`:
    the cameras, the ground-truth BODY25 skeletons (``world/skeletons``, "person N", reprojected
    into every view), the detected BODY25 candidates and the frames (from ``dataset_dir``, when
    it has them). Timeline ``frame``."""
    from appliance.datasets.fourda import load_dataset
    from appliance.viz.rerun_log import RerunLog

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    log = RerunLog("appliance_sim", rrd_path=str(path), fps=fps)
    log.log_rig(cameras)
    frames = None
    if dataset_dir is not None and (Path(dataset_dir) / "detection").is_dir():
        frames = load_dataset(dataset_dir).frames
    T = int(np.asarray(seq.present).shape[0])
    if max_frames is not None:
        T = min(T, int(max_frames))
    ids = np.asarray(seq.person_ids)
    for t in range(T):
        log.set_frame(t)
        joints = np.asarray(seq.joints_body25[t], dtype=np.float64)
        present = np.flatnonzero(np.asarray(seq.present[t], dtype=bool))
        log.log_skeletons([(int(ids[p]), np.hstack([joints[p], np.ones((len(joints[p]), 1))])) for p in present])
        if frames is not None:
            for v, cam in enumerate(cameras):
                log.log_detections(cam.name, frames[t][v])
                img = Path(dataset_dir) / "images" / cam.name / f"{t:06d}.{IMAGE_EXT}"
                if img.exists():
                    log.log_image(cam.name, img.read_bytes())
    log.close()
    return path


# -- reading a simulated dataset back (for the sim services) ---------------------------------

@dataclass
class SimDataset:
    """A dataset written by :func:`export_sequence`, loaded for the sim services.

    Attributes:
        root: the folder; info: scene.json; cameras: the rig; body: per frame, one
        ViewDetections per camera (pixels); faces: per frame, per camera, the face records
        (JSON); hands: per frame, per camera, the ground-truth-RoI hand records (JSON);
        groundtruth / visibility: the npz arrays (see the module docstring); cfg: the
        SimConfig it was made with.
    """

    root: Path
    info: dict
    cameras: object
    body: list
    faces: list
    hands: list
    groundtruth: dict
    visibility: dict
    cfg: SimConfig

    @property
    def num_frames(self) -> int:
        return len(self.body)

    def image_path(self, camera: str, frame: int) -> Path:
        return self.root / "images" / camera / f"{frame:06d}.{IMAGE_EXT}"


def load_sim_dataset(root: str | Path) -> SimDataset:
    """Load a simulated dataset; raises DataFormatError/ApplianceError naming the bad file."""
    from appliance.datasets.fourda import load_dataset
    from appliance.errors import DataFormatError
    from appliance.sim.config import sim_config_from_dict

    root = Path(root)
    ds = load_dataset(root)
    info_path = root / "scene.json"
    try:
        info = json.loads(info_path.read_text())
    except OSError as exc:
        raise DataFormatError(f"{info_path}: cannot read ({exc.strerror}); not a simulated dataset?") from exc
    except json.JSONDecodeError as exc:
        raise DataFormatError(f"{info_path}: not valid JSON ({exc.msg})") from exc
    sim_table = {k: v for k, v in info.get("sim", {}).items()}
    cfg = sim_config_from_dict(sim_table, str(info_path))

    def lines(sub: str) -> list:
        per_cam = []
        for cam in ds.cameras:
            path = root / sub / f"{cam.name}.jsonl"
            try:
                recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            except OSError as exc:
                raise DataFormatError(f"{path}: cannot read ({exc.strerror})") from exc
            except json.JSONDecodeError as exc:
                raise DataFormatError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from exc
            if len(recs) != ds.num_frames:
                raise DataFormatError(f"{path}: {len(recs)} frames, the detections have {ds.num_frames}")
            per_cam.append(recs)
        return [[per_cam[v][t] for v in range(len(per_cam))] for t in range(ds.num_frames)]

    def npz(name: str) -> dict:
        path = root / name
        try:
            with np.load(path) as data:
                return {k: data[k] for k in data.files}
        except (OSError, ValueError) as exc:
            raise DataFormatError(f"{path}: cannot read ({exc})") from exc

    return SimDataset(root, info, ds.cameras, ds.frames, lines("faces"), lines("hands"), npz("groundtruth.npz"),
                      npz("visibility.npz"), cfg)
