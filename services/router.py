"""Router: the Zenoh router every other service connects to (a Python session in router mode).

Inputs: none. Outputs: mocap/<rig>/service/<section>/heartbeat.
The endpoint it listens on is ``[bus] endpoint`` (default tcp/127.0.0.1:7447, loopback only).
A router that cannot listen there (port in use) exits with code 78: the supervisor stops.
Settings ([services.router], optional; the common ones of appliance.service.base):
    (none besides the common ones)

Run: ``python -m services.router --config FILE [--section router]``.
"""

from __future__ import annotations

import sys

from appliance.service.base import Service, main


class RouterService(Service):
    """Zenoh router for the appliance's services (listens on [bus] endpoint)."""

    SETTINGS = ()

    session_mode = "router"
    idle_wait_s = 0.5
    allow_missing_section = True  # the supervisor adds an implicit router


if __name__ == "__main__":
    sys.exit(main(RouterService))
