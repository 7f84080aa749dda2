"""``appliance client``: an example studio client (appliance.client.StudioClient).

Connects to a studio's router, receives the ``smplx`` stream for ``--seconds`` and prints one
line a second: frames received, the people in the last frame (track id, pelvis position in
metres, head height with ``--joints``, which poses every person with the body model) and the
latency (capture to arrival, ms; needs the two hosts' clocks synchronized)::

    client: 30 frames/s, latency 38 ms (max 52) | person 3 at (0.21, -0.30, 0.95) m | person 8 ...

``--json``: the last line is ``{"seconds", "frames", "fps", "people_max", "ids",
"latency_ms_mean", "latency_ms_max", "rejected", "dropped"}``. Exit 1 if no frame arrived.
"""

from __future__ import annotations

import time


def register(sub, groups) -> None:
    p = sub.add_parser("client", help="example studio client: print the people and latency of the smplx stream",
                       description=__doc__)
    p.add_argument("--endpoint", default="tcp/127.0.0.1:7447", help="the studio router (default tcp/127.0.0.1:7447)")
    p.add_argument("--rig", default="default", help="rig name (default: default)")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to listen (default 10)")
    p.add_argument("--timeout", type=float, default=10.0, help="connect timeout, seconds (default 10)")
    p.add_argument("--joints", action="store_true", help="pose each person and print the head height")
    p.add_argument("--allow-non-loopback", action="store_true", help="connect to a studio on another host")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.client import StudioClient
    from appliance.commands._common import print_figures
    from appliance.skeletons.smplx_layout import JOINT_INDEX

    lat, ids, people_max, n = [], set(), 0, 0
    t_line = time.monotonic()
    n_line = 0
    with StudioClient(args.endpoint, args.rig, args.timeout, args.allow_non_loopback) as studio:
        t0 = time.monotonic()
        for frame in studio.frames(args.seconds):
            n += 1
            n_line += 1
            lat.append(frame.latency_ms)
            ids.update(p.id for p in frame.people)
            people_max = max(people_max, len(frame.people))
            now = time.monotonic()
            if now - t_line >= 1.0 and not args.json:
                parts = []
                for p in frame.people:
                    x, y, z = map(float, p.transl)
                    head = f", head {studio.joints(p)[JOINT_INDEX['head'], 2]:.2f} m" if args.joints else ""
                    parts.append(f"person {p.id} at ({x:.2f}, {y:.2f}, {z:.2f}) m{head}")
                recent = lat[-n_line:]
                print(f"client: {n_line / (now - t_line):.0f} frames/s, latency {sum(recent) / len(recent):.0f} ms "
                      f"(max {max(recent):.0f}) | " + (" | ".join(parts) or "nobody"), flush=True)
                t_line, n_line = now, 0
        seconds = time.monotonic() - t0
        figures = {"seconds": round(seconds, 2), "frames": n, "fps": round(n / seconds, 2) if seconds else 0.0,
                   "people_max": people_max, "ids": sorted(ids),
                   "latency_ms_mean": round(sum(lat) / len(lat), 2) if lat else None,
                   "latency_ms_max": round(max(lat), 2) if lat else None,
                   "rejected": studio.rejected, "dropped": studio.dropped}
    print_figures(figures, args.json, "client summary")
    return 0 if n else 1
