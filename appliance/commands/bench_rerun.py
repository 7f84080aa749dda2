"""``appliance bench rerun --recording FILE``: CPU milliseconds the rerun logger spends per message.

Feeds the messages of a stream recording (``services/stream_recorder.py``; the studio config's
``out/studio_live.msgpack`` holds skeletons, hand and face associations and smplx) in file
order to what the rerun logger (services/rerun_logger.py) does with each, appliance.viz.rerun_log
into a temporary .rrd with the logger's defaults (meshes of every ``--mesh-every``-th smplx
frame, decimated at ``--mesh-decimate-m``), and prints the process CPU time (all threads:
rerun's encoder and file writer included) per message type. The body model is built before
the timing. ``--json``: ``{"messages": {type: {"count", "cpu_ms_mean"}},
"cpu_s", "wall_s"}``.
"""

from __future__ import annotations

import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("rerun", help="CPU ms the rerun logger spends per message of a recording",
                                   description=__doc__)
    p.add_argument("--recording", required=True, help="a stream recording (e.g. out/studio_live.msgpack of "
                   "`appliance up --config configs/studio.toml`)")
    p.add_argument("--messages", type=int, default=3000, help="messages to feed, at most (default 3000)")
    p.add_argument("--mesh-every", type=int, default=2, help="mesh every N-th smplx frame (default 2, the logger's)")
    p.add_argument("--mesh-decimate-m", type=float, default=0.02, help="mesh decimation cell, metres (default "
                   "0.02, the logger's)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.bus.recording import read_recording
    from appliance.commands._common import print_figures
    from appliance.fitting.posing import Poser
    from appliance.viz.rerun_log import RerunLog, face_parts, hand_parts

    types = {"skeletons", "hand_associations", "face_associations", "smplx"}
    records = []
    for rec in read_recording(args.recording, types):
        if rec.type == "smplx" and rec.body["backend"] != "anny":
            continue  # an smplx-backend stream needs its model file
        records.append(rec)
        if len(records) >= args.messages:
            break
    poser = Poser() if any(r.type == "smplx" for r in records) else None
    with tempfile.TemporaryDirectory(prefix="appliance-bench-rerun-") as tmp:
        viz = RerunLog(rrd_path=str(Path(tmp) / "bench.rrd"))

        def smplx(body):
            if int(body["frame"]) % args.mesh_every == 0:
                viz.log_posed_people(poser, body["people"], args.mesh_decimate_m)

        def parts(kind, of):
            def log(body):
                found = of(body)
                viz.log_parts(kind, sorted({p[1] for p in found}), found)
            return log

        handlers = {"skeletons": lambda b: viz.log_skeletons([(p["id"], p["joints"]) for p in b["people"]]),
                    "hand_associations": parts("hands", hand_parts), "face_associations": parts("faces", face_parts),
                    "smplx": smplx}
        cpu: dict[str, float] = defaultdict(float)
        count: Counter = Counter()
        c0, w0 = time.process_time(), time.perf_counter()
        for rec in records:
            t = time.process_time()
            viz.set_frame(int(rec.body["frame"]), rec.body.get("timestamp_ns"))
            handlers[rec.type](rec.body)
            cpu[rec.type] += time.process_time() - t
            count[rec.type] += 1
        viz.close()
        res = {"messages": {k: {"count": count[k], "cpu_ms_mean": round(1e3 * cpu[k] / count[k], 2)}
                            for k in sorted(count)},
               "cpu_s": round(time.process_time() - c0, 2), "wall_s": round(time.perf_counter() - w0, 2)}
    print_figures(res, args.json, title=None if args.json else "bench rerun")
    return 0
