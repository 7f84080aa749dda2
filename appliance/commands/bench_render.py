"""``appliance bench render``: CPU renderer throughput on the synthetic studio rig.

Renders two (``--people``) people plus the room into the views of the default synthetic rig (:func:`appliance.sim.rig.make_rig`, 6 cameras,
distortion on) and reports the steady-state speed: warm-up renders every camera once
(numba compilation is loaded from cache, the per-camera room image is built), then
``--views`` timed renders cycle through the cameras. People (``--mesh``):

- ``scene``: the anny people of :func:`appliance.sim.scenes.build_scene` (``studio`` for 2
  people, ``solo`` for 1, ``crowd`` for >= 5; 13718 vertices / 27420 triangles each), the
  first ``--frames`` frames cycled through;
- ``synthetic``: ellipsoid stand-ins of the same size
  (:func:`appliance.render.primitives.synthetic_person`, ~14k vertices / ~28k triangles);
- ``auto`` (default): ``scene`` when anny's model cache is built and the people count has
  a scene, else ``synthetic`` (building anny the first time takes minutes and ~1.8 GB).

Figures:

- ``views_per_second``: timed views / total wall time of the timed renders (RGB + mask + depth).
- ``ms_per_view_median``: median wall time of one full render, milliseconds.
- ``ms_per_view_instance_depth_median``: the same for ``render_instance_depth`` (no shading).
- ``ms_room_first_view``: building one camera's cached room image, milliseconds.
"""

from __future__ import annotations

import time

import numpy as np

from appliance.commands._common import print_figures
from appliance.errors import ConfigError

#: Person placements (x, y metres, yaw radians) and clothing colours for the benchmark.
_PLACES = [(-0.45, 0.2, 0.3), (0.5, -0.3, 2.2), (0.1, 0.9, -1.2), (-0.6, -0.8, 1.0), (0.9, 0.6, 3.5)]
_SHIRTS = [(40, 90, 200), (200, 50, 40), (40, 160, 70), (220, 190, 40), (150, 60, 170)]
_TROUSERS = [(60, 60, 70), (30, 40, 90), (110, 90, 60), (50, 50, 50), (150, 150, 160)]


