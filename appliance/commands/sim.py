"""``appliance sim``: simulate a studio scene and write a dataset (see appliance.sim.export).

    appliance sim --scene studio --cameras 6 --people 2 --frames 300 --seed 0 --out out/studio
                  [--images] [--rrd FILE] [--contact-sheet FILE.png [--contact-frame K]]
                  [--config configs/sim.toml] [--width 1024 --height 1024] [--pipeline FILE.jsonl] [--json]

The dataset is read by ``appliance replay`` and ``appliance eval shelf --data DIR``. Same
arguments, same files (byte for byte; the .rrd holds recording ids and is not).
"""

from __future__ import annotations

import sys
import time

from appliance.commands._common import print_figures
from appliance.errors import ApplianceError

#: Default number of cameras per scene (the studio: 6).
DEFAULT_CAMERAS = {"solo": 4, "duo_close": 6, "crowd": 8, "studio": 6, "exits": 6, "charuco": 6}
DEFAULT_SCENE = "studio"


def register(sub, groups) -> None:
    p = sub.add_parser("sim", help="simulate a scene and write a dataset (calibration, ground truth, detections, images)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default=DEFAULT_SCENE, help="scene name: solo, duo_close, crowd, exits (people leave the volume and come back), "
                        "studio (default studio), or charuco (a "
                        "calibration board in every camera, see appliance.sim.charuco)")
    p.add_argument("--cameras", type=int, default=None, help="number of cameras (default per scene: studio 6)")
    p.add_argument("--people", type=int, default=None, help="number of people (default per scene)")
    p.add_argument("--frames", type=int, default=300, help="frames to simulate (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene, the rig and the detection noise (default 0)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the scene's motion (default 30)")
    p.add_argument("--out", required=True, help="dataset folder to write")
    p.add_argument("--images", action="store_true", help="also render and write RGB frames (images/<cam>/<frame>.png)")
    p.add_argument("--width", type=int, default=1024, help="image width in pixels (default 1024)")
    p.add_argument("--height", type=int, default=1024, help="image height in pixels (default 1024)")
    p.add_argument("--config", default=None, help="simulator settings (TOML with a [sim] table, e.g. configs/sim.toml)")
    p.add_argument("--rrd", default=None, help="also write a rerun recording of the scene to FILE")
    p.add_argument("--contact-sheet", default=None, metavar="FILE.png",
                   help="also write one frame set (all views, ground-truth skeletons drawn) as a PNG")
    p.add_argument("--contact-frame", type=int, default=None, help="frame of the contact sheet (default: the middle)")
    p.add_argument("--pipeline", default=None, metavar="FILE.jsonl",
                   help="then run the simulated studio services losslessly over the dataset (sim grabbers -> "
                        "sim detector -> association -> recorder) and write the tracked skeletons to FILE.jsonl "
                        "(grey frames unless --images)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON line")
    p.set_defaults(func=run_sim)


def build(args):
    """(sequence, rig) for the arguments."""
    from appliance.sim.rig import make_rig
    from appliance.sim.scenes import SCENES, build_scene, rig_radius

    if args.scene not in SCENES:
        raise ApplianceError(f"--scene {args.scene!r}: unknown scene (known: {', '.join(sorted(SCENES))})")
    if args.frames < 1:
        raise ApplianceError(f"--frames {args.frames}: must be at least 1")
    cameras = args.cameras if args.cameras is not None else DEFAULT_CAMERAS.get(args.scene, 6)
    if cameras < 2:
        raise ApplianceError(f"--cameras {cameras}: need at least 2 cameras")
    if args.people is not None and args.people < 1:
        raise ApplianceError(f"--people {args.people}: must be at least 1")
    seq = build_scene(args.scene, args.frames, args.seed, num_people=args.people, fps=args.fps)
    # a crowd of more than six gets a larger room, the cameras move out with it
    rig = make_rig(num_cameras=cameras, width=args.width, height=args.height, seed=args.seed,
                   radius=rig_radius(args.scene, len(seq.person_ids)))
    return seq, rig


def run_sim(args) -> int:
    if args.scene == "charuco":
        return run_charuco(args)
    from appliance.sim.config import load_sim_config
    from appliance.sim.export import contact_sheet, export_sequence, write_rrd

    cfg = load_sim_config(args.config)
    t0 = time.perf_counter()
    seq, rig = build(args)
    t_scene = time.perf_counter() - t0

    def progress(done, total):
        if not args.json and sys.stderr.isatty():
            print(f"\rsim: frame {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    meta = {"scene": args.scene, "people": int(len(seq.person_ids)), "fps": float(args.fps),
            "width": int(args.width), "height": int(args.height)}
    summary = export_sequence(seq, rig, args.out, cfg, seed=args.seed, images=args.images, meta=meta,
                              progress=progress)
    figures = {"scene": args.scene, "out": str(args.out), "frames": summary.frames, "cameras": summary.cameras,
               "people": summary.people, "seconds_scene": round(t_scene, 3),
               "seconds_export": round(summary.seconds, 3), "seconds_images": round(summary.seconds_images, 3),
               "seconds_total": 0.0, "body_candidates": summary.body_candidates,
               "hand_boxes": summary.hand_boxes, "faces": summary.faces}
    if args.contact_sheet:
        frame = args.contact_frame if args.contact_frame is not None else summary.frames // 2
        figures["contact_sheet"] = str(contact_sheet(seq, rig, frame, args.contact_sheet))
    if args.rrd:
        figures["rrd"] = str(write_rrd(seq, rig, args.rrd, dataset_dir=args.out, fps=args.fps))
    if args.pipeline:
        t1 = time.perf_counter()
        code = run_sim_replay(str(args.out), args.pipeline, blank_images=not args.images)
        if code != 0:
            raise ApplianceError(f"the simulated studio pipeline failed (exit code {code}); see the messages above")
        with open(args.pipeline) as f:
            figures["pipeline_frames"] = max(0, sum(1 for _ in f) - 1)
        figures["pipeline"] = str(args.pipeline)
        figures["seconds_pipeline"] = round(time.perf_counter() - t1, 3)
    figures["seconds_total"] = round(time.perf_counter() - t0, 3)
    print_figures(figures, args.json, title=f"appliance sim: {args.scene} -> {args.out}")
    return 0


