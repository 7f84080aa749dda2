"""``appliance eval sim``: the whole pipeline on a simulated scene, fitted people against ground truth.

Makes the scene (``appliance sim --scene NAME --seed S --frames F [--cameras N]``, reused when
the same one is under ``--out``), runs the studio services on it through the supervisor
(sim grabbers -> sim detector -> association -> bootstrap -> fitting, lossless,
configs/studio.toml with one grabber per camera) and records the skeletons, hand and face
associations and the ``smplx`` stream (services/stream_recorder.py). ``--detector onnx``
renders the scene's frames (``--images``, folder ``...-img``) and runs configs/studio_onnx.toml
instead: the grabbers publish the rendered pixels and the inference service (the real networks,
``appliance models install``) replaces the sim detector; the scoring is the same. Then it scores:

- the **two-stage** fit as streamed: every ``smplx`` person is posed from its message
  (appliance.fitting.posing.Poser), BODY25 / hands / face landmarks against groundtruth.npz;
- the paper's ablation, refitted in this process on the recorded inputs (with the pipeline
  config's ``[fitting]`` table, each person scored as the stream would carry it): ``regression_only``
  (hands from the pose regression, its 2D joints in stage 2), ``keypoints_only`` (no
  regression), ``two_stage`` (the same as the service; its time is the fitting time);
- MPJPE (mm) of body (BODY25), head (68 face landmarks), left and right hand (21 joints);
  median 2D reprojection error of visible hand keypoints; hand-to-(person, side) assignment
  accuracy over all views; fitting ms per person-frame (appliance.evaluation.fitting);
- jitter: ``accel_error_mm`` per part, the mean |a_fit - a_true| of the joints' accelerations
  (mm per frame^2; ``accel_true_mm``: the true motion's own), and ``smoothed``: MPJPE and
  acceleration error of the stream after a client's One Euro smoothing
  (appliance.client.smoothing, its default settings), and ``smoothed_take``: the same after the
  no-lag smoothing of a recorded take (``appliance export --smooth``).

``--json`` prints ``{"mpjpe_mm": {"body", "head", "left_hand", "right_hand"},
"hand_reprojection_px_median", "hand_assignment_pct", "fit_ms_per_person_frame", "ablation":
{mode: {"mpjpe_mm": ...}}, ...}``. ``--out DIR`` also writes ``DIR/<scene>-joints.jsonl``: a
first line ``{"format": "appliance-eval-sim-joints", "version": 1, "parts": {...}}`` then one
line per frame ``{"frame": t, "people": [{"id": track id, "gt": ground-truth person index or
null, "pred": {"body25": 25x3, "left_hand": 21x3, "right_hand": 21x3, "face68": 68x3},
"true": {...same...}}]}``, metres, world frame, rounded to 0.1 mm.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from appliance.errors import ApplianceError

REPO = Path(__file__).resolve().parents[2]
STUDIO_CONFIG = REPO / "configs" / "studio.toml"
#: the base config of each ``--detector``: the sim detector, or the real networks on rendered frames
DETECTOR_CONFIGS = {"sim": STUDIO_CONFIG, "onnx": REPO / "configs" / "studio_onnx.toml"}
MODES = ("regression_only", "keypoints_only", "two_stage")
SCENES = ("studio", "duo_close", "crowd", "solo")


def register(sub, groups) -> None:
    p = groups["eval"].add_parser("sim", help="the whole pipeline with fitting on a simulated scene, against "
                                              "ground truth (MPJPE per part, hands, ablation)", description=__doc__)
    p.add_argument("--scene", default="studio", choices=SCENES, help="scene (default studio)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--frames", type=int, default=300, help="frames (default 300)")
    p.add_argument("--cameras", type=int, default=None, help="cameras (default: the scene's)")
    p.add_argument("--out", default="out/eval_sim", help="folder for the dataset, recording and joints "
                                                         "(default out/eval_sim)")
    p.add_argument("--detector", choices=tuple(DETECTOR_CONFIGS), default="sim",
                   help="sim: the sim detector (configs/studio.toml); onnx: the real networks on the rendered "
                        "frames (configs/studio_onnx.toml, renders the scene's images; `appliance models install`)")
    p.add_argument("--no-ablation", action="store_true", help="skip the in-process ablation refits")
    p.add_argument("--picture", default=None, metavar="PNG",
                   help="also render the fitted people of one frame (--picture-frame, default the middle) "
                        "into three views")
    p.add_argument("--picture-frame", type=int, default=None)
    p.add_argument("--timeout", type=float, default=900.0, help="give up on the pipeline after this many seconds")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


# -- dataset and pipeline ---------------------------------------------------------------------

def sim_dataset(out_dir: Path, scene: str, frames: int, seed: int, cameras: int | None,
                images: bool = False) -> tuple[Path, bool]:
    """The scene's dataset under ``out_dir`` (generated unless the same one is there);
    ``images``: with rendered frames (folder name ending ``-img``)."""
    from appliance.commands.sim import generate
    from appliance.sim.export import FORMAT_VERSION

    if frames <= 0:
        raise ApplianceError(f"--frames {frames}: must be > 0")
    name = f"{scene}-f{frames}-s{seed}" + (f"-c{cameras}" if cameras else "") + ("-img" if images else "")
    root = out_dir / name
    try:
        info = json.loads((root / "scene.json").read_text())
        ok = (info.get("scene") == scene and info.get("frames") == frames and info.get("seed") == seed
              and info.get("format_version") == FORMAT_VERSION and (bool(info.get("images")) or not images))
    except (OSError, ValueError):
        ok = False
    if ok:
        return root, False
    generate(scene, str(root), frames=frames, seed=seed, cameras=cameras, images=images)
    return root, True


def pipeline_config(dataset: Path, recording: Path, jsonl: Path, base: Path = STUDIO_CONFIG) -> dict:
    """``base`` (configs/studio.toml, or studio_onnx.toml for the real networks) with one sim
    grabber per camera of ``dataset``, lossless and self-ending, recording skeletons, hands,
    faces and smplx to ``recording``. The grabbers publish the rendered frames when the config
    runs the inference service (grey frames for the sim detector)."""
    from appliance.bus.session import free_local_port
    from appliance.geometry import CameraGroup
    from appliance.service.config import load_config
    from appliance.service.supervisor import until_done_config
    from appliance.sim.playback import rendered_images

    cfg = load_config(base)
    cams = CameraGroup.load(dataset / "calibration.json").names
    old = cfg.get("services", {})
    grab = next((s for s in old.values() if s.get("module") == "sim_grabber"), {})
    pixels = any(s.get("module", n) == "inference" for n, s in old.items())
    if pixels and rendered_images(dataset) is None:
        raise ApplianceError(f"{dataset}: no rendered images (the inference service needs `appliance sim --images`)")
    services: dict = {}
    for i, cam in enumerate(cams):
        services[f"grabber_{i}"] = {**grab, "module": "sim_grabber", "camera": cam, "dataset": str(dataset),
                                    "blank_images": not pixels}
    for name, sec in old.items():
        module = sec.get("module", name)
        if module in ("sim_grabber", "rerun_logger"):
            continue
        sec = dict(sec)
        if module == "sim_detector":
            sec["dataset"] = str(dataset)
            sec["grabbers"] = [f"grabber_{i}" for i in range(len(cams))]
        if module == "inference":
            sec["calibration"] = str(dataset / "calibration.json")
            sec["grabbers"] = [f"grabber_{i}" for i in range(len(cams))]
        if module == "recorder":
            sec["out"] = str(jsonl)
        if module == "stream_recorder":
            sec["out"] = str(recording)
            sec["streams"] = ["skeletons", "hand_associations", "face_associations", "smplx"]
        sec.setdefault("log_level", "WARNING")
        services[name] = sec
    if not any(s.get("module", n) == "stream_recorder" for n, s in services.items()):
        services["stream_recorder"] = {"out": str(recording), "log_level": "WARNING",
                                       "streams": ["skeletons", "hand_associations", "face_associations", "smplx"]}
    if not any(s.get("module", n) == "fitting" for n, s in services.items()):
        raise ApplianceError(f"{base}: no fitting service in [services.*]")
    services.setdefault("router", {"module": "router"}).setdefault("log_level", "WARNING")
    cfg["services"] = services
    cfg.setdefault("bus", {})["endpoint"] = f"tcp/127.0.0.1:{free_local_port()}"
    cfg.setdefault("supervisor", {})["status"] = False
    return until_done_config(cfg, base)


def run_pipeline(dataset: Path, out_dir: Path, timeout_s: float, base: Path = STUDIO_CONFIG) -> tuple[Path, float]:
    from appliance.commands.up import run_up, write_run_config

    recording = out_dir / f"{dataset.name}.msgpack"
    jsonl = out_dir / f"{dataset.name}.jsonl"
    cfg = pipeline_config(dataset, recording, jsonl, base)
    cfg_path = write_run_config(cfg, recording)
    t0 = time.perf_counter()
    try:
        code, _ = run_up(cfg, cfg_path, until_done=True, timeout_s=timeout_s)
    finally:
        cfg_path.unlink(missing_ok=True)
    if code != 0:
        raise ApplianceError(f"the pipeline on {dataset} failed (exit code {code}); see the messages above")
    return recording, time.perf_counter() - t0


def read_frames(recording: Path) -> dict[int, dict]:
    """frame -> {message type: body} of a recording."""
    from appliance.bus.recording import read_recording

    frames: dict[int, dict] = {}
    for rec in read_recording(recording):
        frames.setdefault(int(rec.body["frame"]), {})[rec.type] = rec.body
    return frames


# -- scoring ----------------------------------------------------------------------------------

def streamed_fits(frames: dict[int, dict], model) -> dict:
    """frame -> FittedPerson list posed from the recorded ``smplx`` messages."""
    from appliance.evaluation.fitting import FittedPerson
    from appliance.fitting.fitter import BLOCK
    from appliance.fitting.posing import Poser

    poser = Poser(model, landmarks="fitting")
    out = {}
    for t, fr in frames.items():
        msg = fr.get("smplx")
        if msg is None:
            continue
        people = []
        for p in msg["people"]:
            pts = poser.joints(p)
            people.append(FittedPerson(int(p["id"]), pts[BLOCK["body25"]],
                                       np.stack([pts[BLOCK["left_hand"]], pts[BLOCK["right_hand"]]]),
                                       pts[BLOCK["face68"]]))
        out[t] = people
    return out


def refit(frames: dict[int, dict], cameras, model, mode: str, fitting: dict | None = None) -> tuple[dict, float]:
    """frame -> FittedPerson list from fitting the recorded inputs again in this process, and
    the fitting time in ms per person-frame (wall, this process). ``fitting``: the pipeline
    config's ``[fitting]`` table (``mode`` replaced). Each person is scored as the stream
    carries it: posed from its ``smplx`` record (the model's own landmarks, without the
    detector observation model's offsets)."""
    from appliance.bus.convert import fitting_observations
    from appliance.evaluation.fitting import FittedPerson
    from appliance.fitting import FittingConfig, TotalFitter
    from appliance.fitting.fitter import BLOCK
    from appliance.fitting.posing import Poser
    from appliance.fitting.stream import person_record

    fitter = TotalFitter(cameras, FittingConfig.from_table({**(fitting or {}), "mode": mode}), model)
    fitter.shapes.warm_up()
    poser = Poser(model, landmarks="fitting")
    out, seconds, n = {}, 0.0, 0
    for t in sorted(frames):
        fr = frames[t]
        if "skeletons" not in fr:
            continue
        people = fitting_observations(fr["skeletons"], fr.get("hand_associations"), fr.get("face_associations"),
                                      cameras.names)
        t0 = time.perf_counter()
        res = fitter.fit(t, people)
        seconds += time.perf_counter() - t0
        n += len(people)
        out[t] = []
        for r in res:
            pts = poser.joints(person_record(r, model.expression_labels))
            out[t].append(FittedPerson(r.track_id, pts[BLOCK["body25"]],
                                       np.stack([pts[BLOCK["left_hand"]], pts[BLOCK["right_hand"]]]),
                                       pts[BLOCK["face68"]]))
    return out, (1000.0 * seconds / n if n else 0.0)


def _fitting_table(config: Path) -> dict:
    """The ``[fitting]`` table of a pipeline config (empty: the defaults)."""
    from appliance.service.config import load_config

    return dict(load_config(config).get("fitting", {}))


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    return x


def write_joints(path: Path, fits: dict, gt: dict) -> None:
    from appliance.evaluation.fitting import match_people

    def r(a):
        return np.round(np.asarray(a, dtype=np.float64), 4).tolist()

    with path.open("w") as fh:
        fh.write(json.dumps({"format": "appliance-eval-sim-joints", "version": 1,
                             "parts": {"body25": 25, "left_hand": 21, "right_hand": 21, "face68": 68},
                             "units": "metres, world frame"}) + "\n")
        for t in sorted(fits):
            match = match_people(t, fits[t], gt)
            people = []
            for p in fits[t]:
                k = match.get(p.track_id)
                entry = {"id": p.track_id, "gt": k,
                         "pred": {"body25": r(p.body25), "left_hand": r(p.hands[0]), "right_hand": r(p.hands[1]),
                                  "face68": r(p.face68)}}
                if k is not None:
                    entry["true"] = {"body25": r(gt["joints_body25"][t, k]), "left_hand": r(gt["hands"][t, k, 0]),
                                     "right_hand": r(gt["hands"][t, k, 1]), "face68": r(gt["face68"][t, k])}
                people.append(entry)
            fh.write(json.dumps({"frame": t, "people": people}, separators=(",", ":")) + "\n")


def _scored(frames: dict[int, dict], bodies: dict[int, dict], model, gt: dict) -> dict:
    """MPJPE and acceleration error of the recording's frames with their ``smplx`` bodies
    replaced by ``bodies`` (frame -> body)."""
    from appliance.evaluation.fitting import accel_error, mpjpe

    fits = streamed_fits({t: dict(fr, smplx=bodies[t]) if t in bodies else fr for t, fr in frames.items()}, model)
    accel = accel_error(fits, gt)
    accel.pop("accel_true_mm")
    return {**mpjpe(fits, gt), **accel}


def evaluate(dataset: Path, recording: Path, ablation: bool = True, fitting: dict | None = None,
             smoothed: bool = True) -> dict:
    from appliance.bodymodels.anny_model import load_anny_model
    from appliance.client.smoothing import TAKE_CUTOFF_HZ, StreamSmoother, smooth_bodies
    from appliance.evaluation.fitting import accel_error, hand_assignment_pct, hand_reprojection_px, mpjpe
    from appliance.sim.export import load_sim_dataset

    ds = load_sim_dataset(dataset)
    frames = read_frames(recording)
    model = load_anny_model()
    fits = streamed_fits(frames, model)
    if not fits:
        raise ApplianceError(f"{recording}: no smplx messages recorded")
    gt, vis = ds.groundtruth, ds.visibility
    scores = mpjpe(fits, gt)
    hands = {t: fr["hand_associations"]["hands"] for t, fr in frames.items() if "hand_associations" in fr}
    pct, kept = hand_assignment_pct(hands, fits, gt, ds.cameras)
    figures = {
        "scene": ds.info.get("scene"), "seed": ds.info.get("seed"), "frames": len(fits),
        "cameras": len(ds.cameras), "people": int(len(gt["person_ids"])),
        "mpjpe_mm": scores["mpjpe_mm"], "person_frames": scores["person_frames"],
        "hand_reprojection_px_median": hand_reprojection_px(fits, gt, vis, ds.cameras),
        "hand_assignment_pct": pct, "hand_views_kept": kept, **accel_error(fits, gt),
    }
    if smoothed:
        # what a client's One Euro smoothing (its defaults) and `appliance export --smooth` (no lag)
        # make of the stream (appliance.client.smoothing)
        order = sorted(t for t, fr in frames.items() if "smplx" in fr)
        smoother = StreamSmoother()
        live = {t: smoother.smooth(frames[t]["smplx"]) for t in order}
        take = dict(zip(order, smooth_bodies([frames[t]["smplx"] for t in order])))
        figures["smoothed"] = {"settings": vars(smoother.s), **_scored(frames, live, model, gt)}
        figures["smoothed_take"] = {"min_cutoff_hz": TAKE_CUTOFF_HZ, **_scored(frames, take, model, gt)}
    if ablation:
        figures["ablation"] = {}
        for mode in MODES:
            refits, ms = refit(frames, ds.cameras, model, mode, fitting)
            figures["ablation"][mode] = {**mpjpe(refits, gt), "hand_reprojection_px_median":
                                         hand_reprojection_px(refits, gt, vis, ds.cameras), "fit_ms_per_person_frame": ms}
            if mode == "two_stage":
                figures["fit_ms_per_person_frame"] = ms
    return figures, fits, gt


def run(args) -> int:
    from appliance.commands._common import print_figures

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    onnx = args.detector == "onnx"
    dataset, generated = sim_dataset(out_dir, args.scene, args.frames, args.seed, args.cameras, images=onnx)
    t_sim = time.perf_counter() - t0
    recording, t_pipe = run_pipeline(dataset, out_dir, args.timeout, DETECTOR_CONFIGS[args.detector])
    figures, fits, gt = evaluate(dataset, recording, ablation=not args.no_ablation,
                                 fitting=_fitting_table(DETECTOR_CONFIGS[args.detector]))
    figures.update({"detector": args.detector, "dataset": str(dataset), "dataset_generated": generated, "seconds_dataset": round(t_sim, 2),
                    "seconds_pipeline": round(t_pipe, 2), "recording": str(recording)})
    path = out_dir / f"{args.scene}-joints.jsonl"
    write_joints(path, fits, gt)
    figures["joints_jsonl"] = str(path)
    if args.picture:
        from appliance.sim.export import load_sim_dataset
        from appliance.viz.fitted_sheet import fitted_sheet

        frames = read_frames(recording)
        t = args.picture_frame if args.picture_frame is not None else sorted(frames)[len(frames) // 2]
        if t not in frames or "smplx" not in frames[t]:
            raise ApplianceError(f"--picture-frame {t}: no smplx message for that frame")
        figures["picture"] = str(fitted_sheet(frames[t]["smplx"]["people"], load_sim_dataset(dataset).cameras,
                                              args.picture))
    print_figures(_finite(figures), args.json, title=f"eval sim: {args.scene}, seed {args.seed}, {args.frames} frames, "
                                                     f"{args.detector} detector")
    return 0
