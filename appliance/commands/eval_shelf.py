"""``appliance eval shelf``: Shelf PCP (4D Association protocol, lenient and strict).

Evaluates a replay output (``--pred FILE.jsonl``, written by ``appliance replay``) or, without
``--pred``, runs the Associator in-process over the dataset. Any dataset in the Shelf
layout with a ``gt.txt`` works (e.g. the synthetic studio export).

The predicted head part is made by a head rule (appliance.evaluation.head_rules):
``--head-rule auto`` (default) uses the 4D Association rule for Shelf and any dataset without
an ``appliance sim`` ``scene.json``, and the studio rule for datasets made by ``appliance sim``.

``appliance eval fit-head-rule --data DIR [--data DIR ...]`` refits the studio rule's
constants on simulated datasets' ground truth (GT BODY25 -> GT heads; never predictions).
"""

from __future__ import annotations

import time
from pathlib import Path

from appliance.errors import ApplianceError, ConfigError


def register(sub, groups) -> None:
    p = groups["eval"].add_parser(
        "shelf",
        help="Shelf PCP (4DA protocol: lenient; plus strict) of the associator or of a replay output",
        description=__doc__,
    )
    p.add_argument("--data", required=True, help="dataset folder: calibration.json, detection/*.txt, gt.txt")
    p.add_argument("--pred", default=None, help="replay output (JSON lines); default: run the Associator here")
    p.add_argument("--config", default=None, help="TOML file with an [association] table")
    p.add_argument("--drop-camera", action="append", default=[], metavar="NAME",
                   help="ignore this camera (repeatable; in-process runs only)")
    p.add_argument("--max-frames", type=int, default=0, help="evaluate at most N frames (0: all)")
    p.add_argument("--head-rule", choices=("auto", "4da", "studio"), default="auto",
                   help="how the predicted head is made: 4da (Shelf), studio (appliance sim datasets), "
                        "auto (default: studio when scene.json says appliance sim made the dataset)")
    p.add_argument("--actors", choices=("auto", "shelf", "all"), default="auto",
                   help="who is scored: shelf (GT ids 0-2 = Actors 1-3, the Shelf protocol), all (every GT "
                        "id), auto (default: all for appliance sim datasets, else shelf)")
    p.add_argument("--fitted", action="store_true",
                   help="score the body-only fitted model's BODY25 joints (appliance.fitting, hand and face "
                        "terms off) instead of the skeletons; in-process runs only")
    p.add_argument("--feedback", choices=("on", "off"), default="off",
                   help="on: associate each frame with the soft masks of the previous frame's body-only fitted "
                        "models (appliance.feedback.loop, what the feedback renderer service does); default off")
    p.add_argument("--feedback-falloff-px", type=float, default=40.0,
                   help="with --feedback on: tau fall-off, full-resolution pixels (default 40, the renderer's)")
    p.add_argument("--reference", default=None, metavar="SKEL19_FILE",
                   help="score a SKEL19 skeleton file of the public C++ 4D Association (e.g. DATA/skel.txt) "
                        "instead of running the Associator")
    p.add_argument("--missed", action="store_true",
                   help="also list, per actor and part, the frames (0-based) where the part is wrong")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)

    f = groups["eval"].add_parser(
        "fit-head-rule",
        help="fit the studio head rule's constants on appliance sim ground truth (GT BODY25 -> GT heads)",
        description="Least-squares fit of appliance.evaluation.head_rules.STUDIO_HEAD_BOTTOM / "
        "STUDIO_HEAD_TOP on the ground-truth BODY25 (groundtruth.npz) and ground-truth heads (gt.txt) of "
        "datasets written by appliance sim. Prints the constants to paste into head_rules.py and the "
        "residuals (metres), on these and, for comparison, with the constants now in the code.",
    )
    f.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="an appliance sim dataset (repeatable)")
    f.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    f.set_defaults(func=run_fit_head_rule)


