"""``appliance calibrate``: calibrate the rig from recordings of a ChArUco board.

    appliance calibrate --board 8x6:0.10:0.075:DICT_4X4_50 --images DIR --out calibration.json
    appliance calibrate --config configs/calibrate.toml --out calibration.json [--report DIR] [--json]

Sources: ``--images DIR`` (one sub-folder of images per camera, named by the camera, as
``appliance sim --scene charuco`` writes under ``DIR/images``), or ``--config FILE`` whose
``[calibrate]`` table names the board and lists ``[calibrate.cameras]`` ``NAME = "folder or
video file"`` (see configs/calibrate.toml), or ``--camera NAME=PATH`` (repeatable). Frame k of
every camera must be the same instant. The board of frame ``--floor-frame`` (default 0) lies
face up on the floor at the capture centre and gives the world frame (origin, z up); ``none``:
the world is the first camera's frame.

Output: the calibration in the format of ``--out``'s name (``.json`` 4D Association, ``.toml``
Anipose/Pose2Sim, a folder or ``intri.yml`` EasyMocap; ``--format``/``--units`` to choose), a
report (RMS per camera, views and corners used, camera graph, warnings) printed and, with
``--report DIR``, written there with a coverage PNG per camera. ``--json`` prints the report as
one JSON object on the last line.
"""

from __future__ import annotations

from pathlib import Path

from appliance.errors import ConfigError


def register(sub, groups) -> None:
    p = sub.add_parser("calibrate", help="calibrate the rig from recordings of a ChArUco board",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help="TOML with a [calibrate] table (board, cameras, settings)")
    p.add_argument("--board", default=None, help="board SXxSY:SQUARE:MARKER[:DICT] or a JSON file "
                                                 "(default: the config's, else 8x6:0.10:0.075:DICT_4X4_50)")
    p.add_argument("--images", default=None, help="folder with one image sub-folder per camera "
                                                  "(DIR/images/<camera> is used when it exists)")
    p.add_argument("--camera", action="append", default=[], metavar="NAME=PATH",
                   help="a camera's image folder or video file (repeatable)")
    p.add_argument("--every", type=int, default=None, help="use one frame in N (default 1)")
    p.add_argument("--floor-frame", default=None, help="frame with the board on the floor (default 0; 'none')")
    p.add_argument("--fix-k3", choices=("yes", "no"), default=None, help="hold k3 at 0 (default yes)")
    p.add_argument("--out", required=True, help="calibration file to write (.json, .toml, folder, intri.yml)")
    p.add_argument("--format", default=None, choices=("4da", "easymocap", "toml"), help="output format (default: by name)")
    p.add_argument("--units", default="m", choices=("m", "mm"), help="TOML output units (FreeMoCap: mm; default m)")
    p.add_argument("--report", default=None, metavar="DIR", help="write report.json and coverage PNGs here")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object on the last line")
    p.set_defaults(func=run)


def _load_config(path: str | None) -> dict:
    if path is None:
        return {}
    import tomllib

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from exc
    table = data.get("calibrate")
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: no [calibrate] table")
    known = {"board", "cameras", "every", "floor_frame", "fix_k3", "max_view_angle_deg", "outlier_px",
             "huber_px", "min_shared_views", "reference_camera"}
    unknown = set(table) - known
    if unknown:
        raise ConfigError(f"{p}: [calibrate] has unknown keys {sorted(unknown)} (known: {sorted(known)})")
    cams = table.get("cameras", {})
    if not isinstance(cams, dict) or not all(isinstance(v, str) for v in cams.values()):
        raise ConfigError(f"{p}: [calibrate.cameras] must map camera names to folder or video paths")
    base = p.parent
    table["cameras"] = {str(k): str(v if Path(v).is_absolute() or Path(v).exists() else base / v)
                        for k, v in cams.items()}
    return table


def sources_from_args(args, table: dict) -> dict[str, str]:
    sources = dict(table.get("cameras", {}))
    if args.images:
        root = Path(args.images)
        if (root / "images").is_dir():
            root = root / "images"
        if not root.is_dir():
            raise ConfigError(f"--images {args.images}: no such folder")
        for d in sorted(p for p in root.iterdir() if p.is_dir()):
            sources[d.name] = str(d)
    for item in args.camera:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"--camera {item!r}: expected NAME=PATH")
        sources[name] = path
    if len(sources) < 2:
        raise ConfigError("calibrate: need recordings of at least two cameras (--images, --camera or --config)")
    names = list(sources)
    if all(n.isdigit() for n in names):
        sources = {n: sources[n] for n in sorted(names, key=int)}
    return sources


def run(args) -> int:
    import time

    from appliance.calibration.board import parse_board
    from appliance.calibration.calibrate import CalibrationSettings, calibrate
    from appliance.calibration.formats import save_calibration
    from appliance.calibration.report import format_report, report_dict, write_report
    from appliance.calibration.sources import detect_recordings
    from appliance.commands._common import print_figures

    table = _load_config(args.config)
    board = parse_board(args.board or table.get("board"))
    sources = sources_from_args(args, table)
    floor = args.floor_frame if args.floor_frame is not None else table.get("floor_frame", 0)
    if isinstance(floor, str):
        if floor.lower() == "none":
            floor = None
        else:
            try:
                floor = int(floor)
            except ValueError:
                raise ConfigError(f"--floor-frame {floor!r}: a frame number or 'none'") from None
    fix_k3 = (args.fix_k3 == "yes") if args.fix_k3 else bool(table.get("fix_k3", True))
    extra = {k: table[k] for k in ("max_view_angle_deg", "outlier_px", "huber_px", "min_shared_views",
                                   "reference_camera") if k in table}
    settings = CalibrationSettings(fix_k3=fix_k3, floor_frame=floor, **extra)
    t0 = time.perf_counter()
    detections, sizes, counts = detect_recordings(sources, board, every=args.every or table.get("every", 1))
    t_detect = time.perf_counter() - t0
    cal = calibrate(detections, sizes, board, settings)
    cal.seconds["detect"] = round(t_detect, 3)
    for n, c in counts.items():
        if c == 0:
            cal.warnings.append(f"camera {n}: its recording has no frames")
    written = save_calibration(cal.cameras, args.out, args.format, units=args.units)
    rep = report_dict(cal)
    rep["frames_read"] = counts
    rep["out"] = [str(p) for p in written]
    if args.report:
        rep["report_files"] = [str(p) for p in write_report(cal, args.report)]
    if args.json:
        print_figures(rep, True)
    else:
        print(format_report(cal))
        print("wrote " + ", ".join(rep["out"]) + (f"; report in {args.report}" if args.report else ""))
    return 0
