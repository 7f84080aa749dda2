"""``appliance bench sim``: wall time of ``appliance sim`` (a fresh process each run, start-up included).

Issue targets (2-core machine): 300 frames of ``studio`` with detections but no images <= 30 s;
with images at 1024x1024 <= 3 min. ``--json``: ``{"seconds_median", "seconds_runs", ...}``.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time

from appliance.commands._common import print_figures
from appliance.errors import ApplianceError


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("sim", help="wall time of appliance sim, start-up included")
    p.add_argument("--scene", default="studio", help="scene (default studio)")
    p.add_argument("--frames", type=int, default=300, help="frames (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--images", action="store_true", help="also render the 1024x1024 images")
    p.add_argument("--repeat", type=int, default=3, help="runs; the median is reported (default 3)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON line")
    p.set_defaults(func=run)


def run(args) -> int:
    runs = []
    for _ in range(max(1, args.repeat)):
        with tempfile.TemporaryDirectory(prefix="appliance-bench-sim-") as tmp:
            cmd = [sys.executable, "-m", "appliance.cli", "sim", "--scene", args.scene, "--frames", str(args.frames),
                   "--seed", str(args.seed), "--out", tmp, "--json"] + (["--images"] if args.images else [])
            t0 = time.perf_counter()
            res = subprocess.run(cmd, capture_output=True, text=True)
            runs.append(time.perf_counter() - t0)
            if res.returncode != 0:
                raise ApplianceError(f"appliance sim failed (exit {res.returncode}): {res.stderr.strip()[-500:]}")
    figures = {"scene": args.scene, "frames": args.frames, "images": bool(args.images),
               "seconds_median": round(statistics.median(runs), 2), "seconds_runs": [round(r, 2) for r in runs]}
    print_figures(figures, args.json, title="appliance bench sim")
    return 0
