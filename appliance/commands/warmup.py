"""``appliance warmup``: build every cache a first real run would otherwise build on the clock.

Run by ``make install``. It builds the anny body-model data (about 1-2 min and ~1.8 GB RAM the
first time, cached under ``<repo>/.cache/anny``) and compiles the numba kernels of the
renderer, the detection simulator, the 4D association, the camera model and the fitting (cached in
``__pycache__`` next to their sources), by simulating a few frames of the studio with images
and associating them.
Idempotent: a second run only loads the caches (seconds).
"""

from __future__ import annotations

import tempfile
import time


def register(sub, groups) -> None:
    p = sub.add_parser("warmup", help="build the body-model cache and compile the kernels (make install runs it)")
    p.add_argument("--frames", type=int, default=3, help="studio frames to simulate (default 3)")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.association import Associator
    from appliance.commands.sim import generate
    from appliance.datasets.fourda import load_dataset

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="appliance-warmup-") as tmp:
        generate("studio", tmp, frames=args.frames, seed=0, images=True)
        t_sim = time.perf_counter()
        dataset = load_dataset(tmp)
        assoc = Associator(dataset.cameras)
        people = [len(assoc.step(frame)) for frame in dataset.frames]
    from appliance.fitting.fitter import warm_up_kernels
    from appliance.geometry.camera import warm_up_kernels as camera_kernels

    warm_up_kernels()
    camera_kernels()
    t_end = time.perf_counter()
    print(f"warmup: studio simulated in {t_sim - t0:.1f} s, associated in {t_end - t_sim:.1f} s "
          f"(people per frame {people})")
    return 0