def register(sub, groups) -> None:
    p = groups["bench"].add_parser("render", help="CPU renderer views per second (RGB + instance mask + depth)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.add_argument("--views", type=int, default=60, help="timed views (default 60)")
    p.add_argument("--size", type=int, default=1024, help="image width = height in pixels (default 1024)")
    p.add_argument("--people", type=int, default=2, help="people in the scene (default 2)")
    p.add_argument("--cameras", type=int, default=6, help="rig cameras cycled through (default 6)")
    p.add_argument("--threads", type=int, default=1, help="numba threads (default 1, the Renderer default; 0: all cores)")
    p.add_argument("--no-room", action="store_true", help="render without the room")
    p.add_argument("--mesh", choices=("auto", "scene", "synthetic"), default="auto",
                   help="people: anny scene or ellipsoid stand-ins (default auto)")
    p.add_argument("--frames", type=int, default=4, help="scene frames cycled through (default 4)")
    p.add_argument("--reuse-outputs", action="store_true",
                   help="render into renderer-owned buffers (Renderer(reuse_outputs=True))")
    p.set_defaults(func=run)


def bench_meshes(people: int):
    """The benchmark's people as :class:`appliance.render.Mesh` objects."""
    from appliance.render.primitives import synthetic_person

    meshes = []
    for i in range(people):
        x, y, yaw = _PLACES[i % len(_PLACES)]
        ring = i // len(_PLACES)
        meshes.append(synthetic_person((x + 0.3 * ring, y - 0.3 * ring), yaw=yaw, instance=i,
                                       shirt=_SHIRTS[i % len(_SHIRTS)], trousers=_TROUSERS[i % len(_TROUSERS)],
                                       height=1.6 + 0.05 * (i % 5)))
    return meshes


def _scene_name(people: int) -> str | None:
    if people == 1:
        return "solo"
    if people == 2:
        return "studio"
    if people >= 5:
        return "crowd"
    return None


def _anny_cache_ready() -> bool:
    try:
        from appliance.bodymodels.anny_model import anny_cache_dir
        import appliance.sim.scenes  # noqa: F401
    except Exception:  # noqa: BLE001 - any import problem means: no scene
        return False
    cache = anny_cache_dir()
    return cache.is_dir() and any(cache.iterdir())


def scene_frames(people: int, frames: int):
    """Per frame, the people of the matching anny scene as :class:`appliance.render.Mesh` lists."""
    from appliance.render import Mesh
    from appliance.sim.scenes import build_scene

    name = _scene_name(people)
    if name is None:
        raise ConfigError(f"bench render: no scene has {people} people (scenes: 1, 2 or >= 5); use --mesh synthetic")
    seq = build_scene(name, num_frames=frames, seed=0, num_people=people)
    out = []
    for t in range(frames):
        verts = seq.vertices(t)
        out.append([Mesh(verts[p], seq.faces, seq.vertex_colors[p], instance=p)
                    for p in range(people) if seq.present[t, p]])
    return name, out


def run(args) -> int:
    from appliance.render import Renderer
    from appliance.sim.rig import make_rig

    if args.views < 1:
        raise ConfigError(f"bench render: --views must be >= 1, got {args.views}")
    if not 16 <= args.size <= 4096:
        raise ConfigError(f"bench render: --size must be in [16, 4096] pixels, got {args.size}")
    if args.people < 0:
        raise ConfigError(f"bench render: --people must be >= 0, got {args.people}")
    if args.cameras < 1:
        raise ConfigError(f"bench render: --cameras must be >= 1, got {args.cameras}")
    if args.frames < 1:
        raise ConfigError(f"bench render: --frames must be >= 1, got {args.frames}")
    source = args.mesh
    if source == "auto":
        source = "scene" if args.people > 0 and _scene_name(args.people) and _anny_cache_ready() else "synthetic"
    try:
        renderer = Renderer(args.size, args.size, room=not args.no_room, threads=args.threads or None,
                            reuse_outputs=args.reuse_outputs)
    except ValueError as exc:
        raise ConfigError(f"bench render: {exc}") from exc
    cams = make_rig(num_cameras=args.cameras, width=args.size, height=args.size, seed=0)
    if source == "scene":
        scene_name, frames = scene_frames(args.people, args.frames)
    else:
        scene_name, frames = None, [bench_meshes(args.people)]
    meshes = frames[0]

    renderer.render(cams[0], meshes)  # load compiled kernels
    renderer.clear_cache()
    t0 = time.perf_counter()
    renderer.render(cams[0], [])
    room_ms = (time.perf_counter() - t0) * 1e3
    for cam in cams:
        renderer.render(cam, meshes)
        renderer.render_instance_depth(cam, meshes)

    full, fast = [], []
    wall0 = time.perf_counter()
    for i in range(args.views):
        t = time.perf_counter()
        renderer.render(cams[i % len(cams)], frames[(i // len(cams)) % len(frames)])
        full.append(time.perf_counter() - t)
    wall = time.perf_counter() - wall0
    for i in range(args.views):
        t = time.perf_counter()
        renderer.render_instance_depth(cams[i % len(cams)], frames[(i // len(cams)) % len(frames)])
        fast.append(time.perf_counter() - t)

    figures = {
        "views_per_second": args.views / wall,
        "ms_per_view_median": float(np.median(full) * 1e3),
        "ms_per_view_instance_depth_median": float(np.median(fast) * 1e3),
        "ms_room_first_view": room_ms,
        "size": args.size,
        "people": args.people,
        "triangles_per_person": int(meshes[0].num_faces) if meshes else 0,
        "vertices_per_person": int(meshes[0].num_vertices) if meshes else 0,
        "mesh_source": source if scene_name is None else f"scene:{scene_name}",
        "views": args.views,
        "threads": renderer.threads if renderer.threads is not None else _numba_threads(),
        "room": not args.no_room,
        "reuse_outputs": bool(args.reuse_outputs),
    }
    print_figures(figures, args.json, title="bench render (CPU numba rasterizer)")
    return 0


def _numba_threads() -> int:
    import numba

    return int(numba.get_num_threads())
