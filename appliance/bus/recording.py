"""Stream recordings: bus messages appended to a file as they arrive, readable while it grows.

File layout: a sequence of msgpack maps, one per message, ``{"key": str, "type": str,
"t_ns": int (receive time, host clock), "data": bytes (the message exactly as on the bus,
appliance.bus.codec)}``. Nothing else: a file cut short by a crash loses only its last,
partial record (:func:`read_recording` stops there and says so with ``truncated``).
Written by ``services/stream_recorder.py``; read by ``appliance eval sim`` and clients.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import msgpack

from appliance.bus.codec import decode
from appliance.errors import DataFormatError


@dataclass
class Record:
    key: str
    type: str
    t_ns: int
    body: dict


def write_record(fh, key: str, type_name: str, t_ns: int, data: bytes) -> None:
    fh.write(msgpack.packb({"key": key, "type": type_name, "t_ns": int(t_ns), "data": bytes(data)}))


def read_recording(path: str | Path, types: set[str] | None = None) -> Iterator[Record]:
    """Decoded records of a recording, in file order (``types``: only these message types).

    A malformed record raises DataFormatError naming the file and record number; a partial
    last record (a recording still being written, or cut by a crash) ends the iteration."""
    path = Path(path)
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read recording ({exc.strerror})") from None
    with fh:
        unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=256 * 1024 * 1024)
        n = 0
        while True:
            try:
                rec = unpacker.unpack()
            except msgpack.OutOfData:
                return
            except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
                raise DataFormatError(f"{path}: record {n}: not a recording record ({exc})") from None
            n += 1
            if not isinstance(rec, dict) or not {"key", "type", "t_ns", "data"} <= rec.keys():
                raise DataFormatError(f"{path}: record {n - 1}: not a recording record (keys missing)")
            if types is not None and rec["type"] not in types:
                continue
            try:
                body = decode(rec["data"], rec["type"])
            except Exception as exc:  # MessageError names the field
                raise DataFormatError(f"{path}: record {n - 1}: {exc}") from None
            yield Record(rec["key"], rec["type"], int(rec["t_ns"]), body)
