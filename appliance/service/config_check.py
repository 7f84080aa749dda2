"""Check a whole appliance config before any process starts, and keep the settings docs.

:func:`check_config` walks every table -- the top-level keys, ``[bus]``, ``[supervisor]``,
each ``[services.<name>]`` against its service class's declared settings (the common ones
and its ``SETTINGS``, appliance.service.config.Setting) and the library tables
(``LIBRARY_TABLES``, e.g. ``[association]``) -- and raises one ConfigError listing every
problem: unknown keys with a "did you mean", wrong types, values out of range, a module that
does not exist, ``eos_from`` / ``wait_for`` naming no service. ``appliance up`` (the
supervisor) runs it first, so a typo stops the start-up in about a second.

The docstring of each service module holds a ``Settings ([services.<name>]...):`` block
generated from its declarations (:func:`settings_block`); ``appliance services --write-docs``
rewrites the blocks, ``appliance services --doc NAME`` prints one, and a test checks that
every module's block is in step with its declarations.
"""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

from appliance.errors import ApplianceError, ConfigError
from appliance.service.config import LIBRARY_TABLES, Setting, check_table, did_you_mean, settings_doc

REPO = Path(__file__).resolve().parents[2]
SERVICES_DIR = REPO / "services"
TOP_LEVEL = {"mode", "bus", "supervisor", "services", "rig"}  # rig: [[rig.cameras]], checked by load_config


def service_modules() -> list[str]:
    """Names of the service modules (services/<name>.py)."""
    return sorted(p.stem for p in SERVICES_DIR.glob("*.py") if not p.name.startswith("_"))


def service_class(module: str):
    """The Service subclass defined in ``services.<module>``."""
    from appliance.service.base import Service

    mod = importlib.import_module(f"services.{module}")
    found = [c for _, c in inspect.getmembers(mod, inspect.isclass)
             if issubclass(c, Service) and c is not Service and c.__module__ == mod.__name__]
    if not found:
        raise ConfigError(f"services/{module}.py defines no Service subclass")
    return found[0]


def _resolve(spec: str):
    module, _, attr = spec.partition(":")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def check_config(cfg: dict, path: str = "config", services_too: bool = True) -> None:
    """Raise one ConfigError (naming ``path``) listing every problem of ``cfg``.

    ``services_too = False``: only the quick part (top level, ``[bus]``, ``[supervisor]``,
    service modules that exist), without importing the service modules and library
    packages to check the services' own settings and the library tables (:func:`check_services`)."""
    from appliance.bus.session import BusSettings

    problems: list[str] = []

    def attempt(fn, *args):
        try:
            return fn(*args)
        except ApplianceError as exc:
            problems.append(str(exc))
        except Exception as exc:  # noqa: BLE001 - a checker that trips over a value: report it
            problems.append(f"{type(exc).__name__}: {exc}")
        return None

    known_top = TOP_LEVEL | set(LIBRARY_TABLES)
    for key in sorted(set(cfg) - known_top, key=str):
        problems.append(f"unknown top-level key {key!r}{did_you_mean(key, known_top)} "
                        f"(known: {', '.join(sorted(known_top))}; a new library table goes into "
                        "appliance.service.config.LIBRARY_TABLES)")
    mode = cfg.get("mode", "live")
    if mode not in ("live", "replay"):
        problems.append(f"mode = {mode!r}: expected 'live' or 'replay'")
    attempt(BusSettings.from_dict, cfg.get("bus", {}))
    from appliance.service.supervisor import SUPERVISOR_SETTINGS

    attempt(check_table, cfg.get("supervisor", {}), SUPERVISOR_SETTINGS, "supervisor")
    services = cfg.get("services", {})
    if not isinstance(services, dict):
        problems.append("[services] must be a table of service tables")
        services = {}
    for name, table in services.items():
        attempt(_check_service_table, cfg, name, table)
    if services_too:
        for name, table in services.items():
            attempt(_check_service, cfg, name, table)
    src = (cfg.get("bus") or {}).get("calibration_from") if isinstance(cfg.get("bus"), dict) else None
    if src and src not in services:
        problems.append(f"[bus] calibration_from = {src!r}: no such service{did_you_mean(src, services)}")
    if services_too:
        for name, spec in LIBRARY_TABLES.items():
            if name in cfg:
                attempt(lambda: _resolve(spec)(cfg[name]))
    if problems:
        raise ConfigError(f"{path}: {len(problems)} problem(s):\n  " + "\n  ".join(problems))


