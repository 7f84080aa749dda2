"""``appliance bench vmc``: milliseconds per frame of the VMC bridge (services/vmc_bridge.py).

Per frame, what the bridge does with one received ``smplx`` message of ``--people`` people
(random poses about anny's rest, 0.2 rad per joint): decode and validate it, pick the
followed person, convert it (appliance.client.vmc: 55 Unity bones, 52 blendshapes), build the
OSC bundle and send it over UDP to a socket on 127.0.0.1 that this command owns. The person's
T-pose skeleton (one posing of the rest body per shape) is made before timing, as the bridge
does on the person's first frame. ``--json``: ``{"ms_per_frame_median", "ms_per_frame_p95",
"ms_per_frame_mean", "cpu_ms_per_frame_median", "frames", "people", "bundle_bytes"}``.
"""

from __future__ import annotations

import socket
import time

import numpy as np


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("vmc", help="ms per frame of the VMC bridge", description=__doc__)
    p.add_argument("--frames", type=int, default=500, help="frames to time (default 500)")
    p.add_argument("--people", type=int, default=4, help="people per message (default 4)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def random_people(n: int, rng) -> list[dict]:
    f4, f2 = np.float32, np.float16
    return [{"id": i, "transl": np.array([1.5 * i, 0.0, 0.95], f4), "global_orient": rng.normal(0, 0.2, 3).astype(f4),
             "body_pose": rng.normal(0, 0.2, (21, 3)).astype(f4), "jaw_pose": np.zeros(3, f2),
             "leye_pose": np.zeros(3, f2), "reye_pose": np.zeros(3, f2),
             "left_hand_pose": rng.normal(0, 0.2, (15, 3)).astype(f2),
             "right_hand_pose": rng.normal(0, 0.2, (15, 3)).astype(f2), "shape": np.full(6, 0.5, f4),
             "expression": rng.uniform(0, 1, 52).astype(f2), "confidence": np.ones(4, f2)} for i in range(n)]


def run(args) -> int:
    from appliance.bus.codec import decode, encode
    from appliance.client.vmc import PersonSelector, PersonToVmc, VmcSender, blend_names
    from appliance.commands._common import print_figures
    from appliance.fitting.posing import Poser
    from appliance.fitting.stream import LABELS

    rng = np.random.default_rng(0)
    people = random_people(args.people, rng)
    body = {"frame": 0, "timestamp_ns": time.time_ns(), "publish_ns": time.time_ns(), "rig": "bench",
            "backend": "anny", "shape_labels": "anny_phenotype", "expression_labels": "arkit52", "people": people}
    payload = encode("smplx", body)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sink.setblocking(False)
    conv = PersonToVmc(Poser())
    sender = VmcSender("127.0.0.1", sink.getsockname()[1])
    selector = PersonSelector(-1, (0.0, 0.0))
    conv.skeleton(people[0])
    wall, cpu, size = [], [], 0
    try:
        for i in range(args.frames):
            t0, c0 = time.perf_counter(), time.process_time()
            msg = decode(payload, "smplx")
            person = selector.pick(msg["people"])
            pose = conv.pose(person)
            blend = list(zip(blend_names(LABELS[msg["expression_labels"]]),
                             np.asarray(person["expression"], np.float64).tolist()))
            size = sender.send(pose, blend, msg["timestamp_ns"] * 1e-9)
            wall.append(1000.0 * (time.perf_counter() - t0))
            cpu.append(1000.0 * (time.process_time() - c0))
            try:
                while True:
                    sink.recv(65536)
            except BlockingIOError:
                pass
    finally:
        sink.close()
    w = np.array(wall)
    print_figures({"ms_per_frame_median": round(float(np.median(w)), 3),
                   "ms_per_frame_p95": round(float(np.percentile(w, 95)), 3),
                   "ms_per_frame_mean": round(float(w.mean()), 3),
                   "cpu_ms_per_frame_median": round(float(np.median(cpu)), 3),
                   "frames": args.frames, "people": args.people, "bundle_bytes": size}, args.json,
                  "VMC bridge, per frame (decode, pick, convert, send)")
    return 0
