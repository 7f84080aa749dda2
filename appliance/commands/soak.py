"""``appliance soak``: run the live studio under faults and print how it held up.

``appliance soak --minutes M [--config configs/studio.toml] [--json]`` starts the config's
services (``appliance up`` on a fresh loopback port), kills a random service or the router every
``--kill-every`` seconds, sends malformed, oversized and bursty messages at bounded rates, and
prints ``{"kills", "recovered", "max_recovery_s", "frames_lost_pct", "rejected",
"rss_growth_pct", "stuck"}`` (and details) -- see appliance.service.soak. With the default
config the studio dataset is made first if missing (``out/studio``, as ``appliance demo``).
Exit code 0 when every kill recovered and nothing is stuck, else 1.
"""

from __future__ import annotations

from pathlib import Path


def register(sub, groups) -> None:
    p = sub.add_parser("soak", help="run the live studio while killing services and sending garbage; print figures",
                       description=__doc__)
    p.add_argument("--minutes", type=float, default=10.0, help="how long (default 10)")
    p.add_argument("--config", default=None, help="live config (default configs/studio.toml with out/studio)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the faults")
    p.add_argument("--kill-every", type=float, default=20.0, help="mean seconds between kills (default 20)")
    p.add_argument("--garbage-rate", type=float, default=20.0, help="malformed messages per second (default 20)")
    p.add_argument("--burst", type=int, default=2000, help="malformed messages per burst (default 2000)")
    p.add_argument("--burst-every", type=float, default=30.0, help="seconds between bursts (default 30)")
    p.add_argument("--rss-warmup", type=float, default=None,
                   help="seconds of warm-up before the RSS growth baseline (default a fifth of the run, at most 120)")
    p.add_argument("--fps", type=float, default=None,
                   help="the simulated cameras' frame rate (default the config's, 30): below what the host "
                   "sustains, the burst figures show the garbage's effect alone")
    p.add_argument("--kill", action="append", default=None, metavar="SERVICE",
                   help="kill only this service (a name of the config's [services] or router; repeat or "
                   "comma-separate for several; default: any)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.commands._common import print_figures
    from appliance.errors import ApplianceError
    from appliance.service.config import load_config
    from appliance.service.soak import soak

    if args.minutes <= 0:
        raise ApplianceError(f"--minutes {args.minutes}: must be > 0")
    if args.config:
        cfg = load_config(args.config)
    else:
        from appliance.commands.demo import STUDIO_CONFIG, studio_dataset

        dataset, _ = studio_dataset(Path("out"))
        cfg = load_config(STUDIO_CONFIG)
        for name, sec in cfg["services"].items():
            if sec.get("module", name) in ("sim_grabber", "sim_detector"):
                sec["dataset"] = str(dataset)
    if args.fps is not None:
        if args.fps <= 0:
            raise ApplianceError(f"--fps {args.fps}: must be > 0")
        for name, sec in cfg["services"].items():
            if sec.get("module", name) == "sim_grabber":
                sec["fps"] = float(args.fps)
    figures = soak(cfg, args.minutes, seed=args.seed, kill_every_s=args.kill_every, garbage_rate=args.garbage_rate,
                   burst=args.burst, burst_every_s=args.burst_every, rss_warmup_s=args.rss_warmup,
                   kill_only=[n.strip() for k in args.kill or () for n in k.split(",") if n.strip()] or None,
                   log=(lambda *a: None) if args.json else print)
    print_figures(figures, args.json, title="soak")
    return 0 if figures["recovered"] == figures["kills"] and figures["stuck"] == 0 else 1
