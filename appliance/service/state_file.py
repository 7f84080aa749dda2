"""A service's small persistent state: one ``.npz`` file written atomically.

Used by the association service so that a restarted process resumes its tracks (and never
hands a track id out twice), by the fitting service (its tracks' shapes, offsets and last
poses) and by the VMC bridge (whom it follows). Under the supervisor the file lives in the
run's folder (``APPLIANCE_RUN_DIR``, removed when ``appliance up`` ends), so it survives
service restarts but not a new start of the appliance; a service may name its own file.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from appliance.errors import DataFormatError


def default_path(section: str, name: str = "state") -> Path | None:
    """``<run dir>/<section>.<name>.npz`` under the supervisor, else None (no persistence)."""
    folder = os.environ.get("APPLIANCE_RUN_DIR")
    return Path(folder) / f"{section}.{name}.npz" if folder else None


def state_path(setting: str, section: str, mode: str) -> Path | None:
    """Where a service's ``state_file`` setting puts its state: ``"none"`` -> None (never
    saved), a path -> that file, ``""`` -> :func:`default_path` in live mode, else None."""
    if setting == "none":
        return None
    if setting:
        return Path(setting)
    return default_path(section) if mode == "live" else None


def save_state(path: str | Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write ``arrays`` and the JSON-able ``meta`` (plus ``saved_at``, seconds since the epoch)
    to ``path`` atomically (a reader never sees half a file)."""
    path = Path(path)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, __meta__=np.frombuffer(json.dumps(dict(meta, saved_at=time.time())).encode(), np.uint8),
                 **arrays)
    os.replace(tmp, path)


def load_state(path: str | Path, max_age_s: float) -> tuple[dict[str, np.ndarray], dict] | None:
    """``(arrays, meta)`` from ``path``, or None when there is none or it is older than
    ``max_age_s``. A file that cannot be read raises DataFormatError naming it."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "__meta__"}
            meta = json.loads(bytes(z["__meta__"]).decode())
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise DataFormatError(f"{path}: unreadable state file ({exc})") from None
    if not isinstance(meta, dict) or time.time() - float(meta.get("saved_at", 0)) > max_age_s:
        return None
    return arrays, meta


def resume_state(path: str | Path | None, max_age_s: float, log) -> tuple[dict[str, np.ndarray], dict] | None:
    """:func:`load_state` for a service going on the bus: None without a path; a file that
    cannot be read is logged (naming it and why), moved aside as ``<name>.unreadable-<unix
    time>`` and the service starts afresh -- it never fails to start (and restart) on it."""
    if path is None:
        return None
    try:
        return load_state(path, max_age_s)
    except DataFormatError as exc:
        from appliance.service.output_files import move_aside

        try:
            kept = move_aside(Path(path))
        except OSError:
            kept = None
        log.error("%s; starting afresh%s", exc, f" (the file is kept as {kept})" if kept else "")
        return None
