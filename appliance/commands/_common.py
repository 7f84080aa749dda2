"""Helpers shared by commands: JSON figure output."""

from __future__ import annotations

import json


def print_figures(figures: dict, as_json: bool, title: str | None = None) -> None:
    """Print ``figures``; with ``as_json`` the last line is one JSON object with them."""
    if as_json:
        print(json.dumps(figures, sort_keys=False))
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
