"""``appliance eval calibration``: per-camera reprojection residuals of the associated people.

Runs the 4D association over a dataset in the 4D Association layout and reports, per camera,
how far its 2D detections lie from the reprojected 3D joints (pixels; see
appliance.calibration.reprojection, leave-one-out). A camera whose residuals are biased (their
per-axis median) by more than ``--min-bias`` px and ``--ratio`` x the other cameras' bias is
listed as ``suspect`` (bumped or stale calibration), then left out of the references while the
rest is checked again.

``--calibration FILE`` checks that calibration instead of the dataset's ``calibration.json``: any
format appliance.calibration.formats reads (4D Association JSON, EasyMocap intri.yml/extri.yml,
Anipose/Pose2Sim/FreeMoCap TOML), with the dataset's camera names.

``--turn-camera NAME:DEG`` evaluates as if that camera had been turned (checks the check).

``--json`` keys: ``cameras`` ({name: {samples, median_px, p90_px, bias_px}}), ``worst``,
``suspect`` (list of names), ``suspect_ratio``, ``min_bias_px``, ``frames``.
"""

from __future__ import annotations

from appliance.errors import ApplianceError


def register(sub, groups) -> None:
    p = groups["eval"].add_parser("calibration", help="per-camera reprojection residuals: is a camera off?",
                                  description=__doc__)
    p.add_argument("--data", required=True, help="dataset folder: calibration.json + detection/*.txt")
    p.add_argument("--max-frames", type=int, default=0, help="use at most N frames (0: all)")
    p.add_argument("--ratio", type=float, default=2.0, help="suspect when the bias exceeds this x the others'")
    p.add_argument("--min-bias", type=float, default=5.0, help="... and this many pixels")
    p.add_argument("--calibration", default=None, metavar="FILE",
                   help="check this calibration (.json, .toml, EasyMocap folder or intri.yml) instead of the dataset's")
    p.add_argument("--units", default=None, choices=("m", "mm"), help="units of a TOML calibration (default: guessed)")
    p.add_argument("--turn-camera", default=None, metavar="NAME:DEG",
                   help="check the check: evaluate as if camera NAME had been turned by DEG degrees")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.calibration.reprojection import check_calibration, turned_camera
    from appliance.commands._common import print_figures
    from appliance.datasets.fourda import load_dataset

    if args.ratio <= 1.0:
        raise ApplianceError(f"--ratio must be > 1, got {args.ratio}")
    ds = load_dataset(args.data, max_frames=args.max_frames or None)
    cameras = ds.cameras
    if args.calibration:
        from appliance.calibration.formats import load_calibration
        from appliance.geometry import CameraGroup

        other = load_calibration(args.calibration, units=args.units)
        missing = [n for n in cameras.names if n not in other.names]
        if missing:
            raise ApplianceError(f"{args.calibration}: no camera named {', '.join(missing)} "
                                 f"(the dataset's cameras are {', '.join(cameras.names)})")
        cameras = CameraGroup([other[other.names.index(n)] for n in cameras.names])
    if args.turn_camera:
        name, _, deg = args.turn_camera.rpartition(":")
        try:
            cameras = turned_camera(cameras, name, float(deg))
        except ValueError as exc:
            raise ApplianceError(f"--turn-camera {args.turn_camera}: {exc}") from None
    res = check_calibration(cameras, ds.frames, suspect_ratio=args.ratio, min_bias_px=args.min_bias)
    res["frames"] = ds.num_frames
    if args.json:
        print_figures(res, True)
        return 0
    print(f"Reprojection residuals over {ds.num_frames} frames of {args.data} (pixels)")
    for name, c in res["cameras"].items():
        if c["median_px"] is None:
            print(f"  camera {name:8s} no samples")
            continue
        flag = "  <- suspect" if name in res["suspect"] else ""
        print(f"  camera {name:8s} bias {c['bias_px']:6.2f}  median {c['median_px']:6.2f}  p90 {c['p90_px']:6.2f}"
              f"  ({c['samples']} joints){flag}")
    print("suspect: " + (", ".join(res["suspect"]) or "none"))
    return 0
