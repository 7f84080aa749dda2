"""``appliance demo``: what ``make demo`` runs.

Replays a scene's detections through the multi-process pipeline (router -> replay source ->
association -> recorder + rerun logger), writes ``<out>/<scene>.jsonl`` and
``<out>/<scene>.rrd``, and prints a summary: frames, people per frame, track ids, fps and,
when the dataset has ``gt.txt``, the Shelf PCP (appliance.evaluation.shelf_pcp).

Scenes live in :data:`SCENES`: name -> function(out_dir) returning a 4D Association layout
dataset folder (an existing one, or one it generates under ``out_dir``). To add one (e.g. the
synthetic studio), add an entry and, to make it the default, change :data:`DEFAULT_SCENE`.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable

from appliance.commands._common import print_figures
from appliance.errors import ApplianceError

REPO = Path(__file__).resolve().parents[2]
SHELF = REPO.parent / "shared" / "datasets" / "shelf"


def _shelf(out_dir: Path) -> Path:
    if not (SHELF / "calibration.json").exists():
        raise ApplianceError(f"{SHELF}: Shelf dataset not found (expected ../shared/datasets/shelf beside the repo)")
    return SHELF


#: scene name -> function(out_dir) -> dataset folder (4D Association layout)
def _studio(out_dir: Path) -> Path:
    """The synthetic studio (``appliance sim --scene studio --frames 300 --seed 0``), made once."""
    root = out_dir / "studio_dataset"
    if not (root / "scene.json").exists():
        from appliance.commands.sim import generate

        generate("studio", str(root))
    return root


SCENES: dict[str, Callable[[Path], Path]] = {"shelf": _shelf, "studio": _studio}
DEFAULT_SCENE = "shelf"


def register(sub, groups) -> None:
    p = sub.add_parser("demo", help="replay the default scene through the pipeline and summarise (make demo)")
    p.add_argument("--out", default="out", help="output folder (default out/)")
    p.add_argument("--scene", default=DEFAULT_SCENE, choices=sorted(SCENES), help=f"scene (default {DEFAULT_SCENE})")
    p.add_argument("--dataset", default=None, help="use this 4DA dataset folder instead of the scene's")
    p.add_argument("--max-frames", type=int, default=0, help="replay at most N frames (0: all)")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")
    p.add_argument("--config", default=None, help="base config (default configs/replay.toml)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    p.set_defaults(func=run)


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
    import json

    import numpy as np

    frames = []
    with path.open() as f:
        next(f)
        for line in f:
            rec = json.loads(line)
            people = {}
            for p in rec["people"]:
                people[int(p["id"])] = np.array([j if j is not None else [np.nan] * 3 + [0.0] for j in p["joints"]])
            frames.append(people)
    return frames


def run(args) -> int:
    from appliance.commands.replay import base_config
    from appliance.service.pipeline import run_replay

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset = Path(args.dataset) if args.dataset else SCENES[args.scene](out_dir)
    name = args.scene if not args.dataset else dataset.name
    jsonl = out_dir / f"{name}.jsonl"
    rrd = None if args.no_rrd else out_dir / f"{name}.rrd"
    res = run_replay(dataset, jsonl, rrd, args.max_frames, base_config(args.config))
    if res.exit_code != 0:
        print(f"appliance: demo replay failed (exit code {res.exit_code}); see the messages above", file=sys.stderr)
        return res.exit_code if res.exit_code > 0 else 1
    frames = _read_output(jsonl)
    figures = {"scene": name, "dataset": str(dataset), "jsonl": str(jsonl), "rrd": str(rrd) if rrd else None}
    figures.update(summarize(frames, res.wall_s))
    figures["pipeline_fps"] = res.stats.get("fps", 0.0)
    gt_path = dataset / "gt.txt"
    if gt_path.exists():
        figures["pcp"] = _pcp(frames, gt_path)
    print_figures(figures, args.json, title=f"demo: {name} replayed through the pipeline")
    return 0


def _pcp(frames: list[dict], gt_path: Path):
    try:
        from appliance.datasets.groundtruth import read_skeleton_file
        from appliance.evaluation.shelf_pcp import evaluate_pcp
    except ImportError as exc:
        return f"unavailable ({exc})"
    try:
        _, gt = read_skeleton_file(gt_path)
        return evaluate_pcp(frames, gt[: len(frames)])["pcp"]
    except Exception as exc:  # noqa: BLE001 - the summary must still print
        return f"failed ({exc})"
