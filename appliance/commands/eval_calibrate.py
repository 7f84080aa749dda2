"""``appliance eval calibrate``: calibrate the synthetic rig from rendered board images alone
and compare with the true rig.

    appliance eval calibrate [--cameras 6] [--frames 300] [--seed 0] [--json]

Renders the charuco scene (appliance.sim.charuco: the board on the floor in frames 0-2 (frame 0
at the origin), then moving through the capture volume; lens distortion; nothing written to disk), detects the
corners, calibrates (appliance.calibration.calibrate) and compares camera by camera with the
rig that rendered them, in the world frame the floor board gives (no alignment).

``--json`` keys: ``rotation_error_deg_max`` (angle of R_est R_true^T), ``center_error_mm_max``,
``focal_error_pct_max`` (fx and fy), ``rms_px`` (reprojection RMS of the final adjustment),
``seconds`` (detection + calibration; rendering excluded), ``seconds_render``,
``seconds_bundle`` (both adjustment rounds), ``principal_point_error_px_max``,
``rotation_error_deg_max_aligned`` and ``center_error_mm_max_aligned`` (after the best rigid
motion of the estimated rig onto the true one: the rig's own geometry without the error of the
floor-board world frame), ``cameras``,
``frames``, ``board_poses``, ``observations``, ``warnings``, ``per_camera``.
"""

from __future__ import annotations

import time

from appliance.errors import ApplianceError


def register(sub, groups) -> None:
    p = groups["eval"].add_parser("calibrate", help="calibrate from rendered board images, compare with the true rig",
                                  description=__doc__.split("\n\n")[0])
    p.add_argument("--cameras", type=int, default=6, help="cameras of the synthetic rig (default 6)")
    p.add_argument("--frames", type=int, default=300, help="board poses, frame 0 on the floor (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed of the rig, the poses and the noise (default 0)")
    p.add_argument("--width", type=int, default=1024, help="image width (default 1024)")
    p.add_argument("--height", type=int, default=1024, help="image height (default 1024)")
    p.add_argument("--board", default=None, help="board spec (default 8x6:0.10:0.075:DICT_4X4_50)")
    p.add_argument("--out", default=None, help="also write the calibrated rig here (any calibration format)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def evaluate(cameras: int = 6, frames: int = 300, seed: int = 0, width: int = 1024, height: int = 1024,
             board=None):
    """(figures dict, Calibration, true rig) of one synthetic calibration."""
    from appliance.calibration.board import parse_board
    from appliance.calibration.calibrate import CalibrationSettings, align_rigid, calibrate, compare_rigs
    from appliance.calibration.charuco import CharucoFinder
    from appliance.sim.charuco import CharucoSceneConfig, render_sequence
    from appliance.sim.rig import make_rig

    if cameras < 2:
        raise ApplianceError(f"--cameras {cameras}: need at least 2")
    if frames < 10:
        raise ApplianceError(f"--frames {frames}: need at least 10 board poses")
    board = parse_board(board)
    rig = make_rig(num_cameras=cameras, width=width, height=height, seed=seed)
    finder = CharucoFinder(board)
    dets = {c.name: [] for c in rig}
    t_render = t_detect = 0.0
    t = time.perf_counter()
    scene = CharucoSceneConfig(frames=frames, seed=seed)
    for f, v, img in render_sequence(rig, board, scene):
        t1 = time.perf_counter()
        t_render += t1 - t
        d = finder.find(img, f)
        if d is not None:
            dets[rig[v].name].append(d)
        t = time.perf_counter()
        t_detect += t - t1
    cal = calibrate(dets, {c.name: (c.width, c.height) for c in rig}, board,
                    CalibrationSettings(floor_frames=scene.floor_poses))
    cmp = compare_rigs(cal.cameras, rig)
    aligned = compare_rigs(align_rigid(cal.cameras, rig), rig)
    figures = {
        "rotation_error_deg_max": cmp["rotation_error_deg_max"], "center_error_mm_max": cmp["center_error_mm_max"],
        "focal_error_pct_max": cmp["focal_error_pct_max"], "rms_px": cal.rms_px,
        "seconds": round(t_detect + cal.seconds["total"], 3), "seconds_render": round(t_render, 3),
        "seconds_detect": round(t_detect, 3), "seconds_bundle": cal.seconds["bundle"],
        "principal_point_error_px_max": cmp["principal_point_error_px_max"],
        "rotation_error_deg_max_aligned": aligned["rotation_error_deg_max"],
        "center_error_mm_max_aligned": aligned["center_error_mm_max"],
        "cameras": cameras, "cameras_calibrated": len(cal.cameras), "frames": frames, "seed": seed,
        "board_poses": len(cal.board_poses), "observations": int(len(cal.bundle[-1].residuals)),
        "world": cal.world, "warnings": cal.warnings, "per_camera": cmp["per_camera"],
    }
    return figures, cal, rig


def run(args) -> int:
    from appliance.commands._common import print_figures

    figures, cal, _ = evaluate(args.cameras, args.frames, args.seed, args.width, args.height, args.board)
    if args.out:
        from appliance.calibration.formats import save_calibration

        figures["out"] = [str(p) for p in save_calibration(cal.cameras, args.out)]
    if args.json:
        print_figures(figures, True)
        return 0
    per = figures.pop("per_camera")
    warnings = figures.pop("warnings")
    print_figures(figures, False, title=f"appliance eval calibrate: {args.cameras} cameras, {args.frames} board "
                                        f"poses, seed {args.seed} (world frame from the floor board)")
    for n, p in per.items():
        print(f"  camera {n}: rotation {p['rotation_error_deg']:.4f} deg, centre {p['center_error_mm']:.2f} mm, "
              f"focal {p['focal_error_pct']:.4f} %, principal point {p['principal_point_error_px']:.2f} px")
    for w in warnings:
        print(f"  warning: {w}")
    return 0
