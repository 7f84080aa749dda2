"""The rig's camera table: one row per camera, one grabber service per row.

A config describes its cameras once::

    [rig]
    grabber = { fps = 30.0, trigger = "line", pixel_format = "BayerRG8" }   # shared by every camera
    [[rig.cameras]]
    id = "cam0"                     # camera name, as in the calibration (required)
    source = "aravis"               # v4l2 / aravis / video / fake (services/grabber.py)
    address = "192.168.10.11"
    exposure_us = 4000.0            # any other grabber setting, for this camera only
    [[rig.cameras]]
    id = "cam1"
    ...

:func:`expand_rig_cameras` (called by appliance.service.config.load_config, so the supervisor
and every service see the same tables) turns row ``cam0`` into ``[services.grabber_cam0]``
(``module = "grabber"``, ``camera = "cam0"``, the ``[rig] grabber`` settings, then the row's
own), placed before the config's other services. A row may set ``module`` (e.g.
``"sim_grabber"``) and ``section`` (the service name). A ``[services.X]`` table written by
hand with the same name is an error (one place per camera). :func:`rig_grabbers` lists the
grabber sections (for a consumer's ``grabbers`` / ``eos_from``).
"""

from __future__ import annotations

from appliance.errors import ConfigError

ROW_KEYS_NOT_SETTINGS = {"id", "section"}


def grabber_section(camera: str) -> str:
    return f"grabber_{camera}"


def expand_rig_cameras(cfg: dict, path="config") -> dict:
    """``cfg`` with one ``[services.<grabber>]`` per ``[[rig.cameras]]`` row (see module doc);
    a config without ``[rig] cameras`` is returned unchanged."""
    rig = cfg.get("rig")
    if rig is None:
        return cfg
    if not isinstance(rig, dict):
        raise ConfigError(f"{path}: [rig] must be a table")
    unknown = set(rig) - {"cameras", "grabber"}
    if unknown:
        raise ConfigError(f"{path}: [rig] unknown setting(s) {sorted(unknown)} (known: cameras, grabber)")
    rows = rig.get("cameras", [])
    shared = rig.get("grabber", {})
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise ConfigError(f"{path}: [rig] cameras must be an array of tables ([[rig.cameras]])")
    if not isinstance(shared, dict):
        raise ConfigError(f"{path}: [rig] grabber must be a table of grabber settings")
    services = cfg.get("services", {})
    grabbers: dict[str, dict] = {}
    for i, row in enumerate(rows):
        cam = row.get("id")
        if not isinstance(cam, str) or not cam:
            raise ConfigError(f"{path}: [[rig.cameras]] row {i + 1}: id (the camera name) is required")
        name = row.get("section", grabber_section(cam))
        if name in services or name in grabbers:
            raise ConfigError(f"{path}: [[rig.cameras]] id = {cam!r}: service [services.{name}] is defined twice")
        sec = {"module": "grabber", **shared, "camera": cam}
        sec.update({k: v for k, v in row.items() if k not in ROW_KEYS_NOT_SETTINGS})
        grabbers[name] = sec
    out = dict(cfg)
    out["services"] = {**grabbers, **services}
    return out


def rig_grabbers(cfg: dict) -> list[str]:
    """Grabber service sections of the rig's camera table, in row order."""
    rows = (cfg.get("rig") or {}).get("cameras", [])
    return [r.get("section", grabber_section(r["id"])) for r in rows if isinstance(r, dict) and "id" in r]