def run_charuco(args) -> int:
    """``appliance sim --scene charuco``: the board scene (true rig, board, poses, PNG images)."""
    from appliance.sim.charuco import CharucoSceneConfig, write_scene
    from appliance.sim.rig import make_rig

    if args.frames < 2:
        raise ApplianceError(f"--frames {args.frames}: need at least 2 (frame 0 is the floor board)")
    cameras = args.cameras if args.cameras is not None else DEFAULT_CAMERAS["charuco"]
    if cameras < 2:
        raise ApplianceError(f"--cameras {cameras}: need at least 2 cameras")
    rig = make_rig(num_cameras=cameras, width=args.width, height=args.height, seed=args.seed)

    def progress(done, total):
        if not args.json and sys.stderr.isatty():
            print(f"\rsim: frame {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    figures = write_scene(rig, None, CharucoSceneConfig(frames=args.frames, seed=args.seed), args.out, progress)
    print_figures(figures, args.json, title=f"appliance sim: charuco -> {args.out}")
    return 0


# -- the simulated studio as a service pipeline ------------------------------------------------

def sim_pipeline_config(dataset: str, out_jsonl: str, mode: str = "replay", fps: float = 30.0,
                        rig: str = "studio", endpoint: str | None = None, hand_rois: str = "skeletons",
                        blank_images: bool = False, max_frames: int = 0) -> dict:
    """Config of the simulated studio: router, one sim_grabber per camera, sim_detector,
    association, recorder (skeletons -> ``out_jsonl``). ``mode`` = "replay" (lossless, ends with
    the stream; run with Supervisor.run_replay) or "live" (``appliance up``)."""
    from pathlib import Path

    from appliance.bus.session import free_local_port
    from appliance.geometry import CameraGroup

    names = CameraGroup.load(Path(dataset) / "calibration.json").names
    grabbers = [f"grabber_{n}" for n in names]
    services: dict = {"router": {"module": "router"}}
    wait_for = ["sim_detector", "association", "recorder"]
    for n, g in zip(names, grabbers):
        services[g] = {"module": "sim_grabber", "dataset": str(dataset), "camera": n, "fps": float(fps),
                       "blank_images": bool(blank_images), "max_frames": int(max_frames)}
        if mode == "replay":
            services[g]["wait_for"] = wait_for
    services["sim_detector"] = {"dataset": str(dataset), "grabbers": grabbers, "hand_rois": hand_rois,
                                "queue_size": 4}
    services["association"] = {}
    services["recorder"] = {"out": str(out_jsonl)}
    if mode == "replay":
        services["recorder"].update({"eos_from": ["association"], "sink": True})
    return {
        "mode": mode,
        "bus": {"rig": rig, "endpoint": endpoint or f"tcp/127.0.0.1:{free_local_port()}", "shm": True},
        "supervisor": {"status": mode == "live"},
        "services": services,
    }


def run_sim_replay(dataset: str, out_jsonl: str, timeout_s: float = 600.0, **kwargs) -> int:
    """Run the simulated studio losslessly over a dataset; returns the supervisor's exit code."""
    import json as _json
    from pathlib import Path

    from appliance.service.supervisor import Supervisor

    out = Path(out_jsonl)
    out.parent.mkdir(parents=True, exist_ok=True)
    cfg = sim_pipeline_config(dataset, str(out), mode="replay", **kwargs)
    cfg_path = out.with_name(out.name + ".sim-config.json")
    cfg_path.write_text(_json.dumps(cfg, indent=2))
    try:
        return Supervisor(cfg, cfg_path, replay=True).run_replay(timeout_s)
    finally:
        cfg_path.unlink(missing_ok=True)


def generate(scene: str, out: str, frames: int = 300, seed: int = 0, images: bool = False,
             cameras: int | None = None, people: int | None = None) -> str:
    """Write a simulated dataset (what ``appliance sim`` does, without printing); returns ``out``.

    For other commands (e.g. ``appliance demo --scene studio``)."""
    import argparse

    from appliance.sim.config import SimConfig
    from appliance.sim.export import export_sequence

    args = argparse.Namespace(scene=scene, frames=frames, seed=seed, cameras=cameras, people=people,
                              fps=30.0, width=1024, height=1024)
    seq, rig = build(args)
    meta = {"scene": scene, "people": int(len(seq.person_ids)), "fps": 30.0, "width": 1024, "height": 1024}
    export_sequence(seq, rig, out, SimConfig(), seed=seed, images=images, meta=meta)
    return str(out)
