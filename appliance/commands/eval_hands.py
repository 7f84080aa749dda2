"""``appliance eval hands``: hand association (double-check NMS) on an ``appliance sim`` dataset.

Scores how the hand boxes found in skeleton RoIs are given to (person, side): the paper's
double-check NMS (cross-modality zeta + cross-scale xi) against its ablations and two
baselines; see appliance.evaluation.hand_association for the protocol.

``--json`` keys: ``rois``, ``ambiguous_rois`` (RoIs with two or more boxes), ``accuracy`` and
``accuracy_ambiguous`` ({rule: percent} for double_check, zeta_only, xi_only, detector_nms,
top_score), ``outcomes`` ({rule: {correct, wrong_hand, missed, false_accept}}), and the settings.
"""

from __future__ import annotations

from pathlib import Path

from appliance.errors import ApplianceError


def register(sub, groups) -> None:
    p = groups["eval"].add_parser(
        "hands",
        help="hand association (double-check NMS) on an appliance sim dataset, against baselines",
        description=__doc__,
    )
    p.add_argument("--data", required=True, help="dataset folder written by appliance sim")
    p.add_argument("--iou", type=float, default=None, help="NMS IoU threshold (default 0.5, the paper's)")
    p.add_argument("--min-score", type=float, default=0.0, help="zeta + xi below which a RoI keeps no box")
    p.add_argument("--max-frames", type=int, default=0, help="evaluate at most N frames (0: all)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.bootstrap.hand_association import DEFAULT_IOU_THRESHOLD
    from appliance.commands._common import print_figures
    from appliance.evaluation.hand_association import RULES, evaluate_hand_association

    if not (Path(args.data) / "hands").is_dir():
        raise ApplianceError(f"{args.data}: no hands/ folder (need a dataset written by appliance sim)")
    iou = DEFAULT_IOU_THRESHOLD if args.iou is None else args.iou
    if not 0.0 < iou <= 1.0:
        raise ApplianceError(f"--iou must be in (0, 1], got {iou}")
    res = evaluate_hand_association(args.data, min_score=args.min_score, iou_threshold=iou,
                                    max_frames=args.max_frames)
    if not args.json:
        print(f"Hand association over {res['frames']} frames of {args.data}: {res['rois']} RoIs, "
              f"{res['ambiguous_rois']} with two or more boxes (IoU {iou}, min score {args.min_score})")
        for rule in RULES:
            o = res["outcomes"][rule]
            print(f"  {rule:13s} correct {res['accuracy'][rule]:6.2f} %  ambiguous {res['accuracy_ambiguous'][rule]:6.2f} %"
                  f"  (wrong hand {o['wrong_hand']}, missed {o['missed']}, false accept {o['false_accept']})")
        return 0
    print_figures(res, True)
    return 0
