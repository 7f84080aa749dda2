"""``appliance replay``: run the multi-process pipeline offline over a 4D Association dataset."""

from __future__ import annotations

import sys

from appliance.errors import ApplianceError
from appliance.service.config import load_config


def register(sub, groups) -> None:
    p = sub.add_parser(
        "replay",
        help="replay a 4D Association dataset through the service pipeline (lossless) to JSON lines",
        description=(
            "Runs router -> replay_source -> association -> recorder [+ rerun_logger] as processes, "
            'losslessly, and writes one JSON line per frame: first {"joint_names": [...]}, then '
            '{"frame": k, "people": [{"id": int, "joints": [[x, y, z, conf] or null] * 25}]} '
            "(metres, dataset world frame)."
        ),
    )
    p.add_argument("--dataset", required=True, help="dataset folder (calibration.json + detection/*.txt)")
    p.add_argument("--out", required=True, help="output JSON lines file")
    p.add_argument("--rrd", default=None, help="also write a rerun recording here")
    p.add_argument("--max-frames", type=int, default=0, help="replay at most N frames (0: all)")
    p.add_argument("--config", default=None, help="optional TOML with [association] / [services.association]")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.service.pipeline import run_replay

    base = load_config(args.config) if args.config else None
    res = run_replay(args.dataset, args.out, args.rrd, args.max_frames, base, args.timeout)
    if res.exit_code != 0:
        print(f"appliance: replay failed (exit code {res.exit_code}); see the messages above", file=sys.stderr)
        return res.exit_code if res.exit_code > 0 else 1
    extra = f" and {res.rrd}" if res.rrd else ""
    print(f"replay: {res.frames_written} frames -> {res.out}{extra} in {res.wall_s:.2f} s wall")
    return 0
