"""``appliance replay``: run the multi-process pipeline offline over a 4D Association dataset
(``--dataset``), or republish a stream recording on the bus as if live (``--recording``,
appliance/commands/replay_recording.py)."""

from __future__ import annotations

import sys

from appliance.errors import ApplianceError
from appliance.service.config import load_config


def default_config():
    """configs/replay.toml of the repository, if present."""
    from pathlib import Path

    p = Path(__file__).resolve().parents[2] / "configs" / "replay.toml"
    return p if p.exists() else None


def base_config(path=None) -> dict | None:
    """The replay base config: ``path``, else configs/replay.toml, else None (built-in defaults)."""
    path = path or default_config()
    return load_config(path) if path else None


def register(sub, groups) -> None:
    p = sub.add_parser(
        "replay",
        help="replay a 4D Association dataset through the pipeline (--dataset), or a recording on the bus (--recording)",
        description=(
            "--dataset DIR --out FILE: runs router -> replay_source -> association -> recorder [+ rerun_logger] "
            "as processes (--feedback on: + fitting, body only, and feedback_renderer), "
            'losslessly, and writes one JSON line per frame: first {"joint_names": [...]}, then '
            '{"frame": k, "people": [{"id": int, "joints": [[x, y, z, conf] or null] * 25}]} '
            "(metres, dataset world frame). "
            "--recording FILE: publishes a stream recording (services/stream_recorder.py) on the bus at its "
            "recorded timing, as if live (docs/clients.md)."
        ),
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", help="dataset folder (calibration.json + detection/*.txt)")
    src.add_argument("--recording", nargs="+", metavar="FILE",
                     help="a stream recording (.msgpack; or a writer's segments) to republish as if live")
    p.add_argument("--out", default=None, help="--dataset: output JSON lines file (required)")
    p.add_argument("--rrd", default=None, help="--dataset: also write a rerun recording here")
    p.add_argument("--max-frames", type=int, default=0, help="--dataset: replay at most N frames (0: all)")
    p.add_argument(
        "--config",
        default=None,
        help="--dataset: TOML with [association] / [services.association] settings (default: configs/replay.toml)",
    )
    p.add_argument("--feedback", choices=("on", "off"), default="off",
                   help="--dataset, on: the pipeline also runs the fitting service (body only) and the feedback "
                        "renderer, and the association uses the rendered masks of the previous frame (waiting for "
                        "them: the same output every run); default off")
    p.add_argument("--timeout", type=float, default=600.0, help="--dataset: give up after this many seconds")
    p.add_argument("--verbose", action="store_true", help="--dataset: show the services' INFO messages")
    from appliance.commands.replay_recording import add_arguments

    add_arguments(p)
    p.set_defaults(func=run)

    b = groups["bench"].add_parser(
        "replay",
        help="wall time of `appliance replay` (start-up included) over a dataset, median of N runs",
    )
    b.add_argument("--dataset", required=True, help="dataset folder (e.g. ../shared/datasets/shelf)")
    b.add_argument("--rrd", action="store_true", help="include the rerun logger (.rrd in a temp folder)")
    b.add_argument("--repeat", type=int, default=3, help="runs (default 3)")
    b.add_argument("--max-frames", type=int, default=0)
    b.add_argument("--config", default=None, help="base config (default configs/replay.toml)")
    b.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    b.set_defaults(func=bench)


def bench(args) -> int:
    import statistics
    import tempfile
    from pathlib import Path

    from appliance.commands._common import print_figures
    from appliance.service.pipeline import run_replay

    walls, fps, frames = [], [], 0
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        for i in range(max(1, args.repeat)):
            out = Path(tmp) / f"run{i}.jsonl"
            rrd = Path(tmp) / f"run{i}.rrd" if args.rrd else None
            res = run_replay(args.dataset, out, rrd, args.max_frames, base_config(args.config))
            if res.exit_code != 0:
                raise ApplianceError(f"replay run {i} failed with exit code {res.exit_code}")
            walls.append(res.wall_s)
            fps.append(res.stats.get("fps", 0.0))
            frames = res.frames_written
    med = statistics.median(walls)
    figures = {
        "dataset": str(args.dataset),
        "frames": frames,
        "rrd": bool(args.rrd),
        "runs": len(walls),
        "wall_s_median": med,
        "wall_s_all": [round(w, 3) for w in walls],
        "fps_including_startup": frames / med if med > 0 else 0.0,
        "pipeline_fps_median": statistics.median(fps),
    }
    print_figures(figures, args.json, title="bench replay (multi-process pipeline, start-up included)")
    return 0


def run(args) -> int:
    if args.recording is not None:
        from appliance.commands.replay_recording import run as run_recording

        return run_recording(args)
    if args.out is None:
        raise ApplianceError("replay --dataset needs --out FILE (the JSON lines written)")
    from appliance.service.pipeline import run_replay

    base = base_config(args.config)
    level = "INFO" if args.verbose else "WARNING"
    res = run_replay(args.dataset, args.out, args.rrd, args.max_frames, base, args.timeout, log_level=level,
                     feedback=args.feedback == "on")
    if res.exit_code != 0:
        print(f"appliance: replay failed (exit code {res.exit_code}); see the messages above", file=sys.stderr)
        return res.exit_code if res.exit_code > 0 else 1
    extra = f" and {res.rrd}" if res.rrd else ""
    st = res.stats
    fb = (st.get("association") or {}).get("feedback")
    if fb:
        extra += (f"; feedback masks used in {fb['used']} frames (late {fb['late']}, missing {fb['missing']}, "
                  f"capsule fallback {fb['fallback']})")
    print(
        f"replay: {res.frames_written} frames -> {res.out}{extra} in {res.wall_s:.2f} s wall "
        f"(start-up included; pipeline {st.get('fps', 0.0):.1f} fps first to last frame)"
    )
    return 0
