"""``appliance demo``: what ``make demo`` runs.

Default scene ``studio`` (the synthetic studio): makes the studio dataset once under
``<out>/studio`` (``appliance sim --scene studio --frames 300 --seed 0``; no images unless
``--images``; reused when its ``scene.json`` matches), then runs the services of
``configs/studio.toml`` -- six sim grabbers -> sim detector -> association -> recorder +
rerun logger (``--detector onnx``: ``configs/studio_onnx.toml``, the rendered frames through
the real networks of the inference service; implies ``--images``) -- through the same supervisor code path as ``appliance up --config
configs/studio.toml`` (appliance.commands.up.run_up), in its lossless ``--until-done`` form
(appliance.service.supervisor.until_done_config): the run ends by itself once the scene has
been played. Writes ``<out>/studio.jsonl`` and ``<out>/studio.rrd`` and prints what it
captured: frames, people per frame, track ids, pipeline fps and per-service latency, hand and
face detection counts, and the PCP against the scene's ground truth (studio head rule,
appliance.evaluation.head_rules).

``--scene shelf`` replays Shelf's detections (router -> replay source -> association ->
recorder + rerun logger, appliance.service.pipeline) and prints the same summary (PCP with
the 4DA head rule).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from appliance.commands._common import print_figures
from appliance.errors import ApplianceError

REPO = Path(__file__).resolve().parents[2]
SHELF = REPO.parent / "shared" / "datasets" / "shelf"
STUDIO_CONFIG = REPO / "configs" / "studio.toml"
#: ``--detector onnx``: the real networks on the rendered frames
ONNX_CONFIG = REPO / "configs" / "studio_onnx.toml"
SCENES = ("studio", "shelf")
DEFAULT_SCENE = "studio"
#: the studio dataset the demo makes (what configs/studio.toml expects under out/)
STUDIO_FRAMES, STUDIO_SEED = 300, 0


def register(sub, groups) -> None:
    p = sub.add_parser("demo", help="run the studio scene through the pipeline (appliance up) and summarise "
                                    "(make demo)", description=__doc__)
    p.add_argument("--out", default="out", help="output folder (default out/)")
    p.add_argument("--scene", default=DEFAULT_SCENE, choices=SCENES, help=f"scene (default {DEFAULT_SCENE})")
    p.add_argument("--dataset", default=None, help="use this dataset folder instead of the scene's "
                                                   "(studio: an appliance sim dataset)")
    p.add_argument("--frames", type=int, default=STUDIO_FRAMES,
                   help=f"studio: frames of the generated scene (default {STUDIO_FRAMES})")
    p.add_argument("--seed", type=int, default=STUDIO_SEED, help=f"studio: scene seed (default {STUDIO_SEED})")
    p.add_argument("--images", action="store_true", help="studio: render the frames (slower; the grabbers "
                                                         "publish them instead of grey frames)")
    p.add_argument("--detector", choices=("sim", "onnx"), default="sim",
                   help="studio: sim detector (configs/studio.toml) or the real networks on the rendered frames "
                        "(configs/studio_onnx.toml; implies --images; needs `appliance models install`)")
    p.add_argument("--max-frames", type=int, default=0, help="play at most N frames (0: all)")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")
    p.add_argument("--config", default=None,
                   help="studio: services config (default configs/studio.toml); shelf: base config "
                        "(default configs/replay.toml)")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    p.set_defaults(func=run)


# -- the studio dataset -------------------------------------------------------------------------

def studio_dataset(out_dir: Path, frames: int = STUDIO_FRAMES, seed: int = STUDIO_SEED,
                   images: bool = False) -> tuple[Path, bool]:
    """The studio dataset under ``out_dir`` (``studio`` for the default scene, else
    ``studio-f<frames>-s<seed>``), generated unless one with the same scene, frames, seed and
    format (and images, when asked) is there. Returns ``(folder, generated)``."""
    from appliance.sim.export import FORMAT_VERSION

    name = "studio" if (frames, seed) == (STUDIO_FRAMES, STUDIO_SEED) else f"studio-f{frames}-s{seed}"
    root = out_dir / name
    try:
        info = json.loads((root / "scene.json").read_text())
        matches = (info.get("scene") == "studio" and info.get("frames") == frames and info.get("seed") == seed
                   and info.get("format_version") == FORMAT_VERSION and (info.get("images") or not images))
    except (OSError, ValueError):
        matches = False
    if matches:
        return root, False
    from appliance.commands.sim import generate

    if frames <= 0:
        raise ApplianceError(f"--frames {frames}: must be > 0")
    generate("studio", str(root), frames=frames, seed=seed, images=images)
    return root, True


def studio_config(dataset: Path, jsonl: Path, rrd: Path | None, base: str | Path = STUDIO_CONFIG,
                  max_frames: int = 0) -> dict:
    """configs/studio.toml made lossless and self-ending (``until_done_config``), pointed at
    ``dataset`` and the demo's outputs, on a fresh loopback port (so a live ``appliance up``
    on the config's port is not disturbed)."""
    from appliance.bus.session import free_local_port
    from appliance.service.config import load_config
    from appliance.service.supervisor import until_done_config
    from appliance.sim.playback import rendered_images

    cfg = load_config(base)
    services = cfg.get("services", {})
    pixels = any(s.get("module", n) == "inference" for n, s in services.items())
    if pixels and rendered_images(dataset) is None:
        raise ApplianceError(f"{dataset}: no rendered images (the inference service needs `appliance sim --images`; "
                             "run the demo with --images)")
    for name, sec in services.items():
        module = sec.get("module", name)
        sec.setdefault("log_level", "WARNING")
        if module in ("sim_grabber", "sim_detector"):
            sec["dataset"] = str(dataset)
        if module == "sim_grabber":
            sec["blank_images"] = not pixels  # grey frames where the dataset has none (sim detector)
            if max_frames:
                sec["max_frames"] = int(max_frames)
        if module == "inference":             # the real networks: this dataset's rig and grabbers
            sec["calibration"] = str(dataset / "calibration.json")
            sec["grabbers"] = [n for n, g in services.items() if g.get("module", n) == "sim_grabber"]
    recorders = [n for n, s in services.items() if s.get("module", n) == "recorder"]
    loggers = [n for n, s in services.items() if s.get("module", n) == "rerun_logger"]
    if len(recorders) != 1:
        raise ApplianceError(f"{base}: the demo needs exactly one recorder service (has {recorders})")
    services[recorders[0]]["out"] = str(jsonl)
    services[recorders[0]]["stats_out"] = str(jsonl.with_name(jsonl.name + ".stats.json"))
    for name, sec in services.items():
        if sec.get("module", name) == "stream_recorder":
            sec["out"] = str(jsonl.with_suffix(".msgpack"))
        if sec.get("module", name) == "fitting":
            sec["stats_out"] = str(jsonl.with_name(jsonl.name + ".fitting.json"))
    for name in loggers:
        if rrd is None:
            del services[name]
        else:
            services[name]["rrd"] = str(rrd)
    if rrd is not None and not loggers:
        services["rerun_logger"] = {"rrd": str(rrd)}
    services.setdefault("router", {"module": "router"}).setdefault("log_level", "WARNING")
    cfg.setdefault("bus", {})["endpoint"] = f"tcp/127.0.0.1:{free_local_port()}"
    cfg.setdefault("supervisor", {})["status"] = False
    return until_done_config(cfg, base)


