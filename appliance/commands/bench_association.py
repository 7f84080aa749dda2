"""``appliance bench association``: milliseconds per frame of the 4D association stage.

Times ``Associator.step`` (graph, bundle solving, triangulation, tracking) with the
detections already in memory, in this process; compiled kernels are warmed up on the
first frames before timing. The machine's other load inflates the median: ``ms_per_frame_min``
shows the unloaded cost.
"""

from __future__ import annotations

import time

import numpy as np


def register(sub, groups) -> None:
    p = groups["bench"].add_parser(
        "association",
        help="ms per frame of Associator.step over a dataset (median, p95)",
        description=__doc__,
    )
    p.add_argument("--dataset", required=True, help="dataset folder (calibration.json + detection/*.txt)")
    p.add_argument("--repeat", type=int, default=3, help="passes over the dataset (default 3)")
    p.add_argument("--max-frames", type=int, default=0, help="use at most N frames (0: all)")
    p.add_argument("--config", default=None, help="TOML file with an [association] table")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.association import Associator
    from appliance.commands._common import print_figures
    from appliance.commands.eval_shelf import load_association_config
    from appliance.datasets.fourda import load_dataset

    ds = load_dataset(args.dataset, max_frames=args.max_frames or None)
    assoc = Associator(ds.cameras, load_association_config(args.config))
    for frame in ds.frames[: min(20, len(ds.frames))]:  # JIT warm-up (cached on disk after the first run)
        assoc.step(frame)
    ms, people = [], []
    for _ in range(max(1, args.repeat)):
        assoc.reset()
        for frame in ds.frames:
            t0 = time.perf_counter()
            out = assoc.step(frame)
            ms.append(1e3 * (time.perf_counter() - t0))
            people.append(len(out))
    ms_arr = np.asarray(ms)
    figures = {
        "ms_per_frame_median": float(np.median(ms_arr)),
        "ms_per_frame_p95": float(np.percentile(ms_arr, 95)),
        "ms_per_frame_min": float(ms_arr.min()),
        "frames": int(len(ds.frames)),
        "repeat": int(max(1, args.repeat)),
        "cameras": len(ds.cameras),
        "people_per_frame": float(np.mean(people)) if people else 0.0,
    }
    print_figures(figures, args.json, title=f"Associator.step over {args.dataset}")
    return 0
