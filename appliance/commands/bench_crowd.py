"""``appliance bench crowd``: cost and accuracy of the 4D association against crowd size.

For every (people, cameras) of the sweep it simulates a scene in memory (``crowd`` for 5 or
more people, in a room that grows beyond six people, see :func:`appliance.sim.scenes.
room_half_extent`; ``studio`` for 2; seed 0; body detections only, the same simulator as
``appliance sim``), runs :class:`~appliance.association.Associator` over it and prints per
run: ms per frame (median, p95, max of the wall clock; median of this thread's CPU time,
which the machine's other load inflates less), bundles proposed per frame, PCP (all
people), and MPJPE, false person-frames and identity switches
(:mod:`appliance.evaluation.tracking_metrics`).

The default sweep is short (6 and 12 people, 8 cameras, 40 frames: 1-2 minutes, mostly the
simulation); the README's cost curve is ``--people 2,6,8,10,12,14,16 --cameras 4,8,12 --frames 100``.
Timing starts after ``--warmup`` frames of each run (those are associated and scored too).
"""

from __future__ import annotations

import time

import numpy as np

from appliance.errors import ApplianceError


def register(sub, groups) -> None:
    p = groups["bench"].add_parser(
        "crowd",
        help="ms per frame, PCP, MPJPE, false person-frames and identity switches of the association vs people and cameras",
        description=__doc__,
    )
    p.add_argument("--people", default="6,12", help="comma-separated people counts: 2 or >= 5 (default 6,12)")
    p.add_argument("--cameras", default="8", help="comma-separated camera counts (default 8)")
    p.add_argument("--frames", type=int, default=40, help="frames per run (default 40)")
    p.add_argument("--warmup", type=int, default=3, help="first frames of a run left out of the timing (default 3)")
    p.add_argument("--seed", type=int, default=0, help="scene, rig and detection seed (default 0)")
    p.add_argument("--config", default=None, help="TOML file with an [association] table")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def _int_list(text: str, what: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise ApplianceError(f"--{what} {text!r}: expected comma-separated integers") from exc
    if not values:
        raise ApplianceError(f"--{what} {text!r}: empty")
    return values


def simulate_body_frames(scene: str, people: int, cameras: int, frames: int, seed: int = 0):
    """(cameras, per-frame body detections, GT BODY25 (T, P, 25, 3), GT present (T, P), GT
    Shelf-15 frames) of a scene simulated in memory, as ``appliance sim`` would make it."""
    from appliance.sim.config import SimConfig
    from appliance.sim.detections import STREAM_BODY, FrameSimulator, simulate_body_view, view_rng
    from appliance.sim.rig import make_rig
    from appliance.sim.scenes import build_scene, rig_radius, scene_gt_shelf15

    seq = build_scene(scene, frames, seed, num_people=people)
    rig = make_rig(num_cameras=cameras, seed=seed, radius=rig_radius(scene, people))
    cfg = SimConfig()
    sim = FrameSimulator(rig, cfg, seed=seed)
    dets, gt15 = [], []
    for t in range(frames):
        present = np.asarray(seq.present[t], dtype=bool)
        idx = np.flatnonzero(present)
        vis = sim.visibility(seq, t, present)
        j25 = np.asarray(seq.joints_body25[t], dtype=np.float64)[idx]
        dets.append([simulate_body_view(j25, cam, vis.body[v], cfg.body, view_rng(seed, t, v, STREAM_BODY))
                     for v, cam in enumerate(rig)])
        gt15.append(scene_gt_shelf15(seq, t))
    return rig, dets, np.asarray(seq.joints_body25), np.asarray(seq.present, bool), gt15


def bench_run(scene: str, people: int, cameras: int, frames: int, warmup: int, seed: int, config=None) -> dict:
    """One run of the sweep (see the module docstring); returns its figures."""
    from appliance.association import Associator
    from appliance.evaluation.shelf_pcp import evaluate_pcp, scored_actors
    from appliance.evaluation.tracking_metrics import tracking_metrics

    t0 = time.perf_counter()
    rig, dets, gt_j, gt_present, gt15 = simulate_body_frames(scene, people, cameras, frames, seed)
    t_sim = time.perf_counter() - t0
    assoc = Associator(rig, config)
    preds, wall, cpu, bundles, capped = [], [], [], [], 0
    for t, frame in enumerate(dets):
        w0, c0 = time.perf_counter(), time.thread_time()
        out = assoc.step(frame)
        w1, c1 = time.perf_counter(), time.thread_time()
        if t >= warmup:
            wall.append(1e3 * (w1 - w0))
            cpu.append(1e3 * (c1 - c0))
            bundles.append(assoc.stats.get("bundles", 0))
        capped += assoc.stats.get("capped", 0)
        preds.append({p.id: p.joints for p in out})
    wall_a = np.asarray(wall) if wall else np.zeros(1)
    track = tracking_metrics(preds, gt_j, gt_present)
    pcp = evaluate_pcp(preds, gt15, head_rule="studio", actors=scored_actors(gt15, "all"))
    return {
        "scene": scene, "people": people, "cameras": cameras, "frames": frames,
        "ms_per_frame_median": float(np.median(wall_a)), "ms_per_frame_p95": float(np.percentile(wall_a, 95)),
        "ms_per_frame_max": float(wall_a.max()), "cpu_ms_per_frame_median": float(np.median(cpu)) if cpu else 0.0,
        "bundles_per_frame_median": float(np.median(bundles)) if bundles else 0.0, "capped_enumerations": int(capped),
        "pcp": float(pcp["pcp"]["average"]), "mpjpe_mm": float(track["mpjpe_mm"]),
        "false_person_frames": track["false_person_frames"],
        "false_person_frames_pct": float(track["false_person_frames_pct"]),
        "true_person_frames": track["true_person_frames"], "missed_person_frames": track["missed_person_frames"],
        "identity_switches": track["identity_switches"], "seconds_sim": round(t_sim, 2),
    }


def run(args) -> int:
    from appliance.commands._common import print_figures
    from appliance.commands.eval_shelf import load_association_config

    people = _int_list(args.people, "people")
    cameras = _int_list(args.cameras, "cameras")
    bad = [p for p in people if p != 2 and p < 5]
    if bad:
        raise ApplianceError(f"--people: {bad} not simulated (2 = the studio scene, 5 or more = the crowd)")
    if min(cameras) < 2:
        raise ApplianceError("--cameras: need at least 2 cameras")
    if args.frames < 2 or args.warmup >= args.frames:
        raise ApplianceError(f"--frames {args.frames} / --warmup {args.warmup}: need frames > warmup and >= 2")
    config = load_association_config(args.config)
    runs = []
    for v in cameras:
        for p in people:
            scene = "studio" if p == 2 else "crowd"
            r = bench_run(scene, p, v, args.frames, args.warmup, args.seed, config)
            runs.append(r)
            if not args.json:
                print(f"{p:3d} people {v:3d} cameras: {r['ms_per_frame_median']:7.2f} ms median "
                      f"(p95 {r['ms_per_frame_p95']:.2f}, max {r['ms_per_frame_max']:.2f}; CPU "
                      f"{r['cpu_ms_per_frame_median']:.2f})  PCP {r['pcp']:.2f}  MPJPE {r['mpjpe_mm']:.1f} mm  "
                      f"false {r['false_person_frames']}/{r['true_person_frames']}  "
                      f"id switches {r['identity_switches']}", flush=True)
    if args.json:
        print_figures({"runs": runs}, True)
    return 0
