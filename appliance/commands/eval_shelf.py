"""``appliance eval shelf``: Shelf PCP (4D Association protocol, lenient and strict).

Evaluates a replay output (``--pred FILE.jsonl``, written by ``appliance replay``) or, without
``--pred``, runs the Associator in-process over the dataset. Any dataset in the Shelf
layout with a ``gt.txt`` works (e.g. the synthetic studio export).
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
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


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


def run_associator(data: str, config=None, drop_cameras=(), max_frames: int = 0):
    """Run the Associator over a dataset; returns (pred_frames, ms per frame list)."""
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
    preds, ms = [], []
    for frame in ds.frames:
        views = [frame[i] for i in keep]
        t0 = time.perf_counter()
        people = assoc.step(views)
        ms.append(1e3 * (time.perf_counter() - t0))
        preds.append({p.id: p.joints for p in people})
    return preds, ms


def run(args) -> int:
    from appliance.commands._common import print_figures
    from appliance.datasets.groundtruth import read_skeleton_file
    from appliance.evaluation.shelf_pcp import evaluate_pcp, read_replay_jsonl

    gt_path = Path(args.data) / "gt.txt"
    if not gt_path.exists():
        raise ApplianceError(f"{gt_path}: ground truth not found (need a Shelf-layout gt.txt)")
    _, gt = read_skeleton_file(gt_path)
    if args.pred:
        preds = read_replay_jsonl(args.pred)
        source = f"replay output {args.pred}"
    else:
        preds, _ = run_associator(args.data, load_association_config(args.config), args.drop_camera,
                                  args.max_frames)
        source = "in-process Associator" + (f" without cameras {args.drop_camera}" if args.drop_camera else "")
    if args.max_frames:
        gt = gt[: args.max_frames]
    res = evaluate_pcp(preds, gt)
    figures = {"pcp": res["pcp"], "pcp_strict": res["pcp_strict"]}
    if not args.json:
        print(f"Shelf PCP of {source} over {len(gt)} frames ({args.data})")
        print("lenient = 4D Association protocol (unmatched GT person drops out); strict = it scores 0")
        for name in ("actor1", "actor2", "actor3", "average"):
            print(f"  {name:8s} PCP {res['pcp'][name]:6.2f}   strict {res['pcp_strict'][name]:6.2f}")
        return 0
    figures["frames_scored"] = res["frames_scored"]
    print_figures(figures, True)
    return 0
