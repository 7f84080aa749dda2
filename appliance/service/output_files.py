"""Output files that grow for as long as the appliance runs: restarts, segments, disk bounds.

The stream recorder, the skeleton recorder and the rerun logger write files that grow for as
long as the appliance runs (the default studio: about 0.7, 0.05 and 0.25 MB/s). Each writer
owns one :class:`GrowingFile`, with these settings (:data:`OUTPUT_SETTINGS`):

- ``on_start``: a new start of the appliance replaces the file and its segments (``"replace"``,
  the default), but a restart *within* a run -- the supervisor restarting a crashed service, or
  promoting its warm spare -- continues the file instead of wiping what the run already
  recorded. The supervisor's run folder (``APPLIANCE_RUN_DIR``, one per ``appliance up``,
  removed at its end) tells the two apart: the first process of a service to open a file leaves
  a marker there, and a later one finds it. ``"append"`` continues an existing file at every
  start (units per service under systemd have no run folder; an always-on studio keeps its
  recording across reboots). A continued file is first cut back to its last whole record: a
  process killed mid-write leaves at most one partial record (or line), which is dropped. A
  file that is not of the writer's kind is moved aside (``<name>.unreadable-<unix time>``,
  logged), never overwritten or appended to.
- ``segment_mb``: past this size the file is closed as a numbered segment
  ``<stem>.<NNNNNN><suffix>`` (000001 the oldest) and a new file starts under the configured
  name, which always holds the newest data. Every segment is a complete file of its kind
  (readable, exportable, replayable on its own).
- ``keep_mb``: the oldest segments are deleted while the file and its segments together pass
  this size: a disk budget per writer.
- ``min_free_mb``: while the disk holding the file has less free space than this, the writer
  writes nothing (the messages are counted as ``dropped_disk`` in its heartbeat, a warning
  logged once) and goes on once there is room again: a full disk never takes the rest of the
  PC (logs, other writers, the OS) down with it.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import time
from pathlib import Path

from appliance.service.config import Setting

#: values of the writers' ``on_start`` setting
ON_START = ("replace", "append")

#: the settings every file writer declares (documented in the module doc)
OUTPUT_SETTINGS = (
    Setting("on_start", "replace", 'what a start does with an existing file: "replace" it and its segments (a '
            'restart of this service within the same `appliance up` run continues it), or "append" to it always',
            choices=ON_START),
    Setting("segment_mb", 0.0, "close the file as a numbered segment <stem>.<NNNNNN><suffix> once it passes this "
            "size and start a new one under the same name (0: one file)", min=0.0),
    Setting("keep_mb", 0.0, "delete the oldest segments while the file and its segments pass this size "
            "(0: keep all)", min=0.0),
    Setting("min_free_mb", 500.0, "write nothing while the disk holding the file has less free space than this "
            "(counted as dropped_disk; goes on once there is room)", min=0.0),
)

#: how often (seconds) a writer looks at its file's size and the disk's free space
CHECK_EVERY_S = 1.0


def run_marker(section: str, path: str | Path) -> Path | None:
    """The marker of ``path`` in this supervised run's folder (None outside one): its existence
    says an earlier process of ``section`` opened the file in this run; writers may keep a
    little state beside it for the processes that continue the file (the rerun logger's
    recording id)."""
    folder = os.environ.get("APPLIANCE_RUN_DIR")
    if not folder:
        return None
    tag = hashlib.sha1(str(Path(path).resolve()).encode()).hexdigest()[:12]
    return Path(folder) / f"{section}.{tag}.started"


def continues(section: str, path: str | Path, on_start: str) -> bool:
    """Whether this process should continue ``path`` rather than replace it: always with
    ``on_start = "append"``; with "replace" only when an earlier process of ``section`` in
    this supervised run opened it (see the module doc). Marks the file as opened in this run."""
    if on_start not in ON_START:
        raise ValueError(f"on_start = {on_start!r}: expected one of {ON_START}")
    path = Path(path)
    marker = run_marker(section, path)
    seen = marker is not None and marker.exists()
    if marker is not None and not seen:
        try:
            marker.write_text(str(path.resolve()))
        except OSError:
            pass  # the run folder is gone (the supervisor is stopping): nothing to continue
    return path.exists() and (on_start == "append" or seen)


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


def segments_of(path: str | Path) -> list[Path]:
    """The closed segments ``<stem>.<NNNNNN><suffix>`` of ``path``, oldest first (without
    ``path`` itself, the newest part)."""
    path = Path(path)
    pattern = re.compile(re.escape(path.stem) + r"\.(\d{6})" + re.escape(path.suffix) + "$")
    found = []
    for p in path.parent.glob(f"{path.stem}.*{path.suffix}"):
        m = pattern.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


class GrowingFile:
    """One writer's output file ``path``, its numbered segments and its disk bounds.

    The writer opens and writes the file itself; this object says what to do: :meth:`start`
    (continue or replace), :meth:`writable` before a write (False while the disk is short of
    ``min_free_mb``), :meth:`due` after one (True: close the file, call :meth:`rotate`, open
    a new one). Sizes in megabytes of 10^6 bytes.
    """

    def __init__(self, section: str, path: str | Path, settings, log):
        self.section = section
        self.path = Path(path)
        self.on_start = settings.get("on_start")
        self.segment_bytes = int(settings.get("segment_mb") * 1e6)
        self.keep_bytes = int(settings.get("keep_mb") * 1e6)
        self.min_free_bytes = int(settings.get("min_free_mb") * 1e6)
        self.log = log
        self.dropped_disk = 0
        self.deleted = 0
        self._paused = False
        self._next_check = 0.0
        self._next_keep = 0.0

    def segments(self) -> list[Path]:
        """The closed segments, oldest first."""
        return segments_of(self.path)

    def start(self) -> bool:
        """Decide at a process's start: True to continue the existing file; False to write a new
        one (with ``on_start = "replace"`` at a new run, the earlier run's segments are deleted)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if continues(self.section, self.path, self.on_start):
            return True
        if self.on_start == "replace":
            for p in self.segments():
                p.unlink(missing_ok=True)
        return False

    def resume(self, whole_end) -> int | None:
        """At a process's start (:meth:`start`): the byte size to continue the file from, or
        None to write a new one. ``whole_end(path)`` gives the offset after the file's last
        whole record (raising DataFormatError or OSError when it is not of the writer's kind:
        the file is then moved aside, logged, and None returned); a partial record after it is
        cut off."""
        from appliance.errors import DataFormatError

        if not self.start():
            return None
        try:
            end = whole_end(self.path)
        except (DataFormatError, OSError) as exc:
            moved = move_aside(self.path)
            self.log.warning("%s: not readable as this writer's file (%s): moved to %s, starting a new one",
                             self.path, exc, moved.name)
            return None
        cut = cut_to(self.path, end)
        self.log.info("continuing %s%s", self.path, f" (a partial last record of {cut} bytes dropped)" if cut else "")
        return end

    def rotate(self) -> Path | None:
        """Close-time step of :meth:`due`: the file becomes the next segment (the caller has
        closed it, or its writer keeps writing to the renamed file until it reopens); the
        oldest segments past ``keep_mb`` are deleted. Returns the segment's path."""
        if not self.path.exists():
            return None
        segs = self.segments()
        n = int(segs[-1].name[len(self.path.stem) + 1:][:6]) + 1 if segs else 1
        dest = self.path.with_name(f"{self.path.stem}.{n:06d}{self.path.suffix}")
        self.path.rename(dest)
        self.log.info("%s: segment %s closed (%.1f MB)", self.path, dest.name, dest.stat().st_size / 1e6)
        self._enforce_keep(current=0)
        return dest

    def _enforce_keep(self, current: int) -> None:
        if not self.keep_bytes:
            return
        segs = self.segments()
        sizes = [p.stat().st_size for p in segs]
        total = current + sum(sizes)
        for p, size in zip(segs, sizes):
            if total <= self.keep_bytes:
                break
            p.unlink(missing_ok=True)
            total -= size
            self.deleted += 1
            self.log.info("%s: deleted the oldest segment %s (keep_mb)", self.path, p.name)

    def writable(self) -> bool:
        """False while the disk is short of ``min_free_mb`` (checked once a second; each False
        is counted in ``dropped_disk``)."""
        now = time.monotonic()
        if now >= self._next_check:
            self._next_check = now + CHECK_EVERY_S
            try:
                free = shutil.disk_usage(self.path.parent).free
            except OSError:
                free = self.min_free_bytes  # cannot tell: do not stop writing on that alone
            short = free < self.min_free_bytes
            if short and not self._paused:
                self.log.warning("%s: %.0f MB free on its disk, under min_free_mb = %.0f: not writing until there "
                                 "is room", self.path, free / 1e6, self.min_free_bytes / 1e6)
            elif self._paused and not short:
                self.log.info("%s: room on the disk again (%.0f MB free): writing, %d messages were not written",
                              self.path, free / 1e6, self.dropped_disk)
            self._paused = short
        if self._paused:
            self.dropped_disk += 1
        return not self._paused

    def due(self, size: int) -> bool:
        """After a write, with the file's ``size`` in bytes: True when it is time to close it as a
        segment. Also deletes old segments past ``keep_mb`` (checked once a second at most)."""
        if self.segment_bytes and size >= self.segment_bytes:
            return True
        if self.keep_bytes and time.monotonic() >= self._next_keep:
            self._next_keep = time.monotonic() + CHECK_EVERY_S
            self._enforce_keep(current=size)
        return False

    def status(self) -> dict:
        """For the heartbeat: the file, its segments and the messages not written for lack of disk."""
        return {"file": str(self.path), "segments": len(self.segments()), "deleted_segments": self.deleted,
                "paused": self._paused, "dropped_disk": self.dropped_disk}
