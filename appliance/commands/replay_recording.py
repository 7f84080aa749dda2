"""``appliance replay --recording FILE...``: a stream recording republished on the bus as if live.

Publishes every recorded ``smplx`` message (``--streams`` for more) on its key
(``mocap/<rig>/smplx``) at the recorded capture spacing divided by ``--speed``, with the
capture / publish times moved to now (appliance.bus.replay), so clients, the VMC bridge or a
stream recorder take it for the studio. ``--endpoint``: the router to publish through; when
nothing listens there, the replay opens that (loopback) endpoint itself as the router, so
clients can connect to it with no studio running. Several files (a writer's segments, any
order) replay as one; ``--since`` / ``--until`` replay a window of capture times (as
``appliance export``). Prints one summary line at the end
(``--json``: ``{"recording", "endpoint", "router", "messages", "passes", "seconds",
"late_ms_max", "partial_bytes", "waited_s"}``).
"""

from __future__ import annotations

import sys


def add_arguments(p) -> None:
    """The ``--recording`` options of ``appliance replay``."""
    p.add_argument("--endpoint", default="tcp/127.0.0.1:7447",
                   help="--recording: the router (default tcp/127.0.0.1:7447; served here if none listens)")
    p.add_argument("--rig", default=None, help="--recording: publish under this rig (default: the recorded one)")
    p.add_argument("--speed", type=float, default=1.0, help="--recording: playback speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="--recording: start again at the end, until Ctrl-C")
    p.add_argument("--streams", default="smplx",
                   help="--recording: comma-separated streams to republish (default smplx; also skeletons, "
                        "hand_associations, face_associations, body_detections)")
    p.add_argument("--original-timestamps", action="store_true",
                   help="--recording: keep the recorded frame numbers and times (default: moved to now)")
    p.add_argument("--wait", type=float, default=0.0,
                   help="--recording: wait up to this many seconds for a subscriber before starting (default 0)")
    p.add_argument("--seconds", type=float, default=0.0, help="--recording: stop after this long (0: at the end)")
    p.add_argument("--since", default=None,
                   help="--recording: first capture time to replay: HH:MM[:SS], ISO date-time or +SECONDS")
    p.add_argument("--until", default=None,
                   help="--recording: last capture time to replay: HH:MM[:SS], ISO date-time or +SECONDS")
    p.add_argument("--json", action="store_true", help="--recording: print one JSON object on the last line")


def run(args) -> int:
    import time

    from appliance.bus.replay import RecordingReplay, publish_replay
    from appliance.bus.session import BusSettings, endpoint_listening, open_session
    from appliance.commands._common import print_figures

    from appliance.bus.recording import read_recordings, recording_files
    from appliance.commands._common import window_time_ns

    streams = [s.strip() for s in args.streams.split(",") if s.strip()]
    window = {}
    if args.since is not None or args.until is not None:
        first = next(read_recordings(recording_files(args.recording), {"smplx"} | set(streams)), None)
        first_ns = int(first.body["timestamp_ns"]) if first is not None else 0
        window = {"since_ns": window_time_ns(args.since, first_ns, "--since"),
                  "until_ns": window_time_ns(args.until, first_ns, "--until")}
    replay = RecordingReplay(args.recording, streams, speed=args.speed, loop=args.loop,
                             retime=not args.original_timestamps, rig=args.rig, **window)
    replay.first()  # a bad file fails here, before anything opens
    settings = BusSettings(endpoint=args.endpoint, shm=False)
    settings.check()
    mode = "client" if endpoint_listening(settings) else "router"
    if mode == "router":
        print(f"replay: no router at {args.endpoint}; serving one there", file=sys.stderr)
    end = time.monotonic() + args.seconds if args.seconds > 0 else None
    with open_session(settings, mode) as z:
        res = publish_replay(z, replay, wait_s=args.wait, stop=lambda: end is not None and time.monotonic() > end)
    if replay.partial_bytes and not args.json:
        print(f"replay: {_names(args)}: stopped at an incomplete last record ({replay.partial_bytes} bytes; "
              "a recording still being written, or cut short)", file=sys.stderr)
    figures = {"recording": _names(args), "endpoint": args.endpoint, "router": mode == "router", **res}
    if args.json:
        print_figures(figures, True)
    else:
        print(f"replay: {res['messages']} messages ({res['passes']} pass{'es' if res['passes'] != 1 else ''}) "
              f"from {_names(args)} in {res['seconds']:.2f} s (latest message {res['late_ms_max']:.0f} ms late)")
    return 0


def _names(args) -> str:
    """The recording's file names, for messages."""
    return ", ".join(map(str, args.recording))
