"""``appliance bench feedback``: soft feedback masks of 2 people in 6 views at 1024 x 1024.

Takes the anny people of the ``studio`` scene (2 people, 13718 vertices / 27420 triangles
each; :func:`appliance.commands.bench_render.scene_frames`), or ellipsoid stand-ins of the
same size when anny's cache is not built, and times what the feedback renderer
(``services/feedback_renderer.py``) does per frame once the meshes are posed: rasterize every
person into every view of the default synthetic rig (6 cameras, distortion on) at
``--scale`` x the image size with ``--keep-faces`` of the triangles, soften each mask into
tau (``--falloff-px``) and quantize it into the compact ``feedback_masks`` message
(encoded). Warm-up frames first (numba compilation is loaded from cache).

Figures:

- ``ms_per_frame_median``: median wall time of one frame (all views, all people), ms.
- ``ms_per_frame_p90``: its 90th percentile, ms.
- ``cpu_ms_per_frame_median``: CPU time of this process per frame (all threads), ms: on a
  shared, loaded machine the wall figure includes waiting for a core, this one does not.
- ``ms_posing_per_frame_median``: posing the 2 meshes from ``smplx`` records
  (appliance.fitting.posing.Poser.mesh, also done by the service per frame), ms; anny only.
- ``message_bytes_median``: size of one encoded ``feedback_masks`` message.
"""

from __future__ import annotations

import time

import numpy as np

from appliance.commands._common import print_figures


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("feedback", help="feedback renderer: soft masks ms per frame (2 people, 6 views)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.add_argument("--frames", type=int, default=40, help="timed frames (default 40)")
    p.add_argument("--size", type=int, default=1024, help="image width = height in pixels (default 1024)")
    p.add_argument("--cameras", type=int, default=6, help="rig cameras (default 6)")
    p.add_argument("--scale", type=float, default=0.125, help="mask size / image size (default 0.125)")
    p.add_argument("--falloff-px", type=float, default=40.0, help="tau fall-off, full-resolution px (default 40)")
    p.add_argument("--keep-faces", type=float, default=0.25, help="fraction of triangles drawn (default 0.25)")
    p.add_argument("--no-posing", action="store_true", help="skip the posing figure (loads anny)")
    p.set_defaults(func=run)


def _rest_record(i: int, x: float) -> dict:
    z = np.zeros
    return {"id": i, "transl": np.array([x, 0.0, 0.95], np.float32), "global_orient": z(3, np.float32),
            "body_pose": z((21, 3), np.float32), "jaw_pose": z(3, np.float16), "leye_pose": z(3, np.float16),
            "reye_pose": z(3, np.float16), "left_hand_pose": z((15, 3), np.float16),
            "right_hand_pose": z((15, 3), np.float16), "shape": np.full(6, 0.5, np.float32),
            "expression": z(52, np.float16), "confidence": np.ones(4, np.float16)}


def run(args) -> int:
    from appliance.bus.codec import encode
    from appliance.commands.bench_render import _anny_cache_ready, bench_meshes, scene_frames
    from appliance.feedback.rendered import MeshMaskRenderer, decimate_faces, masks_to_views
    from appliance.sim.rig import make_rig

    rig = make_rig(args.cameras, args.size, args.size)
    if _anny_cache_ready():
        source, frames = "anny studio scene", scene_frames(2, 4)[1]
    else:
        source, frames = "synthetic ellipsoids", [bench_meshes(2)]
    dec = {}
    frames = [[(m.vertices, dec.setdefault(id(m.faces), decimate_faces(m.faces, args.keep_faces))) for m in f]
              for f in frames]
    r = MeshMaskRenderer(list(rig), args.scale, args.falloff_px)

    def one(meshes):
        masks = r.render(meshes)
        return encode("feedback_masks", {"frame": 0, "timestamp_ns": 0, "scale": r.scale, "falloff_px": r.falloff_px,
                                         "views": masks_to_views(masks, range(len(meshes)), rig.names)})

    for f in frames:
        one(f)
    times, cpu, sizes = [], [], []
    for k in range(args.frames):
        t0, c0 = time.perf_counter(), time.process_time()
        payload = one(frames[k % len(frames)])
        times.append(1000 * (time.perf_counter() - t0))
        cpu.append(1000 * (time.process_time() - c0))
        sizes.append(len(payload))
    fig = {"ms_per_frame_median": float(np.median(times)), "ms_per_frame_p90": float(np.percentile(times, 90)),
           "cpu_ms_per_frame_median": float(np.median(cpu)),
           "message_bytes_median": int(np.median(sizes)), "people": 2, "views": len(rig), "size": args.size,
           "scale": args.scale, "keep_faces": args.keep_faces, "meshes": source}
    if not args.no_posing and _anny_cache_ready():
        from appliance.fitting.posing import Poser

        poser = Poser()
        people = [_rest_record(0, -0.4), _rest_record(1, 0.4)]
        for p in people:
            poser.mesh(p)
        pt = []
        for _ in range(max(3, args.frames // 4)):
            t0 = time.perf_counter()
            for p in people:
                poser.mesh(p)
            pt.append(1000 * (time.perf_counter() - t0))
        fig["ms_posing_per_frame_median"] = float(np.median(pt))
    print_figures(fig, args.json, "bench feedback (soft masks of the fitted meshes)")
    return 0
