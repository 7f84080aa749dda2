"""Output files that outlive a restart of the service writing them.

The stream recorder, the skeleton recorder and the rerun logger write files that grow for as
long as the appliance runs. A new start of the appliance replaces them (``on_start =
"replace"``, the default), but a restart *within* a run -- the supervisor restarting a
crashed service, or promoting its warm spare -- must continue the file, not wipe what the
run already recorded. The supervisor's run folder (``APPLIANCE_RUN_DIR``, one per
``appliance up``, removed at its end) tells the two apart: the first process of a service to
open a file leaves a marker there, and a later one finds it. ``on_start = "append"``
continues any existing file (units per service under systemd have no run folder; a studio
may keep one file across starts).

A continued file is first cut back to its last whole record: a process killed mid-write
leaves at most one partial record (or line), which is dropped. A file that is not of the
expected kind at all is moved aside (``<name>.unreadable-<unix time>``, logged), never
overwritten or appended to.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

#: values of the writers' ``on_start`` setting
ON_START = ("replace", "append")
ON_START_HELP = ('what a start does with an existing file: "replace" it (a restart of this service '
                 'within the same `appliance up` run continues it), or "append" to it always')


def _marker(section: str, path: Path) -> Path | None:
    folder = os.environ.get("APPLIANCE_RUN_DIR")
    if not folder:
        return None
    tag = hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:12]
    return Path(folder) / f"{section}.{tag}.started"


def continues(section: str, path: str | Path, on_start: str) -> bool:
    """Whether this process should continue ``path`` rather than replace it: always with
    ``on_start = "append"``; with "replace" only when an earlier process of ``section`` in
    this supervised run opened it (see the module doc). Marks the file as opened in this run."""
    if on_start not in ON_START:
        raise ValueError(f"on_start = {on_start!r}: expected one of {ON_START}")
    path = Path(path)
    marker = _marker(section, path)
    seen = marker is not None and marker.exists()
    if marker is not None and not seen:
        try:
            marker.write_text(str(path.resolve()))
        except OSError:
            pass  # the run folder is gone (the supervisor is stopping): nothing to continue
    return path.exists() and (on_start == "append" or seen)


def run_marker(section: str, path: str | Path) -> Path | None:
    """The marker file of ``path`` in this run (None outside a supervised run): writers may keep
    a little state there for the processes that continue the file (the rerun logger's
    recording id)."""
    return _marker(section, Path(path))


@dataclass
class Continued:
    """What continuing a file found: ``records`` whole records (lines) kept, ``dropped_bytes``
    of a partial last one cut off, ``moved_to`` where an unreadable file was put (else None)."""

    records: int = 0
    dropped_bytes: int = 0
    moved_to: Path | None = None


def move_aside(path: Path) -> Path:
    """Rename ``path`` to ``<name>.unreadable-<unix time>`` (a free name) and return it."""
    stamp = int(time.time())
    k = 0
    while True:
        dest = path.with_name(f"{path.name}.unreadable-{stamp}" + (f"-{k}" if k else ""))
        if not dest.exists():
            path.rename(dest)
            return dest
        k += 1


def cut_to(path: Path, size: int) -> int:
    """Truncate ``path`` to ``size`` bytes; returns the bytes cut off."""
    total = path.stat().st_size
    if total > size:
        with path.open("r+b") as fh:
            fh.truncate(size)
    return total - size
