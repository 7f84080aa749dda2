"""msgpack codec for bus messages, with a schema version per type and validation on decode.

Wire format: one msgpack map ``{"type": str, "v": int, "body": map}``. Inside ``body``, a
numpy array is the map ``{"__nd__": [dtype, shape, data]}`` with ``dtype`` a numpy dtype
string (little-endian, e.g. ``"<f4"``, ``"|u1"``), ``shape`` a list of ints and ``data`` the
raw C-order bytes; numpy scalars become plain numbers. Any msgpack implementation can read it.

Usage (generic for every registered type, see appliance.bus.schemas)::

    data = encode("skeletons", {"frame": 3, "timestamp_ns": t, "people": [...]})
    body = decode(data, "skeletons")        # dict; arrays come back read-only
    type_name, body = decode_any(data)      # when a key carries several types

Big messages whose body ends with an array stored as the message's last bytes (camera frames
from the grabbers) decode without copying that array (a read-only view into the payload).

``encode`` validates too (a bug in a publisher fails loudly there). ``decode`` raises
:class:`MessageError` (naming the type and field) for truncated or non-msgpack bytes, the wrong
type or schema version, a bad array header (dtype not allowed, byte count not matching the
shape) and any schema violation. Services count those as *rejected* and keep running.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from appliance.bus.schemas import MessageError, get

ND_KEY = "__nd__"
#: dtypes allowed on the wire (no objects, no big-endian)
ALLOWED_DTYPES = {
    np.dtype(d).str
    for d in ("bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float16", "float32", "float64")
}


#: wire dtype string -> dtype, and back (little-endian or byte-order-free dtypes only)
_DTYPES = {d: np.dtype(d) for d in ALLOWED_DTYPES}
_WIRE_STR = {dt: d for d, dt in _DTYPES.items()}


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        arr = obj
        wire = _WIRE_STR.get(arr.dtype)
        if wire is None:  # big-endian (normalised) or not allowed
            if arr.dtype.byteorder == ">":
                arr = arr.astype(arr.dtype.newbyteorder("<"))
            wire = _WIRE_STR.get(arr.dtype)
            if wire is None:
                raise TypeError(f"array dtype {arr.dtype} cannot go on the bus")
        return {ND_KEY: [wire, list(arr.shape), arr.tobytes()]}  # tobytes: C order
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


class _BadArray(Exception):
    pass


def _object_hook(obj: dict):
    if ND_KEY in obj:
        spec = obj[ND_KEY]
        if len(obj) != 1 or type(spec) is not list or len(spec) != 3:
            raise _BadArray("array header must be [dtype, shape, data]")
        dtype, shape, data = spec
        dt = _DTYPES.get(dtype) if type(dtype) is str else None
        if dt is None:
            raise _BadArray(f"array dtype {dtype!r} not allowed")
        if type(shape) is not list:
            raise _BadArray(f"array shape {shape!r} is not a list of non-negative ints")
        want = dt.itemsize
        for s in shape:
            if type(s) is not int or s < 0:
                raise _BadArray(f"array shape {shape!r} is not a list of non-negative ints")
            want *= s
        if type(data) is not bytes:
            raise _BadArray("array data is not bytes")
        if len(data) != want:
            raise _BadArray(f"array of {dtype} {tuple(shape)} needs {want} bytes, got {len(data)}")
        return np.ndarray(shape, dt, data)  # read-only: a view of the message's bytes
    return obj


def encode(type_name: str, body: dict) -> bytes:
    """Validate ``body`` against the registered type and pack it (see module docstring)."""
    mt = get(type_name)
    mt.validate(body)
    try:
        return msgpack.packb({"type": mt.name, "v": mt.version, "body": body}, default=_default, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise MessageError(type_name, "", f"cannot encode: {exc}") from None


def _unpack(data: bytes | bytearray | memoryview, expected: str) -> dict:
    try:
        env = msgpack.unpackb(bytes(data), object_hook=_object_hook, raw=False, strict_map_key=True)
    except _BadArray as exc:
        raise MessageError(expected, "", str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - msgpack raises several types for bad input
        raise MessageError(expected, "", f"truncated or not msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(env, dict) or not {"type", "v", "body"} <= set(env):
        raise MessageError(expected, "", "not a message envelope {type, v, body}")
    return env


def decode_any(data: bytes | bytearray | memoryview) -> tuple[str, dict]:
    """Decode a message of any registered type; returns ``(type_name, body)``."""
    env = _unpack(data, "?")
    name = env["type"]
    if not isinstance(name, str):
        raise MessageError("?", "type", f"not a string: {name!r}")
    return name, _check(env, get(name))


#: messages at least this big are first tried for the tail-array layout (no copy of the array)
TAIL_ARRAY_MIN_BYTES = 1 << 16


def _tail_array(data, mt):
    """The body of a message whose body's last field is an array stored as the message's last
    bytes (bin32; camera frames as grabbers pack them), with that array a read-only view into
    ``data`` instead of a copy; None for any other layout (the caller unpacks normally)."""
    try:
        up = msgpack.Unpacker(raw=False, strict_map_key=True)
        up.feed(memoryview(data)[: min(len(data), 4096)])
        if (up.read_map_header() != 3 or up.unpack() != "type" or up.unpack() != mt.name or up.unpack() != "v"
                or up.unpack() != mt.version or up.unpack() != "body"):
            return None
        n = up.read_map_header()
        body = {}
        for i in range(n):
            key = up.unpack()
            if i < n - 1:
                body[key] = up.unpack()
                continue
            if up.read_map_header() != 1 or up.unpack() != ND_KEY or up.read_array_header() != 3:
                return None
            dtype, shape = up.unpack(), up.unpack()
            at = up.tell()
            dt = _DTYPES.get(dtype) if type(dtype) is str else None
            if (dt is None or data[at] != 0xC6 or type(shape) is not list
                    or not all(type(v) is int and v >= 0 for v in shape)):
                return None
            size = int.from_bytes(data[at + 1 : at + 5], "big")
            if at + 5 + size != len(data) or size != dt.itemsize * math.prod(shape):
                return None
            body[key] = np.frombuffer(data, dt, offset=at + 5, count=math.prod(shape)).reshape(shape)
            return body
    except Exception:  # noqa: BLE001 - not this layout, or corrupt: the normal path decides
        return None
    return None


def decode(data: bytes | bytearray | memoryview, expected_type: str) -> dict:
    """Decode and validate a message that must be of ``expected_type``; returns its body."""
    mt = get(expected_type)
    if len(data) >= TAIL_ARRAY_MIN_BYTES and isinstance(data, bytes):
        body = _tail_array(data, mt)
        if body is not None:
            mt.validate(body)
            return body
    env = _unpack(data, expected_type)
    if env["type"] != mt.name:
        raise MessageError(expected_type, "type", f"got a {env['type']!r} message")
    return _check(env, mt)


def _check(env: dict, mt) -> dict:
    if env["v"] != mt.version:
        raise MessageError(mt.name, "v", f"schema version {env['v']!r}, this build reads version {mt.version}")
    body = env["body"]
    mt.validate(body)
    return body
