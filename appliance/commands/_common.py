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
