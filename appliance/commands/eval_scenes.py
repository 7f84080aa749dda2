"""``appliance eval scenes``: tracking and PCP of the association on simulated scenes, several
seeds, with and without feedback from the fitted models.

    appliance eval scenes --scenes duo_close,crowd,exits --seeds 0,1,2 --frames 300
                          [--feedback off,on] [--out out/eval_scenes] [--json]

Each (scene, seed) dataset is made as ``appliance sim --scene S --seed K --frames F`` would
(reused when the same one is under ``--out``), then the in-process Associator runs over it
(``appliance eval shelf --data DIR [--feedback on]``: with feedback each frame is associated
with the soft masks of the previous frame's body-only fitted models). Per run it prints the
PCP average (all people, studio head rule), MPJPE (mm), identity switches, missed and false
person-frames, and for scenes where people leave and come back (``exits``) the frames missed
at each re-entry after two views see the person and how many came back under a new id.
``--json``: ``{"runs": [{"scene", "seed", "feedback", "pcp_average", "mpjpe_mm",
"identity_switches", "missed_person_frames", "false_person_frames", "reentry": {...} | null}]}``.
"""

from __future__ import annotations

from pathlib import Path

from appliance.errors import ApplianceError


def register(sub, groups) -> None:
    p = groups["eval"].add_parser("scenes", help="identity switches, PCP and re-entries of the association on "
                                                 "simulated scenes at several seeds, with and without feedback",
                                  description=__doc__)
    p.add_argument("--scenes", default="duo_close,crowd,exits", help="comma-separated scenes (default "
                                                                       "duo_close,crowd,exits)")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    p.add_argument("--frames", type=int, default=300, help="frames per scene (default 300)")
    p.add_argument("--feedback", default="off,on", help="off, on or off,on (default off,on)")
    p.add_argument("--config", default=None, help="TOML file with an [association] table")
    p.add_argument("--out", default="out/eval_scenes", help="folder for the datasets (default out/eval_scenes)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def _list(text: str, what: str, cast=str) -> list:
    try:
        items = [cast(x.strip()) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ApplianceError(f"--{what} {text!r}: expected a comma-separated list") from None
    if not items:
        raise ApplianceError(f"--{what}: empty")
    return items


def evaluate(data: Path, feedback: bool, config=None) -> dict:
    """One run of the Associator over a sim dataset: PCP, tracking and re-entry figures."""
    from appliance.commands.eval_shelf import _tracking_figures, run_associator
    from appliance.datasets.groundtruth import read_skeleton_file
    from appliance.evaluation.head_rules import choose_head_rule
    from appliance.evaluation.shelf_pcp import evaluate_pcp, scored_actors

    preds, _ = run_associator(str(data), config, feedback=feedback)
    _, gt = read_skeleton_file(data / "gt.txt")
    head_rule = choose_head_rule(str(data), "auto")
    pcp = evaluate_pcp(preds, gt, head_rule=head_rule, actors=scored_actors(gt, "all"))
    tr = _tracking_figures(str(data), preds) or {}
    return {"pcp_average": pcp["pcp"]["average"], "mpjpe_mm": tr.get("mpjpe_mm"),
            "identity_switches": tr.get("identity_switches"), "missed_person_frames": tr.get("missed_person_frames"),
            "false_person_frames": tr.get("false_person_frames"), "true_person_frames": tr.get("true_person_frames"),
            "reentry": tr.get("reentry"), "feedback_counts": run_associator.feedback_counts}


def run(args) -> int:
    from appliance.commands._common import strict_json
    from appliance.commands.eval_shelf import load_association_config
    from appliance.commands.eval_sim import sim_dataset
    from appliance.sim.scenes import SCENES

    scenes = _list(args.scenes, "scenes")
    unknown = [s for s in scenes if s not in SCENES]
    if unknown:
        raise ApplianceError(f"--scenes: unknown {', '.join(unknown)} (known: {', '.join(SCENES)})")
    seeds = _list(args.seeds, "seeds", int)
    modes = _list(args.feedback, "feedback")
    if any(m not in ("off", "on") for m in modes):
        raise ApplianceError(f"--feedback {args.feedback!r}: expected off, on or off,on")
    config = load_association_config(args.config)
    runs = []
    if not args.json:
        print(f"{'scene':10s} {'seed':>4s} {'feedback':>8s} {'PCP':>7s} {'MPJPE mm':>8s} {'IDSW':>4s} "
              f"{'missed':>6s} {'false':>5s}  re-entries: frames missed after two views see them")
    for scene in scenes:
        for seed in seeds:
            data, _ = sim_dataset(Path(args.out), scene, args.frames, seed, None)
            for mode in modes:
                r = {"scene": scene, "seed": seed, "feedback": mode, **evaluate(data, mode == "on", config)}
                runs.append(r)
                if not args.json:
                    re = r["reentry"]
                    extra = (f"  {[x['missed'] for x in re['reentries']]}, {re['new_ids']} under a new id"
                             if re else "")
                    print(f"{scene:10s} {seed:4d} {mode:>8s} {r['pcp_average']:7.2f} {r['mpjpe_mm']:8.2f} "
                          f"{r['identity_switches']:4d} {r['missed_person_frames']:6d} "
                          f"{r['false_person_frames']:5d}{extra}", flush=True)
    if args.json:
        print(strict_json({"frames": args.frames, "runs": runs}))
    return 0