class DetectionCounter:
    """Counts hand / face detections and associations seen on the bus (Supervisor taps).

    Per stream: messages, items (hands or faces, over all views for detections) and, for the
    associations, the views per item."""

    #: figure name -> (message type, key function name, items per message, views per item or None)
    STREAMS = {
        "hand_detections": ("hand_detections", "hand_detections", lambda b: sum(len(v["hands"]) for v in b["views"]), None),
        "face_detections": ("face_detections", "face_detections", lambda b: sum(len(v["faces"]) for v in b["views"]), None),
        "hand_associations": ("hand_associations", "hand_associations", lambda b: len(b["hands"]),
                              lambda b: sum(len(h["views"]) for h in b["hands"])),
        "face_associations": ("face_associations", "face_associations", lambda b: len(b["faces"]),
                              lambda b: sum(len(f["views"]) for f in b["faces"])),
    }

    def __init__(self):
        self._lock = threading.Lock()
        self.bad = 0
        self.counts = {name: [0, 0, 0] for name in self.STREAMS}  # messages, items, views

    def _count(self, sample, name: str) -> None:
        from appliance.bus.codec import decode

        type_name, _, items, views = self.STREAMS[name]
        try:
            body = decode(sample.payload.to_bytes(), type_name)
        except Exception:  # noqa: BLE001 - a bad message is the services' problem, not the summary's
            with self._lock:
                self.bad += 1
            return
        with self._lock:
            c = self.counts[name]
            c[0] += 1
            c[1] += items(body)
            c[2] += views(body) if views else 0

    def taps(self, rig: str) -> list:
        from appliance.bus import keys

        return [(getattr(keys, key_fn)(rig), lambda s, _n=name: self._count(s, _n))
                for name, (_, key_fn, _, _) in self.STREAMS.items()]

    def figures(self) -> dict:
        out = {}
        for name, (_, _, _, views) in self.STREAMS.items():
            msgs, n, v = self.counts[name]
            item = "hands" if name.startswith("hand") else "faces"
            out[name] = {"messages": msgs, item: n}
            if views:
                out[name][f"views_per_{item[:-1]}"] = v / n if n else 0.0
        return out


