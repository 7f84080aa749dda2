"""``appliance gateway --zenoh-config FILE``: run a Zenoh router from a JSON5 config until SIGTERM.

The studio's remote-access gateway (deploy/zenoh/remote-router.json5: TLS, access control,
bridged to the studio's loopback router), or a second site's router. Refuses a config with
multicast scouting on (the appliance never scouts). Exit 2 if the router cannot start.
"""

from __future__ import annotations

import signal
import threading


def register(sub, groups) -> None:
    p = sub.add_parser("gateway", help="run a Zenoh router from a JSON5 config (remote access: deploy/zenoh)",
                       description=__doc__)
    p.add_argument("--zenoh-config", required=True, help="zenoh JSON5 config (e.g. deploy/zenoh/remote-router.json5)")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after N seconds (0: until SIGTERM / Ctrl-C)")
    p.set_defaults(func=run)


def open_gateway(path: str):
    import json

    import zenoh

    from appliance.errors import ConfigError

    try:
        cfg = zenoh.Config.from_file(path)
    except Exception as exc:  # noqa: BLE001 - zenoh's parse errors
        raise ConfigError(f"{path}: not a zenoh config ({exc})") from None
    if json.loads(cfg.get_json("scouting/multicast/enabled")) is not False:
        raise ConfigError(f"{path}: set scouting.multicast.enabled = false (the appliance never scouts)")
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # noqa: BLE001
        raise ConfigError(f"{path}: the router cannot start ({exc})") from None


def run(args) -> int:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with open_gateway(args.zenoh_config):
        print(f"gateway: running {args.zenoh_config}", flush=True)
        stop.wait(args.seconds if args.seconds > 0 else None)
    return 0