def run_fit_head_rule(args) -> int:
    """``appliance eval fit-head-rule``: refit and print the studio head rule's constants."""
    import numpy as np

    from appliance.commands._common import print_figures
    from appliance.evaluation import head_rules as H

    joints, heads = [], []
    for d in args.data:
        if not H.is_sim_dataset(d):
            raise ApplianceError(f"{d}: not a dataset written by appliance sim (no sim scene.json)")
        j, h = H.head_pairs(d)
        joints.append(j)
        heads.append(h)
    joints, heads = np.concatenate(joints), np.concatenate(heads)
    fit = H.fit_head_rule(joints, heads)
    now = np.array([np.stack(H.studio_head_joints(j)) for j in joints])
    err_now = np.linalg.norm(now - heads, axis=2)
    figures = {
        "datasets": list(args.data),
        "samples": fit["samples"],
        "STUDIO_HEAD_BOTTOM": list(fit["bottom"]),
        "STUDIO_HEAD_TOP": list(fit["top"]),
        "residual_m": fit["residual_m"],
        "code_constants_residual_m": {
            "bottom_mean": float(np.nanmean(err_now[:, 0])), "bottom_max": float(np.nanmax(err_now[:, 0])),
            "top_mean": float(np.nanmean(err_now[:, 1])), "top_max": float(np.nanmax(err_now[:, 1])),
        },
    }
    if not args.json:
        print(f"studio head rule fitted on {fit['samples']} GT (frame, person) pairs of {', '.join(args.data)}")
        print(f"STUDIO_HEAD_BOTTOM: tuple[float, ...] = {tuple(fit['bottom'])}")
        print(f"STUDIO_HEAD_TOP: tuple[float, ...] = {tuple(fit['top'])}")
    print_figures(figures, args.json)
    return 0


def load_association_config(path: str | None):
    """AssociationConfig from the [association] table of a TOML file (None: defaults)."""
    from appliance.association import AssociationConfig

    if not path:
        return AssociationConfig()
    import tomllib

    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from exc
    try:
        return AssociationConfig.from_dict(data.get("association", {}))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def run_associator(data: str, config=None, drop_cameras=(), max_frames: int = 0, feedback: bool = False,
                   falloff_px: float = 40.0):
    """Run the Associator over a dataset; returns (pred_frames, ms per frame list). With
    ``feedback``, each frame is associated with the masks of the previous frame's fitted
    models (:class:`appliance.feedback.loop.FeedbackLoop`), and the fitted models' bone
    lengths are given to the tracks (identity across absences); its counts are then in
    ``run_associator.feedback_counts``."""
    from appliance.association import Associator
    from appliance.datasets.fourda import load_dataset
    from appliance.geometry import CameraGroup

    ds = load_dataset(data, max_frames=max_frames or None)
    keep = [i for i, c in enumerate(ds.cameras) if c.name not in set(drop_cameras)]
    unknown = set(drop_cameras) - set(ds.cameras.names)
    if unknown:
        raise ApplianceError(f"--drop-camera: no camera named {', '.join(sorted(unknown))} (have {ds.cameras.names})")
    if len(keep) < 2:
        raise ApplianceError("at least two cameras must remain")
    cams = CameraGroup([ds.cameras[i] for i in keep])
    assoc = Associator(cams, config)
    loop = None
    if feedback:
        from appliance.feedback.loop import FeedbackLoop

        loop = FeedbackLoop(cams, falloff_px=falloff_px)
    preds, ms = [], []
    for t, frame in enumerate(ds.frames):
        views = [frame[i] for i in keep]
        t0 = time.perf_counter()
        visibility = loop.masks_for(t, assoc) if loop is not None else None
        people = assoc.step(views, visibility) if visibility is not None else assoc.step(views)
        ms.append(1e3 * (time.perf_counter() - t0))
        preds.append({p.id: p.joints for p in people})
        if loop is not None:
            for r in loop.after_step(t, people):  # the fitted bones identify people who come back
                assoc.tracker.set_fitted_bones(int(r.track_id), r.body25)
    run_associator.feedback_counts = dict(loop.inbox.counts) if loop is not None else None
    return preds, ms


