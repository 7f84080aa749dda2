"""The ``appliance`` console script.

Each module in :mod:`appliance.commands` adds its subcommands through
``register(subparsers, groups)``; ``groups`` holds the sub-subparsers of the
``eval`` and ``bench`` command groups (``appliance eval shelf``,
``appliance bench association``). A command's handler is stored as ``func`` and
returns the process exit code.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import appliance.commands as _commands
from appliance.errors import ApplianceError

GROUPS = {
    "eval": "evaluate outputs against ground truth (prints figures; --json for one JSON line)",
    "bench": "benchmarks (prints figures; --json for one JSON line)",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="appliance", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups = {}
    for name, help_text in GROUPS.items():
        gp = sub.add_parser(name, help=help_text)
        groups[name] = gp.add_subparsers(dest=f"{name}_target", metavar="TARGET")
        gp.set_defaults(func=lambda args, _gp=gp: (_gp.print_help(), 2)[1])
    for info in sorted(pkgutil.iter_modules(_commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"appliance.commands.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub, groups)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ApplianceError as exc:
        print(f"appliance: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except IsADirectoryError as exc:
        print(f"appliance: error: {exc.filename}: is a folder, expected a file", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader went away (`appliance ... | head`): stop quietly, as Unix tools do
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
