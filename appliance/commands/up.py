"""``appliance up``: start the configured services as processes and supervise them."""

from __future__ import annotations

from appliance.service.config import load_config


def register(sub, groups) -> None:
    p = sub.add_parser(
        "up",
        help="start the services of a config as processes (restart on failure, Ctrl-C stops all)",
        description="Starts [services.*] of the config (router first), restarts a service that dies "
        "(with backoff, counted), shows a one-line status (fps, latency, drops per service) and stops "
        "everything on Ctrl-C.",
    )
    p.add_argument("--config", required=True, help="configs/<name>.toml")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.service.supervisor import Supervisor

    cfg = load_config(args.config)
    return Supervisor(cfg, args.config, replay=cfg.get("mode") == "replay").run_live()