def fit_body_only(data: str, preds: list[dict], drop_cameras=()) -> tuple[list[dict], float]:
    """Replace every frame's skeletons by the BODY25 joints of the body-only fitted model
    (same ids; confidence 1 where the skeleton had the joint, else 0.5). Returns the new
    predictions and the fitting time in ms per person-frame."""
    import numpy as np

    from appliance.fitting import FittingConfig, PersonObservation, TotalFitter
    from appliance.geometry import CameraGroup

    cams = CameraGroup.load(Path(data) / "calibration.json")
    cams = CameraGroup([c for c in cams if c.name not in set(drop_cameras)])
    fitter = TotalFitter(cams, FittingConfig(hands=False, face=False))
    fitter.shapes.warm_up()
    out, seconds, n = [], 0.0, 0
    for t, frame in enumerate(preds):
        people = [PersonObservation(int(pid), np.asarray(j, dtype=np.float64)) for pid, j in frame.items()]
        t0 = time.perf_counter()
        res = fitter.fit(t, people)
        seconds += time.perf_counter() - t0
        n += len(people)
        fitted = {}
        for obs, r in zip(people, res):
            j = np.ones((25, 4))
            j[:, :3] = r.body25
            j[:, 3] = np.where(np.nan_to_num(obs.joints[:, 3]) > 0, 1.0, 0.5)
            fitted[obs.track_id] = j
        out.append(fitted)
    return out, (1000.0 * seconds / n if n else 0.0)


def _tracking_figures(data: str, preds, max_frames: int = 0) -> dict | None:
    """MPJPE, false / missed person-frames and identity switches against the full ground
    truth (``groundtruth.npz`` of ``appliance sim`` datasets; None where there is none); for
    scenes where people leave and come back (``exits``) also ``reentry``
    (:func:`appliance.evaluation.reentry.reentry_figures`: frames missed at each re-entry)."""
    import numpy as np

    from appliance.evaluation.tracking_metrics import tracking_metrics

    path = Path(data) / "groundtruth.npz"
    if not path.exists():
        return None
    try:
        with np.load(path) as npz:
            joints, present = npz["joints_body25"], npz["present"]
    except (OSError, ValueError, KeyError) as exc:
        raise ApplianceError(f"{path}: cannot read joints_body25 / present ({exc})") from exc
    if max_frames:
        joints, present = joints[:max_frames], present[:max_frames]
    matches: list = []
    figures = tracking_metrics(preds, joints, present, matches_out=matches)
    if (present[1:] & ~present[:-1]).any():
        figures["reentry"] = _reentry(data, joints, present, matches)
    return figures


def _reentry(data: str, joints, present, matches) -> dict:
    """Re-entry figures of a sim dataset (needs its visibility.npz and calibration.json)."""
    import numpy as np

    from appliance.evaluation.reentry import reentry_figures, two_view_frames
    from appliance.geometry import CameraGroup

    path = Path(data) / "visibility.npz"
    try:
        with np.load(path) as npz:
            visible = npz["body"][: len(present)]
    except (OSError, ValueError, KeyError) as exc:
        raise ApplianceError(f"{path}: cannot read body ({exc})") from exc
    cams = CameraGroup.load(Path(data) / "calibration.json")
    return reentry_figures(matches, present, two_view_frames(joints, present, visible, cams))


def _print_pcp(res: dict, source: str, frames: int, args, head_rule: str) -> int:
    """The PCP table (and with ``--missed`` the missed parts' frames); with ``--json`` (for
    ``--reference``) one JSON object."""
    from appliance.commands._common import print_figures

    if args.json:
        figures = {"pcp": res["pcp"], "pcp_strict": res["pcp_strict"], "frames_scored": res["frames_scored"]}
        if args.missed:
            figures["missed_parts"] = res["missed_parts"]
        print_figures(figures, True)
        return 0
    print(f"Shelf PCP of {source} over {frames} frames ({args.data}); head rule {head_rule}")
    print("lenient = 4D Association protocol (unmatched GT person drops out); strict = it scores 0")
    for name in [k for k in res["pcp"] if k != "average"] + ["average"]:
        print(f"  {name:8s} PCP {res['pcp'][name]:6.2f}   strict {res['pcp_strict'][name]:6.2f}")
    if args.missed:
        for actor, parts in res["missed_parts"].items():
            for part, frames_ in parts.items():
                print(f"  missed {actor} {part}: frames {_ranges(frames_)}")
    return 0


