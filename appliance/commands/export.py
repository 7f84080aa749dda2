"""``appliance export RECORDING... --format amass|bvh --out DIR``: per-person motion files.

Reads a recording of the ``smplx`` stream (services/stream_recorder.py) and writes one file
per tracked person into DIR: ``person_<id>.npz`` (AMASS-style: poses, trans, betas, gender,
mocap_frame_rate, plus expression and joints) or ``person_<id>.bvh`` (SMPL-X hierarchy,
offsets from the fitted shape, centimetres, Y up) for Blender, Unity and Maya. Formats:
appliance/client/export.py. ``--rigid``: BVH with rest offsets only (position channels on
the root alone). Prints the files written.

A take out of an always-on recording: give every segment (a shell glob such as
``out/studio_live*.msgpack``, in any order: they are read in the order they were written) and
cut it with ``--since`` / ``--until`` (capture time: ``14:02``, ``14:02:30``, an ISO date and
time ``2026-12-24T14:02:00`` -- local time -- or ``+SECONDS`` after the recording's first
record) and ``--person ID`` (repeatable). ``--list`` writes nothing and prints who the files
(in the window) hold: per person the track id, epoch, frames and first / last capture time,
and per file its first record's time (``--json``: one object ``{"files": [{"path",
"first"}], "people": [{"name", "id", "epoch", "frames", "present", "first", "last"}]}``).
When the frames span tracking epochs (the association started its ids again) the same id is
another person in each, and the files are named ``epoch<k>_person_<id>``.
"""

from __future__ import annotations


def register(sub, groups) -> None:
    p = sub.add_parser("export", help="recording -> AMASS-style .npz or BVH per person", description=__doc__)
    p.add_argument("recording", nargs="+", help="recording files (services/stream_recorder.py): one, or a "
                                                "writer's segments in any order")
    p.add_argument("--format", choices=("amass", "bvh"), help="amass (.npz) or bvh (required unless --list)")
    p.add_argument("--out", help="output folder (created; required unless --list)")
    p.add_argument("--rigid", action="store_true", help="BVH: rest offsets only (root position channels)")
    p.add_argument("--since", default=None, help="first capture time: HH:MM[:SS], ISO date-time or +SECONDS")
    p.add_argument("--until", default=None, help="last capture time: HH:MM[:SS], ISO date-time or +SECONDS")
    p.add_argument("--person", type=int, action="append", default=None, metavar="ID",
                   help="only this track id (repeatable; default: everyone)")
    p.add_argument("--smooth", type=float, nargs="?", const=20.0, default=None, metavar="HZ",
                   help="smooth each person with no lag (One Euro forward and backward, cutoff HZ, default 20: "
                        "appliance.client.smoothing.smooth_take)")
    p.add_argument("--list", action="store_true", help="print who the recording holds instead of writing files")
    p.add_argument("--json", action="store_true", help="--list: print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.bus.recording import recording_files
    from appliance.client.export import export_recording, people_of_recording
    from appliance.commands._common import local_time, print_figures, window_time_ns
    from appliance.errors import ConfigError

    if not args.list and (args.format is None or args.out is None):
        raise ConfigError("export: --format and --out are required (or --list to see what the recording holds)")
    files = recording_files(args.recording)
    first_ns = _first_capture_ns(files)
    since = window_time_ns(args.since, first_ns, "--since")
    until = window_time_ns(args.until, first_ns, "--until")
    if since is not None and until is not None and until < since:
        raise ConfigError(f"--until {args.until!r} is before --since {args.since!r}")
    if args.list:
        people = people_of_recording(files, since, until, args.person)
        figures = {
            "files": [{"path": str(p), "first": local_time(t) if t is not None else None}
                      for p, t in ((p, _first_capture_ns([p], None)) for p in files)],
            "people": [{"name": t.name, "id": t.id, "epoch": t.epoch, "frames": len(t.frames),
                        "present": sum(r is not None for r in t.records), "first": local_time(t.timestamps[0]),
                        "last": local_time(t.timestamps[-1])}
                       for t in sorted(people.tracks.values(), key=lambda t: t.name)],
        }
        if args.json:
            print_figures(figures, True)
        else:
            for f in figures["files"]:
                print(f"{f['path']}: from {f['first'] or '(no whole record)'}")
            for p in figures["people"]:
                print(f"{p['name']}: {p['present']} of {p['frames']} frames, {p['first']} - {p['last']}"
                      + (f" (epoch {p['epoch']})" if p["epoch"] is not None else ""))
        return 0
    if args.smooth is not None and args.smooth <= 0:
        raise ConfigError(f"--smooth {args.smooth}: the cutoff must be above 0 Hz")
    for path in export_recording(files, args.format, args.out, rigid=args.rigid, since_ns=since, until_ns=until,
                                 ids=args.person, smooth_hz=args.smooth):
        print(path)
    return 0


def _first_capture_ns(files, default: int | None = 0) -> int | None:
    """Capture time of the first ``smplx`` message of the (ordered) files."""
    from appliance.bus.recording import read_recordings

    for rec in read_recordings(files, {"smplx"}):
        return int(rec.body["timestamp_ns"])
    return default