def run_studio(args, out_dir: Path) -> tuple[int, dict, Path, Path, Path | None]:
    """Generate (once) and run the studio through the supervisor; returns
    ``(exit code, figures, dataset, jsonl, rrd)``."""
    from appliance.commands.up import run_up, write_run_config

    t0 = time.perf_counter()
    onnx = args.detector == "onnx"
    if args.dataset:
        dataset, generated = Path(args.dataset), False
        if not (dataset / "scene.json").exists():
            raise ApplianceError(f"{dataset}: not an appliance sim dataset (no scene.json)")
    else:
        dataset, generated = studio_dataset(out_dir, args.frames, args.seed, args.images or onnx)
    t_sim = time.perf_counter() - t0
    jsonl = out_dir / "studio.jsonl"
    rrd = None if args.no_rrd else out_dir / "studio.rrd"
    for p in (jsonl, rrd):
        if p is not None and p.exists():
            p.unlink()
    cfg = studio_config(dataset, jsonl, rrd, args.config or (ONNX_CONFIG if onnx else STUDIO_CONFIG), args.max_frames)
    cfg_path = write_run_config(cfg, jsonl)
    counter = DetectionCounter()
    t1 = time.perf_counter()
    try:
        code, sup = run_up(cfg, cfg_path, until_done=True, timeout_s=args.timeout, monitor=True,
                           taps=counter.taps(cfg["bus"].get("rig", "studio")))
    finally:
        cfg_path.unlink(missing_ok=True)
    wall = time.perf_counter() - t1
    stats_path = Path(cfg["services"][next(n for n, s in cfg["services"].items()
                                           if s.get("module", n) == "recorder")]["stats_out"])
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    stats_path.unlink(missing_ok=True)
    report = sup.service_report()
    chain = [n for n in ("sim_detector", "inference", "association", "recorder") if n in report]
    figures = {
        "dataset_generated": generated,
        "seconds_dataset": round(t_sim, 3),
        "seconds_pipeline": round(wall, 3),
        "pipeline_fps": stats.get("fps", 0.0),
        # received -> handled per service, queueing included: the lossless run pushes frames as
        # fast as the slowest service takes them, so this is queue time, not live latency
        "latency_ms": {n: round(report[n]["latency_ms_mean"], 3) for n in report},
        "latency_ms_detector_to_recorder": round(sum(report[n]["latency_ms_mean"] for n in chain), 3),
        "dropped": sum(r["dropped"] for r in report.values()),
        "errors": sum(r["errors"] for r in report.values()),
    }
    figures.update(counter.figures())
    figures["fitting"] = _fitting_figures(cfg, dataset, jsonl.with_suffix(".msgpack"))
    return code, figures, dataset, jsonl, rrd


def _fitting_figures(cfg: dict, dataset: Path, recording: Path) -> dict:
    """What the fitting service did: smplx frames, ms per person-frame (its own clock) and,
    against the scene's ground truth, MPJPE per part and the hand figures (eval sim's scoring)."""
    fit = [s for n, s in cfg["services"].items() if s.get("module", n) == "fitting"]
    if not fit:
        return {"enabled": False}
    out: dict = {"enabled": True}
    stats = Path(fit[0].get("stats_out", ""))
    if stats.is_file():
        out.update(json.loads(stats.read_text()))
        stats.unlink()
    if recording.exists() and (dataset / "groundtruth.npz").exists():
        from appliance.commands.eval_sim import evaluate

        try:
            scores, _, _ = evaluate(dataset, recording, ablation=False, smoothed=False)
        except ApplianceError as exc:
            return {**out, "error": str(exc)}
        out.update({k: scores[k] for k in ("mpjpe_mm", "hand_reprojection_px_median", "hand_assignment_pct")})
        out["recording"] = str(recording)
    return out


