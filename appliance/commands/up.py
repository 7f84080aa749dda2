"""``appliance up``: start the configured services as processes and supervise them.

``appliance up --config configs/studio.toml`` runs live until Ctrl-C (restarts, status line).
``--until-done`` runs the same services losslessly and returns once the sources (sim grabbers,
replay source) have played their stream and the recorder / rerun logger have written it
(appliance.service.supervisor.until_done_config); ``appliance demo`` goes through
:func:`run_up` the same way.
"""

from __future__ import annotations

from pathlib import Path

from appliance.service.config import load_config


def register(sub, groups) -> None:
    p = sub.add_parser(
        "up",
        help="start the services of a config as processes (restart on failure, Ctrl-C stops all)",
        description="Starts [services.*] of the config (router first), restarts a service that dies "
        "(with backoff, counted), shows a one-line status (fps, latency, drops per service) and stops "
        "everything on Ctrl-C. With --until-done: lossless, no restarts, ends when the stream has been "
        "played and written.",
    )
    p.add_argument("--config", required=True, help="configs/<name>.toml")
    p.add_argument("--until-done", action="store_true",
                   help="lossless replay of the sources' stream; exit (0) when it has been written")
    p.add_argument("--timeout", type=float, default=600.0, help="--until-done: give up after this (s)")
    p.set_defaults(func=run)


def run_up(cfg: dict, config_path: str | Path, until_done: bool = False, timeout_s: float = 600.0,
           monitor: bool = False, taps=()):
    """Start ``cfg``'s services under the supervisor; returns ``(exit code, supervisor)``.

    Live (default): until SIGINT/SIGTERM. ``until_done``: ``cfg`` must already be lossless
    (:func:`~appliance.service.supervisor.until_done_config`) and written at ``config_path``
    (the services read it); returns when the sinks are done. ``monitor`` / ``taps``: see
    :meth:`~appliance.service.supervisor.Supervisor.run_replay`.
    """
    from appliance.service.supervisor import Supervisor

    if not until_done:
        sup = Supervisor(cfg, config_path, replay=cfg.get("mode") == "replay")
        return sup.run_live(), sup
    sup = Supervisor(cfg, config_path, replay=True)
    return sup.run_replay(timeout_s, monitor=monitor, taps=taps), sup


def write_run_config(cfg: dict, next_to: str | Path) -> Path:
    """Write a generated config as JSON beside ``next_to`` (``<name>.run-config.json``) for the services."""
    import json

    path = Path(next_to)
    path = path.with_name(path.name + ".run-config.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cfg, indent=2))
    return path


def run(args) -> int:
    from appliance.service.supervisor import until_done_config

    cfg = load_config(args.config)
    if not args.until_done:
        return run_up(cfg, args.config)[0]
    cfg = until_done_config(cfg, args.config)
    path = write_run_config(cfg, Path("out") / Path(args.config).stem)
    try:
        return run_up(cfg, path, until_done=True, timeout_s=args.timeout)[0]
    finally:
        path.unlink(missing_ok=True)
