"""Where a service's CPU time goes: ``APPLIANCE_PROFILE=DIR`` (a developer's switch).

With the environment variable set (``appliance up`` passes it to every child), each service
process profiles (cProfile) its main thread -- the handlers -- and every bus callback thread
-- checks and decoding, frame-ring reads -- and at exit writes one file per thread,
``DIR/<section>-<pid>-<thread>.prof``. Read them with ``python -m pstats FILE`` or together::

    python -c "import pstats,glob; s=pstats.Stats(*glob.glob('DIR/fitting-*.prof')); s.sort_stats('tottime').print_stats(25)"

Profiling slows a service down (~1.5-2x in pure-Python code); compare shares, not times.
Unset (the default), nothing is profiled and the hooks cost one attribute read.
"""

from __future__ import annotations

import cProfile
import os
import threading
from pathlib import Path

ENV = "APPLIANCE_PROFILE"

_local = threading.local()
_profiles: list[tuple[str, cProfile.Profile]] = []
_lock = threading.Lock()


def enabled() -> bool:
    return bool(os.environ.get(ENV))


def profile_this_thread() -> None:
    """Start profiling the calling thread (once per thread; a no-op when not enabled)."""
    if getattr(_local, "on", False) or not enabled():
        return
    _local.on = True
    prof = cProfile.Profile()
    with _lock:
        _profiles.append((threading.current_thread().name or str(threading.get_ident()), prof))
    prof.enable()


def dump(section: str) -> list[Path]:
    """Write every thread's profile to the folder named by the environment; returns the files."""
    folder = os.environ.get(ENV)
    if not folder:
        return []
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    with _lock:
        profiles = list(_profiles)
    for i, (name, prof) in enumerate(profiles):
        prof.disable()
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)[:40]
        path = out / f"{section}-{os.getpid()}-{i}{'-' + safe if safe else ''}.prof"
        prof.dump_stats(str(path))
        files.append(path)
    return files