def _ranges(frames: list[int]) -> str:
    """[1, 2, 3, 7] -> "1-3, 7"."""
    out, start = [], None
    for i, f in enumerate(frames):
        if start is None:
            start = f
        if i + 1 == len(frames) or frames[i + 1] != f + 1:
            out.append(f"{start}" if start == f else f"{start}-{f}")
            start = None
    return ", ".join(out)


def run(args) -> int:
    from appliance.commands._common import print_figures
    from appliance.datasets.groundtruth import read_skeleton_file
    from appliance.evaluation.head_rules import choose_head_rule
    from appliance.evaluation.shelf_pcp import evaluate_pcp, evaluate_pcp_skel19, read_replay_jsonl, scored_actors

    gt_path = Path(args.data) / "gt.txt"
    if not gt_path.exists():
        raise ApplianceError(f"{gt_path}: ground truth not found (need a Shelf-layout gt.txt)")
    _, gt = read_skeleton_file(gt_path)
    if args.reference:
        if args.pred or args.fitted or args.feedback == "on" or args.drop_camera:
            raise ApplianceError("--reference scores a file as it is: no --pred, --fitted, --feedback on or --drop-camera")
        gt = gt[: args.max_frames] if args.max_frames else gt
        res = evaluate_pcp_skel19(args.reference, gt, actors=scored_actors(gt, "shelf" if args.actors == "auto" else args.actors))
        return _print_pcp(res, f"SKEL19 file {args.reference}", len(gt), args, "skel19")
    if args.pred:
        preds = read_replay_jsonl(args.pred)
        source = f"replay output {args.pred}"
    else:
        preds, _ = run_associator(args.data, load_association_config(args.config), args.drop_camera,
                                  args.max_frames, args.feedback == "on", args.feedback_falloff_px)
        source = "in-process Associator" + (f" without cameras {args.drop_camera}" if args.drop_camera else "")
        if args.feedback == "on":
            source += " with feedback from the fitted models"
    fit_ms = None
    if args.fitted:
        if args.pred:
            raise ApplianceError("--fitted fits the in-process Associator's skeletons; it does not take --pred")
        preds, fit_ms = fit_body_only(args.data, preds, args.drop_camera)
        source += " + body-only fitting"
    if args.max_frames:
        gt = gt[: args.max_frames]
    head_rule = choose_head_rule(args.data, args.head_rule)
    actors = args.actors
    if actors == "auto":
        actors = "all" if head_rule == "studio" else "shelf"
    res = evaluate_pcp(preds, gt, head_rule=head_rule, actors=scored_actors(gt, actors))
    figures = {"pcp": res["pcp"], "pcp_strict": res["pcp_strict"], "head_rule": head_rule}
    if not args.pred and args.feedback == "on":
        figures["feedback"] = run_associator.feedback_counts
    if fit_ms is not None:
        figures["fit_ms_per_person_frame"] = fit_ms
    tracking = _tracking_figures(args.data, preds, args.max_frames)
    if args.missed:
        figures["missed_parts"] = res["missed_parts"]
    if not args.json:
        _print_pcp(res, source, len(gt), args, head_rule)
        if tracking:
            print(f"  against groundtruth.npz: MPJPE {tracking['mpjpe_mm']:.1f} mm, false person-frames "
                  f"{tracking['false_person_frames']} of {tracking['true_person_frames']}, missed "
                  f"{tracking['missed_person_frames']}, identity switches {tracking['identity_switches']}")
        if tracking and "reentry" in tracking:
            r = tracking["reentry"]
            print(f"  re-entries {r['count']}: frames missed after two views see the person "
                  f"{[x['missed'] for x in r['reentries']]} (total {r['missed_total']}), back under a new id "
                  f"{r['new_ids']}")
        return 0
    figures["frames_scored"] = res["frames_scored"]
    figures["pcp_head"] = {a: parts["head"] for a, parts in res["pcp_parts"].items()}
    if tracking:
        figures["tracking"] = tracking
    print_figures(figures, True)
    return 0
