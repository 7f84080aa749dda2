"""``appliance calibrate``: calibrate the rig from recordings of a ChArUco board.

    appliance calibrate --board 8x6:0.10:0.075:DICT_4X4_50 --images DIR --out calibration.json
    appliance calibrate --config configs/calibrate.toml --out calibration.json [--report DIR] [--json]

Sources: ``--images DIR`` (one sub-folder of images per camera, named by the camera, as
``appliance sim --scene charuco`` writes under ``DIR/images``), or ``--config FILE`` whose
``[calibrate]`` table names the board and lists ``[calibrate.cameras]`` ``NAME = "folder or
video file"`` (see configs/calibrate.toml), or ``--camera NAME=PATH`` (repeatable). Frame k of
every camera must be the same instant. The board of frame ``--floor-frame`` (default 0) lies
face up on the floor at the capture centre and gives the world frame (origin, z up); ``none``:
the world is the first camera's frame. ``--floor-frames N``: the next N-1 frames show the board
lying elsewhere on the floor too, which measures the floor plane N times (steadier z).

Live (``--live``): a guided capture from the running appliance's grabbers (``--config`` an
appliance config such as configs/studio.toml: its ``[bus]`` and the ``camera`` of its grabber
services, or ``--cameras a,b,c``). Lay the board face up on the floor at the capture centre
for the first seconds, then carry it through the volume; every ``--interval`` seconds the
oldest complete frame set not yet searched (frames wait in a buffer of ``--buffer`` per camera)
is searched for the board and a coverage grid per camera is printed
(appliance.calibration.guided); it stops when every camera has ``--min-views`` views covering
half its image (or after ``--seconds`` or ``--frame-sets``, or Ctrl-C) and calibrates.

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
    p.add_argument("--live", action="store_true", help="guided capture from the running grabbers (see above)")
    p.add_argument("--cameras", default=None, help="live: camera names, comma-separated (default: the config's grabbers)")
    p.add_argument("--endpoint", default=None, help="live: the router endpoint (default: the config's [bus])")
    p.add_argument("--rig", default=None, help="live: the bus rig name (default: the config's [bus])")
    p.add_argument("--seconds", type=float, default=300.0, help="live: stop after this long (default 300)")
    p.add_argument("--interval", type=float, default=0.25, help="live: seconds between frame sets searched (default 0.25)")
    p.add_argument("--min-views", type=int, default=40, help="live: views per camera to stop (default 40)")
    p.add_argument("--buffer", type=int, default=16, help="live: frames kept per camera while waiting (default 16)")
    p.add_argument("--frame-sets", type=int, default=0, help="live: stop after this many frame sets (0: no limit)")
    p.add_argument("--rrd", default=None, help="live: also log the coverage (corners seen, grid per camera) to this "
                                              "rerun file")
    p.add_argument("--connect", default=None, help="live: stream the coverage to a running rerun viewer "
                                                  "(e.g. rerun+http://127.0.0.1:9876/proxy)")
    p.add_argument("--every", type=int, default=None, help="use one frame in N (default 1)")
    p.add_argument("--floor-frame", default=None, help="frame with the board on the floor (default 0; 'none')")
    p.add_argument("--floor-frames", type=int, default=None,
                   help="frames from --floor-frame on that show the board lying on the floor (the floor plane; default 1; "
                        "the charuco scene has 3)")
    p.add_argument("--fix-k3", choices=("yes", "no"), default=None, help="hold k3 at 0 (default yes)")
    p.add_argument("--out", required=True, help="calibration file to write (.json, .toml, folder, intri.yml)")
    p.add_argument("--format", default=None, choices=("4da", "easymocap", "toml"), help="output format (default: by name)")
    p.add_argument("--units", default="m", choices=("m", "mm"), help="TOML output units (FreeMoCap: mm; default m)")
    p.add_argument("--report", default=None, metavar="DIR", help="write report.json and coverage PNGs here")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object on the last line")
    p.set_defaults(func=run)


def _load_config(path: str | None, live: bool = False) -> dict:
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
    table = data.get("calibrate", {} if live else None)
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: no [calibrate] table")
    table = dict(table)
    if live:
        table["_bus"] = data.get("bus", {})
        table["_grabbers"] = [str(svc["camera"]) for svc in data.get("services", {}).values()
                              if isinstance(svc, dict) and "camera" in svc]
    known = {"_bus", "_grabbers", "board", "cameras", "every", "floor_frame", "floor_frames", "fix_k3", "max_view_angle_deg", "outlier_px",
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

    table = _load_config(args.config, args.live)
    board = parse_board(args.board or table.get("board"))
    sources = None if args.live else sources_from_args(args, table)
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
    floor_frames = args.floor_frames if args.floor_frames is not None else int(table.get("floor_frames", 1))
    if floor_frames < 1:
        raise ConfigError(f"--floor-frames {floor_frames}: must be at least 1")
    extra["floor_frames"] = floor_frames
    settings = CalibrationSettings(fix_k3=fix_k3, floor_frame=floor, **extra)
    t0 = time.perf_counter()
    if args.live:
        detections, sizes, counts, floor = live_capture(args, table, board)
        settings = CalibrationSettings(fix_k3=fix_k3, floor_frame=floor, **extra)
    else:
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


def live_capture(args, table: dict, board):
    """Guided capture from the bus: ``(detections, sizes, frame sets per camera, floor seq)``."""
    import sys
    import threading
    import time

    from appliance.bus import keys
    from appliance.capture.transport import decode_camera_frame
    from appliance.bus.session import BusSettings, open_session
    from appliance.calibration.guided import GuidedCapture
    from appliance.capture.frame import to_rgb
    from appliance.errors import ApplianceError

    bus = dict(table.get("_bus", {}))
    if args.endpoint:
        bus["endpoint"] = args.endpoint
    if args.rig:
        bus["rig"] = args.rig
    settings = BusSettings.from_dict(bus)
    cameras = [c for c in (args.cameras.split(",") if args.cameras else table.get("_grabbers", [])) if c]
    if len(cameras) < 2:
        raise ConfigError("calibrate --live: need at least two cameras (--cameras a,b or a config with grabbers)")
    guided = GuidedCapture(board, cameras, min_views=args.min_views)
    viewer = None
    if args.rrd or args.connect:
        from appliance.calibration.guided import CoverageRerunLog

        viewer = CoverageRerunLog(rrd=args.rrd, connect=args.connect)
    lock = threading.Lock()
    frames: dict[str, dict[int, tuple[str, object]]] = {c: {} for c in cameras}
    rejected = [0]

    def on_frame(sample) -> None:
        try:
            body = decode_camera_frame(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - a bad message is counted, never fatal
            rejected[0] += 1
            return
        cam = body["camera"]
        if cam not in frames:
            return
        with lock:
            buf = frames[cam]
            buf[int(body["seq"])] = (body["encoding"], body["image"])
            while len(buf) > max(1, args.buffer):
                buf.pop(min(buf))

    tty = sys.stderr.isatty() and not args.json
    done_seq = -1
    t_end = time.monotonic() + args.seconds
    t_print = 0.0
    with open_session(settings, "client", settings.connect_timeout_s) as session:
        sub = session.declare_subscriber(keys.camera_frames(settings.rig), on_frame)
        try:
            t_last = 0.0
            while time.monotonic() < t_end and not guided.ready():
                if args.frame_sets and guided.frame_sets >= args.frame_sets:
                    break
                wait = args.interval - (time.monotonic() - t_last)
                time.sleep(max(wait, 0.005))
                with lock:
                    common = set.intersection(*(set(frames[c]) for c in cameras))
                    # the oldest complete frame set not yet searched (older ones fall out of the buffer)
                    seq = min((q for q in common if q > done_seq), default=None)
                    picked = None if seq is None else {c: frames[c][seq] for c in cameras}
                if picked is None:
                    continue
                images = {}
                for c, (enc, img) in picked.items():
                    import cv2

                    try:
                        images[c] = cv2.cvtColor(to_rgb(img, enc), cv2.COLOR_RGB2GRAY)
                    except (ValueError, cv2.error):
                        rejected[0] += 1
                guided.add(seq, images)
                done_seq = seq
                t_last = time.monotonic()
                if time.monotonic() - t_print > 1.0:
                    t_print = time.monotonic()
                    if viewer is not None:
                        viewer.log(guided)
                    text = "\n".join(guided.coverage_lines())
                    floor = guided.floor_frame
                    msg = f"frame sets {guided.frame_sets}, floor frame {floor if floor is not None else '-'}\n{text}"
                    if tty or not args.json:
                        print(msg + "\n", file=sys.stderr, flush=True)
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
            if viewer is not None:
                viewer.log(guided)
                viewer.close()
    if guided.frame_sets == 0:
        raise ApplianceError(f"calibrate --live: no frame set of cameras {', '.join(cameras)} arrived on "
                             f"{settings.endpoint} (rig {settings.rig!r}); are the grabbers running?")
    counts = {c: guided.frame_sets for c in cameras}
    sizes = {c: guided.sizes.get(c, (1, 1)) for c in cameras}
    return guided.detections, sizes, counts, guided.floor_frame