def check_services(cfg: dict, path: str = "config") -> None:
    """The slow part of :func:`check_config`: every service table against its class's declared
    settings (imports each service module). ConfigError listing every problem."""
    problems = []
    for name, table in cfg.get("services", {}).items():
        try:
            _check_service(cfg, name, table)
        except ApplianceError as exc:
            problems.append(str(exc))
    for name, spec in LIBRARY_TABLES.items():
        if name in cfg:
            try:
                _resolve(spec)(cfg[name])
            except ApplianceError as exc:
                problems.append(str(exc))
    if problems:
        raise ConfigError(f"{path}: {len(problems)} problem(s):\n  " + "\n  ".join(problems))


def _check_service_table(cfg: dict, name: str, table) -> str:
    from appliance.bus.keys import check_name

    where = f"services.{name}"
    check_name(name, "service name")
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] is not a table")
    module = table.get("module") or name
    if not isinstance(module, str) or not (SERVICES_DIR / f"{module}.py").exists():
        raise ConfigError(f"[{where}] module {module!r}: no services/{module}.py"
                          f"{did_you_mean(module, service_modules())}")
    return module


def _check_service(cfg: dict, name: str, table) -> None:
    where = f"services.{name}"
    module = _check_service_table(cfg, name, table)
    cls = service_class(module)
    own = cls.declared_settings()
    checked = check_table(table, own, where, allow_unknown=cls.SETTINGS is None and not _declares_any(cls))
    services = cfg.get("services", {})
    for key in ("eos_from", "wait_for"):
        for other in checked.get(key) or ():
            if other not in services and other != "router":
                raise ConfigError(f"[{where}] {key}: no service {other!r}{did_you_mean(other, services)}")
    cls.check_settings(checked, where)


def _declares_any(cls) -> bool:
    return any(k.__dict__.get("SETTINGS") is not None for k in cls.__mro__)


# -- docs -------------------------------------------------------------------------------------
_HEADER = re.compile(r"^Settings \(.*\):\s*$")


def settings_block(declared) -> str:
    return settings_doc(declared, indent=4)


def doc_block(doc: str) -> tuple[int, int] | None:
    """(first, end) line indices of the generated block after the ``Settings (...):`` header."""
    lines = doc.split("\n")
    for i, line in enumerate(lines):
        if _HEADER.match(line):
            j = i + 1
            while j < len(lines) and lines[j].startswith("    "):
                j += 1
            return i + 1, j
    return None


def module_doc_target(module: str) -> tuple[Path, tuple[Setting, ...]]:
    cls = service_class(module)
    return SERVICES_DIR / f"{module}.py", tuple(s for s in cls.declared_settings() if s.name not in _COMMON_NAMES())


def _COMMON_NAMES() -> set[str]:
    from appliance.service.base import COMMON_SETTINGS

    return {s.name for s in COMMON_SETTINGS}


def doc_targets() -> list[tuple[Path, tuple[Setting, ...]]]:
    """Every (source file, declarations) whose docstring carries a generated settings block."""
    from appliance.bus.session import BUS_SETTINGS
    from appliance.service import base, supervisor

    out = [(Path(base.__file__), base.COMMON_SETTINGS),
           (Path(supervisor.__file__), supervisor.SUPERVISOR_SETTINGS),
           (REPO / "appliance" / "bus" / "session.py", BUS_SETTINGS)]
    for module in service_modules():
        out.append(module_doc_target(module))
    return out


def _docstring_span(text: str) -> tuple[int, int]:
    start = text.index('"""') + 3
    return start, text.index('"""', start)


def synced_source(text: str, declared) -> str | None:
    """``text`` (a module's source) with its docstring's settings block regenerated; None if
    the docstring has no ``Settings (...):`` header."""
    a, b = _docstring_span(text)
    doc = text[a:b]
    span = doc_block(doc)
    if span is None:
        return None
    lines = doc.split("\n")
    lines[span[0]:span[1]] = settings_block(declared).split("\n")
    return text[:a] + "\n".join(lines) + text[b:]


def stale_docs() -> list[str]:
    """Files whose settings block is missing or differs from their declarations."""
    out = []
    for path, declared in doc_targets():
        text = path.read_text()
        new = synced_source(text, declared)
        if new is None or new != text:
            out.append(str(path.relative_to(REPO)) + ("" if new is not None else " (no 'Settings (...):' header)"))
    return out


def write_docs() -> list[str]:
    """Regenerate every settings block; returns the files changed."""
    changed = []
    for path, declared in doc_targets():
        text = path.read_text()
        new = synced_source(text, declared)
        if new is not None and new != text:
            path.write_text(new)
            changed.append(str(path.relative_to(REPO)))
    return changed