def run(args) -> int:
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.scene == "studio":
        code, extra, dataset, jsonl, rrd = run_studio(args, out_dir)
        name = "studio"
    else:
        code, extra, dataset, jsonl, rrd, name = _run_shelf(args, out_dir)
    wall = time.perf_counter() - t0
    if code != 0:
        print(f"appliance: demo run failed (exit code {code}); see the messages above", file=sys.stderr)
        return code if code > 0 else 1
    frames = _read_output(jsonl)
    figures = {"scene": name, "dataset": str(dataset), "jsonl": str(jsonl), "rrd": str(rrd) if rrd else None}
    figures.update(summarize(frames, extra.get("seconds_pipeline", wall)))
    figures.update(extra)
    gt_path = dataset / "gt.txt"
    if gt_path.exists():
        figures["pcp"], figures["head_rule"] = _pcp(frames, dataset)
    conf = Path(args.config).name if args.config else ("studio_onnx.toml" if args.detector == "onnx" else "studio.toml")
    how = f"appliance up --until-done (configs/{conf})" if name == "studio" else "the replay pipeline"
    print_figures(figures, args.json, title=f"demo: {name} through {how}")
    return 0


def _run_shelf(args, out_dir: Path):
    from appliance.commands.replay import base_config
    from appliance.service.pipeline import run_replay

    dataset = Path(args.dataset) if args.dataset else SHELF
    if not (dataset / "calibration.json").exists():
        raise ApplianceError(f"{dataset}: Shelf dataset not found (expected ../shared/datasets/shelf beside the repo)")
    name = "shelf" if not args.dataset else dataset.name
    jsonl = out_dir / f"{name}.jsonl"
    rrd = None if args.no_rrd else out_dir / f"{name}.rrd"
    res = run_replay(dataset, jsonl, rrd, args.max_frames, base_config(args.config), timeout_s=args.timeout)
    extra = {"pipeline_fps": res.stats.get("fps", 0.0),
             "latency_ms_mean": res.stats.get("latency_ms_mean", 0.0)}
    return res.exit_code, extra, dataset, jsonl, rrd, name


def summarize(frames: list[dict], wall_s: float) -> dict:
    """Figures of replay output (read_replay_jsonl-like: per frame {id: joints})."""
    counts = [len(f) for f in frames]
    ids = sorted({pid for f in frames for pid in f})
    n = len(frames)
    return {
        "frames": n,
        "people_per_frame": {
            "mean": float(sum(counts) / n) if n else 0.0,
            "min": min(counts) if counts else 0,
            "max": max(counts) if counts else 0,
        },
        "track_ids": ids,
        "num_tracks": len(ids),
        "wall_s": wall_s,
        "fps_including_startup": n / wall_s if wall_s > 0 else 0.0,
    }


def _read_output(path: Path) -> list[dict]:
    from appliance.evaluation.shelf_pcp import read_replay_jsonl

    return read_replay_jsonl(path)


def _pcp(frames: list[dict], dataset: Path):
    """(PCP dict or a reason string, head rule name) against ``dataset/gt.txt``."""
    try:
        from appliance.datasets.groundtruth import read_skeleton_file
        from appliance.evaluation.head_rules import choose_head_rule
        from appliance.evaluation.shelf_pcp import evaluate_pcp, scored_actors
    except ImportError as exc:
        return f"unavailable ({exc})", None
    rule = choose_head_rule(dataset)
    try:
        _, gt = read_skeleton_file(dataset / "gt.txt")
        gt = gt[: len(frames)]
        actors = scored_actors(gt, "all" if rule == "studio" else "shelf")
        return evaluate_pcp(frames, gt, head_rule=rule, actors=actors)["pcp"], rule
    except Exception as exc:  # noqa: BLE001 - the summary must still print
        return f"failed ({exc})", rule
