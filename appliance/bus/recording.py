"""Stream recordings: bus messages appended to a file as they arrive, readable while it grows.

File layout: a sequence of msgpack maps, one per message, ``{"key": str, "type": str,
"t_ns": int (receive time, host clock), "data": bytes (the message exactly as on the bus,
appliance.bus.codec)}``. Nothing else: a file cut short by a crash loses only its last,
partial record (:func:`read_recording` stops there and says so with ``truncated``).
Written by ``services/stream_recorder.py``; read by ``appliance eval sim``, ``appliance export``,
``appliance replay --recording`` (appliance.bus.replay) and clients. A recording cut into
segments (``segment_mb``: ``<stem>.000001.msgpack`` ..., the newest under the configured name)
reads as one through :func:`read_recordings`, which also cuts a capture-time window.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import msgpack

from appliance.bus import keys
from appliance.bus.codec import decode
from appliance.errors import DataFormatError

#: stream name (config files) -> (key function of the rig, message type) of the streams a
#: recording may hold
STREAMS = {
    "skeletons": (keys.skeletons, "skeletons"),
    "hand_associations": (keys.hand_associations, "hand_associations"),
    "face_associations": (keys.face_associations, "face_associations"),
    "smplx": (keys.smplx, "smplx"),
    "body_detections": (keys.body_detections, "body_detections"),
    "calibration": (keys.calibration, "calibration"),
}


@dataclass
class Record:
    key: str
    type: str
    t_ns: int
    body: dict


@dataclass
class ReadStatus:
    """What :func:`read_recording` found, filled as it reads: ``records`` complete records read
    (all types), ``partial_bytes`` bytes of an incomplete last record (0: the file ends on a
    record boundary; > 0: a recording still being written, or one cut by a crash)."""

    records: int = 0
    partial_bytes: int = 0


def write_record(fh, key: str, type_name: str, t_ns: int, data: bytes) -> None:
    fh.write(msgpack.packb({"key": key, "type": type_name, "t_ns": int(t_ns), "data": bytes(data)}))


def _raw_records(path: Path, fh):
    """``(index, record map, end offset)`` of each whole record of an open recording file,
    validated as a record (keys) but not decoded; stops at a partial last record. Raises
    DataFormatError naming the file and record."""
    unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=256 * 1024 * 1024)
    n = 0
    while True:
        try:
            rec = unpacker.unpack()
        except msgpack.OutOfData:
            return
        except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
            raise DataFormatError(f"{path}: record {n}: not a recording record ({exc})") from None
        if not isinstance(rec, dict) or not {"key", "type", "t_ns", "data"} <= rec.keys():
            raise DataFormatError(f"{path}: record {n}: not a recording record (keys missing)")
        yield n, rec, unpacker.tell()
        n += 1


def read_recording(path: str | Path, types: set[str] | None = None, status: ReadStatus | None = None) -> Iterator[Record]:
    """Decoded records of a recording, in file order (``types``: only these message types).

    A malformed record raises DataFormatError naming the file and record number; a partial
    last record (a recording still being written, or cut by a crash) ends the iteration
    (``status``, if given, says how many bytes were left over)."""
    path = Path(path)
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read recording ({exc.strerror})") from None
    with fh:
        end = 0
        for n, rec, end in _raw_records(path, fh):
            if status is not None:
                status.records = n + 1
            if types is not None and rec["type"] not in types:
                continue
            try:
                body = decode(rec["data"], rec["type"])
            except Exception as exc:  # MessageError names the field
                raise DataFormatError(f"{path}: record {n}: {exc}") from None
            yield Record(rec["key"], rec["type"], int(rec["t_ns"]), body)
        if status is not None:
            status.partial_bytes = max(0, os.fstat(fh.fileno()).st_size - end)


def whole_records(path: str | Path) -> tuple[int, int]:
    """``(records, end)`` of a recording file: how many whole records it holds and the byte
    offset where the last one ends (less than the file's size when a partial record follows:
    a write cut by a crash). The records' messages are not decoded. Raises DataFormatError
    naming the file and record when it is not a recording."""
    path = Path(path)
    n, end = 0, 0
    with path.open("rb") as fh:
        for k, _, end in _raw_records(path, fh):
            n = k + 1
    return n, end


#: receive time (``t_ns``) can trail a record's capture time by this much (ns): a file is
#: skipped only when it lies wholly this far outside a time window
WINDOW_SLACK_NS = 10_000_000_000


def _first_t_ns(path: Path) -> int | None:
    """Receive time of a recording file's first whole record (None: it holds none)."""
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read recording ({exc.strerror})") from None
    with fh:
        for _, rec, _ in _raw_records(path, fh):
            return int(rec["t_ns"])
    return None


def _ordered(paths) -> list[tuple[int | None, Path]]:
    """``(first record's receive time, path)`` of each file, in recording order (see
    :func:`recording_files`)."""
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    if not paths:
        raise DataFormatError("no recording files given")
    firsts = []
    for p in dict.fromkeys(paths):
        if not p.is_file():
            raise DataFormatError(f"{p}: no such recording file" if not p.exists() else f"{p}: not a file")
        firsts.append((_first_t_ns(p), p))
    big = 1 << 62
    return sorted(firsts, key=lambda tp: (big if tp[0] is None else tp[0], str(tp[1])))


def recording_files(paths) -> list[Path]:
    """The recording files ``paths`` (one path or several: a writer's segments, e.g. a shell
    glob ``out/studio_live*.msgpack``) in the order they were written: by the receive time of
    each one's first record, whatever order they were given in. A file holding no whole record
    yet comes last. Raises DataFormatError naming a file that is missing or not a recording."""
    return [p for _, p in _ordered(paths)]


def read_recordings(paths, types: set[str] | None = None, since_ns: int | None = None,
                    until_ns: int | None = None, status: ReadStatus | None = None) -> Iterator[Record]:
    """:func:`read_recording` over several files in the order they were written
    (:func:`recording_files`), only records whose capture time (the message's
    ``timestamp_ns``; a calibration: its receive time) lies in ``[since_ns, until_ns]`` (ns,
    host clock; None: open). Files wholly outside the window are not read, and reading stops
    after it. ``status``: of the last file read (its partial last record)."""
    ordered = _ordered(paths)
    firsts = [t for t, _ in ordered]
    for i, (_, path) in enumerate(ordered):
        nxt = firsts[i + 1] if i + 1 < len(firsts) else None
        if since_ns is not None and nxt is not None and nxt < since_ns - WINDOW_SLACK_NS:
            continue                       # the next file started before the window: all of this one is older
        if until_ns is not None and firsts[i] is not None and firsts[i] > until_ns + WINDOW_SLACK_NS:
            return
        st = ReadStatus()
        for rec in read_recording(path, types, st):
            if until_ns is not None and rec.t_ns > until_ns + WINDOW_SLACK_NS:
                break
            t = int(rec.body.get("timestamp_ns", rec.t_ns))
            if (since_ns is None or t >= since_ns) and (until_ns is None or t <= until_ns):
                yield rec
        if status is not None:
            status.records, status.partial_bytes = st.records, st.partial_bytes
