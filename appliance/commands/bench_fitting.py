"""``appliance bench fitting``: milliseconds per person-frame of the two-stage fitting.

Inputs come straight from a simulated studio's ground truth (appliance.sim.fitting_inputs:
skeletons with 1 cm noise, hand keypoints and face landmarks of every view that sees them with
1 px noise, noisy hand pose regression), so the benchmark times the fitter alone, both stages,
all people of a frame batched, as the fitting service runs it. The studio dataset is made
under ``--out`` once (detections only, ~30 s). Steady state: a track's first ``shape_frames``
frames (shape estimation) are reported apart. ``--json``: ``{"ms_per_person_frame_median",
"ms_per_person_frame_p95", "ms_per_person_frame_mean", "cpu_ms_per_person_frame_median" (this
process's CPU time: what the wall figures would be on an idle machine, single-threaded),
"first_frames_ms_mean", "person_frames",
"iterations_mean": [stage 1, stage 2], "blas_threads"}``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("fitting", help="ms per person-frame of the two-stage fitting", description=__doc__)
    p.add_argument("--frames", type=int, default=150, help="frames to fit (default 150)")
    p.add_argument("--scene", default="studio", help="simulated scene (default studio)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/bench_fitting", help="where the scene is made (default out/bench_fitting)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.commands._common import print_figures
    from appliance.commands.eval_sim import sim_dataset
    from appliance.fitting import FittingConfig, TotalFitter
    from appliance.fitting.threads import single_threaded_blas
    from appliance.sim.export import load_sim_dataset
    from appliance.sim.fitting_inputs import observations_from_groundtruth

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    root, _ = sim_dataset(out, args.scene, args.frames, args.seed, None)
    ds = load_sim_dataset(root)
    cfg = FittingConfig()
    fitter = TotalFitter(ds.cameras, cfg)
    fitter.shapes.warm_up()
    rng = np.random.default_rng(args.seed)
    steady, first, iters, cpu = [], [], [], []
    seen: dict[int, int] = {}
    with single_threaded_blas():
        for t in range(ds.num_frames):
            people = observations_from_groundtruth(ds, t, rng, body_noise_m=0.01, pixel_noise_px=1.0, pose_noise_rad=0.05)
            if not people:
                continue
            t0, c0 = time.perf_counter(), time.process_time()
            res = fitter.fit(t, people)
            ms = 1000.0 * (time.perf_counter() - t0) / len(people)
            cpu_ms = 1000.0 * (time.process_time() - c0) / len(people)
            young = any(seen.get(p.track_id, 0) < cfg.shape_frames for p in people)
            for p in people:
                seen[p.track_id] = seen.get(p.track_id, 0) + 1
            (first if young else steady).append(ms)
            if not young:
                cpu.append(cpu_ms)
            iters.extend(r.energy["iterations"] for r in res)
    figures = {
        "ms_per_person_frame_median": float(np.median(steady)) if steady else None,
        "ms_per_person_frame_p95": float(np.percentile(steady, 95)) if steady else None,
        "ms_per_person_frame_mean": float(np.mean(steady)) if steady else None,
        "cpu_ms_per_person_frame_median": float(np.median(cpu)) if cpu else None,
        "first_frames_ms_mean": float(np.mean(first)) if first else None,
        "person_frames": int(sum(seen.values())),
        "iterations_mean": np.mean(iters, axis=0).round(2).tolist() if iters else None,
        "blas_threads": 1,
    }
    print_figures(figures, args.json, title=f"bench fitting: {args.scene}, {ds.num_frames} frames")
    return 0
