"""``appliance eval hands`` / ``appliance eval faces``: bootstrapping on ``appliance sim`` datasets.

``eval hands`` scores how the hand boxes found in skeleton RoIs are given to (person, side):
the paper's double-check NMS (cross-modality zeta + cross-scale xi) against its ablations and
two baselines (appliance.evaluation.hand_association). ``--json`` keys: ``rois``,
``ambiguous_rois`` (RoIs with two or more boxes), ``accuracy`` and ``accuracy_ambiguous``
({rule: percent} for double_check, zeta_only, xi_only, detector_nms, top_score), ``outcomes``
({rule: {correct, wrong_hand, missed, false_accept}}), and the settings.

``eval faces`` scores how face detections are given to people: the cross-scale rule against
the nearest-RoI-centre baseline (appliance.evaluation.face_association); the same keys, with
rules cross_scale and nearest_center and outcomes {correct, wrong_face, missed, false_accept}.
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

    f = groups["eval"].add_parser(
        "faces",
        help="face association (cross-scale consistency) on an appliance sim dataset, against a baseline",
        description=__doc__,
    )
    f.add_argument("--data", required=True, help="dataset folder written by appliance sim")
    f.add_argument("--min-score", type=float, default=0.0, help="xi below which a person takes no face")
    f.add_argument("--max-frames", type=int, default=0, help="evaluate at most N frames (0: all)")
    f.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    f.set_defaults(func=run_faces)


def _pct(x) -> str:
    return "   n/a  " if x is None else f"{x:6.2f} %"


def _report(res: dict, rules, wrong_key: str, title: str, as_json: bool) -> int:
    from appliance.commands._common import print_figures

    if as_json:
        print_figures(res, True)
        return 0
    print(title)
    for rule in rules:
        o = res["outcomes"][rule]
        print(f"  {rule:14s} correct {res['accuracy'][rule]:6.2f} %  ambiguous {_pct(res['accuracy_ambiguous'][rule])}"
              f"  ({wrong_key.replace('_', ' ')} {o[wrong_key]}, missed {o['missed']}, false accept {o['false_accept']})")
    return 0


def _check_sim_dataset(path: str, sub: str) -> None:
    if not (Path(path) / sub).is_dir():
        raise ApplianceError(f"{path}: no {sub}/ folder (need a dataset written by appliance sim)")


def run_faces(args) -> int:
    from appliance.evaluation.face_association import RULES, evaluate_face_association

    _check_sim_dataset(args.data, "faces")
    res = evaluate_face_association(args.data, min_score=args.min_score, max_frames=args.max_frames)
    title = (f"Face association over {res['frames']} frames of {args.data}: {res['rois']} RoIs, "
             f"{res['ambiguous_rois']} with two or more faces (min score {args.min_score})")
    return _report(res, RULES, "wrong_face", title, args.json)


def run(args) -> int:
    from appliance.bootstrap.hand_association import DEFAULT_IOU_THRESHOLD
    from appliance.evaluation.hand_association import RULES, evaluate_hand_association

    _check_sim_dataset(args.data, "hands")
    iou = DEFAULT_IOU_THRESHOLD if args.iou is None else args.iou
    if not 0.0 < iou <= 1.0:
        raise ApplianceError(f"--iou must be in (0, 1], got {iou}")
    res = evaluate_hand_association(args.data, min_score=args.min_score, iou_threshold=iou,
                                    max_frames=args.max_frames)
    title = (f"Hand association over {res['frames']} frames of {args.data}: {res['rois']} RoIs, "
             f"{res['ambiguous_rois']} with two or more boxes (IoU {iou}, min score {args.min_score})")
    return _report(res, RULES, "wrong_hand", title, args.json)
