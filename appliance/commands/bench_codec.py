"""``appliance bench codec``: milliseconds to encode and decode the per-frame bus messages.

A service decodes its input on a bus callback thread while its main thread runs the stage
(appliance.service.base), so a decode is timed twice: on an idle process and beside a thread
that runs Python without pause (what a busy main thread does to the GIL). A decode that lets
go of the GIL (numpy copies of many small arrays) waits a switch interval (5 ms) each time it
wants it back, which only the second figure shows. Messages (synthetic, the studio's sizes):
``body_detections`` of ``--views`` views with 0-``--people`` candidates per joint type and
their PAF matrices (float32), ``skeletons`` of ``--people`` people with their per-view
assignment, ``smplx`` of ``--people`` people. ``--json``: ``{"messages": {type: {"bytes",
"encode_ms", "decode_ms", "decode_ms_busy", "decode_ms_busy_p90"}}, "repeats"}`` (medians of
``--repeats`` runs).
"""

from __future__ import annotations

import threading
import time

import numpy as np


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("codec", help="ms to encode / decode the per-frame bus messages, idle and "
                                   "beside a busy thread", description=__doc__)
    p.add_argument("--views", type=int, default=6, help="camera views of body_detections (default 6)")
    p.add_argument("--people", type=int, default=2, help="people (default 2)")
    p.add_argument("--repeats", type=int, default=40, help="runs per figure (default 40)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def sample_messages(views: int, people: int, rng) -> dict[str, dict]:
    """Bodies of ``body_detections``, ``skeletons`` and ``smplx`` at the studio's sizes."""
    from appliance.commands.bench_vmc import random_people
    from appliance.skeletons import body25

    det_views = []
    for v in range(views):
        counts = rng.integers(0, people + 1, 25)
        joints = [rng.uniform(0, 1024, (int(k), 3)).astype(np.float32) for k in counts]
        pafs = [rng.random((int(counts[a]), int(counts[b]))).astype(np.float32) for a, b in body25.PAF_PAIRS]
        det_views.append({"camera": str(v), "joints": joints, "pafs": pafs})
    now = time.time_ns()
    skel_people = [{"id": i, "joints": np.hstack([rng.normal(0, 1, (25, 3)), np.ones((25, 1))])} for i in range(people)]
    assignment = [[np.full(people, -1, np.int32) for _ in range(25)] for _ in range(views)]
    return {
        "body_detections": {"frame": 1, "seq": 1, "timestamp_ns": now, "views": det_views},
        "skeletons": {"frame": 1, "timestamp_ns": now, "people": skel_people, "assignment": assignment},
        "smplx": {"frame": 1, "timestamp_ns": now, "publish_ns": now, "rig": "bench", "backend": "anny",
                  "shape_labels": "anny_phenotype", "expression_labels": "arkit52",
                  "people": random_people(people, rng)},
    }


def _timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(1000.0 * (time.perf_counter() - t0))
        time.sleep(0.002)
    return out


def run(args) -> int:
    from appliance.bus.codec import decode, encode
    from appliance.commands._common import print_figures

    rng = np.random.default_rng(0)
    figures = {}
    for typ, body in sample_messages(args.views, args.people, rng).items():
        payload = encode(typ, body)
        enc = _timed(lambda: encode(typ, body), args.repeats)
        dec = _timed(lambda: decode(payload, typ), args.repeats)
        stop = threading.Event()

        def spin():
            x = 0
            while not stop.is_set():
                for i in range(1000):
                    x += i

        busy = threading.Thread(target=spin, daemon=True)
        busy.start()
        try:
            time.sleep(0.02)
            dec_busy = _timed(lambda: decode(payload, typ), args.repeats)
        finally:
            stop.set()
            busy.join()
        figures[typ] = {"bytes": len(payload), "encode_ms": round(float(np.median(enc)), 3),
                        "decode_ms": round(float(np.median(dec)), 3),
                        "decode_ms_busy": round(float(np.median(dec_busy)), 3),
                        "decode_ms_busy_p90": round(float(np.percentile(dec_busy, 90)), 3)}
    print_figures({"messages": figures, "repeats": args.repeats}, args.json)
    return 0
