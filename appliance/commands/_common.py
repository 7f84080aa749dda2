"""Helpers shared by commands: JSON figure output."""

from __future__ import annotations

import json
import math


def _finite(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if hasattr(value, "item") and hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0:  # numpy scalar
        return _finite(value.item())
    return value


def strict_json(figures) -> str:
    """JSON that any parser reads: NaN and infinities become null (never ``NaN``)."""
    return json.dumps(_finite(figures), sort_keys=False, allow_nan=False)


def print_figures(figures: dict, as_json: bool, title: str | None = None) -> None:
    """Print ``figures``; with ``as_json`` the last line is one JSON object with them."""
    if as_json:
        print(strict_json(figures))
        return
    if title:
        print(title)
    _print_nested(figures, indent=0)


def _print_nested(d: dict, indent: int) -> None:
    pad = "  " * indent
    for key, value in d.items():
        if isinstance(value, dict):
            print(f"{pad}{key}:")
            _print_nested(value, indent + 1)
        elif isinstance(value, float):
            print(f"{pad}{key}: {value:.3f}")
        else:
            print(f"{pad}{key}: {value}")


def inference_settings(pairs: list[str] | None):
    """InferenceSettings with ``NAME=VALUE`` overrides (the ``--set`` option of the inference
    commands; names and defaults: appliance.inference.frameset.InferenceSettings, documented
    with the inference service's settings). A value takes its default's type."""
    import dataclasses

    from appliance.errors import ApplianceError
    from appliance.inference.frameset import InferenceSettings

    settings = InferenceSettings()
    fields = {f.name: f for f in dataclasses.fields(settings)}
    for pair in pairs or []:
        name, sep, text = pair.partition("=")
        name = name.strip()
        if not sep or name not in fields or name == "user_models":
            raise ApplianceError(f"--set {pair!r}: expected NAME=VALUE with NAME one of "
                                 f"{', '.join(n for n in fields if n != 'user_models')}")
        kind = type(getattr(settings, name))
        try:
            if kind is bool:
                if text.strip().lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value = text.strip().lower() in ("true", "1")
            else:
                value = kind(text.strip())
        except ValueError:
            raise ApplianceError(f"--set {pair!r}: {name} takes a {kind.__name__}, got {text!r}") from None
        setattr(settings, name, value)
    try:
        settings.__post_init__()           # the choices of the settings that have them
    except ValueError as e:
        raise ApplianceError(f"--set: {e}") from None
    return settings


def window_time_ns(text: str | None, first_ns: int, option: str) -> int | None:
    """A ``--since`` / ``--until`` time (ns, host clock) of a recording whose first record
    was captured at ``first_ns``: an ISO 8601 date and time (``2026-12-24T14:02:00``, local
    time unless it names an offset), a time of day ``HH:MM[:SS[.fff]]`` (local, on the day of
    the recording's first record) or ``+SECONDS`` after that first record. None stays None;
    anything else raises ConfigError naming ``option``."""
    import datetime as dt

    from appliance.errors import ConfigError

    if text is None:
        return None
    text = text.strip()
    try:
        if text.startswith("+"):
            return int(first_ns + float(text[1:]) * 1e9)
        if "T" in text or " " in text or text.count("-") >= 2:
            when = dt.datetime.fromisoformat(text)
        else:
            day = dt.datetime.fromtimestamp(first_ns / 1e9).date()
            when = dt.datetime.combine(day, dt.time.fromisoformat(text))
    except ValueError:
        raise ConfigError(f"{option} {text!r}: expected an ISO date and time (2026-12-24T14:02:00), a time of "
                          "day (14:02 or 14:02:30) or +SECONDS after the recording's start") from None
    return int(when.timestamp() * 1e9) if when.tzinfo else int(when.astimezone().timestamp() * 1e9)


def local_time(t_ns: int) -> str:
    """``2026-12-24T14:02:03.125`` (local time) of a host-clock time in ns."""
    import datetime as dt

    return dt.datetime.fromtimestamp(t_ns / 1e9).isoformat(timespec="milliseconds")
