"""``appliance bench bundle``: seconds of the calibration bundle adjustment.

    appliance bench bundle [--cameras 6] [--poses 300] [--noise 0.15] [--seed 0] [--json]

The problem is the charuco scene's board poses seen by the synthetic rig (corners projected
exactly plus ``--noise`` px Gaussian noise, no images; appliance.calibration.synthetic), started
1 degree / 2 cm / 2 % focal / 5 px principal point off and without distortion. Prints the
seconds of :func:`appliance.calibration.bundle.bundle_adjust`, its iterations, the RMS before
and after (pixels) and the largest errors of the result against the truth.

``--json`` keys: ``seconds``, ``iterations``, ``cameras``, ``poses``, ``observations``,
``rms_initial_px``, ``rms_px``, ``rotation_error_deg_max``, ``center_error_mm_max``,
``focal_error_pct_max``.
"""

from __future__ import annotations


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("bundle", help="seconds of the calibration bundle adjustment",
                                   description=__doc__.split("\n\n")[0])
    p.add_argument("--cameras", type=int, default=6, help="cameras (default 6)")
    p.add_argument("--poses", type=int, default=300, help="board poses (default 300)")
    p.add_argument("--noise", type=float, default=0.15, help="corner noise, pixels (default 0.15)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from appliance.calibration.board import parse_board
    from appliance.calibration.bundle import bundle_adjust
    from appliance.calibration.synthetic import synthetic_problem
    from appliance.commands._common import print_figures
    from appliance.errors import ApplianceError
    from appliance.sim.rig import make_rig

    if args.cameras < 2 or args.poses < 2:
        raise ApplianceError("bench bundle: need at least 2 cameras and 2 poses")
    rig = make_rig(num_cameras=args.cameras, seed=args.seed)
    truth, start, obs = synthetic_problem(rig, parse_board(None), args.poses, args.noise, args.seed)
    res = bundle_adjust(start, obs)
    st = res.state
    dR = np.einsum("cij,ckj->cik", st.Rc, truth.Rc)
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    centre = lambda s: -np.einsum("cji,cj->ci", s.Rc, s.tc)  # noqa: E731
    figures = {"seconds": round(res.seconds, 3), "iterations": res.iterations, "cameras": args.cameras,
               "poses": args.poses, "observations": len(obs), "rms_initial_px": res.rms_initial, "rms_px": res.rms,
               "rotation_error_deg_max": float(ang.max()),
               "center_error_mm_max": float(1000 * np.linalg.norm(centre(st) - centre(truth), axis=1).max()),
               "focal_error_pct_max": float(100 * np.abs(st.intr[:, :2] / truth.intr[:, :2] - 1).max())}
    print_figures(figures, args.json, title=f"appliance bench bundle: {args.cameras} cameras, {args.poses} board poses")
    return 0
