"""msgpack codec for bus messages, with a schema version per type and validation on decode.

Wire format: one msgpack map ``{"type": str, "v": int, "body": map}``. Inside ``body``, a
numpy array is the map ``{"__nd__": [dtype, shape, data]}`` with ``dtype`` a numpy dtype
string (little-endian, e.g. ``"<f4"``, ``"|u1"``), ``shape`` a list of ints and ``data`` the
raw C-order bytes; numpy scalars become plain numbers. Any msgpack implementation can read it.

Usage (generic for every registered type, see appliance.bus.schemas)::

    data = encode("skeletons", {"frame": 3, "timestamp_ns": t, "people": [...]})
    body = decode(data, "skeletons")        # dict; arrays come back read-only
    type_name, body = decode_any(data)      # when a key carries several types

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


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        arr = obj
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        arr = np.ascontiguousarray(arr)
        if arr.dtype.str not in ALLOWED_DTYPES:
            raise TypeError(f"array dtype {arr.dtype} cannot go on the bus")
        return {ND_KEY: [arr.dtype.str, list(arr.shape), arr.tobytes()]}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


class _BadArray(Exception):
    pass


_DTYPES = {d: np.dtype(d) for d in ALLOWED_DTYPES}


def _object_hook(obj: dict):
    if ND_KEY in obj:
        spec = obj[ND_KEY]
        if len(obj) != 1 or type(spec) is not list or len(spec) != 3:
            raise _BadArray("array header must be [dtype, shape, data]")
        dtype, shape, data = spec
        dt = _DTYPES.get(dtype) if type(dtype) is str else None
        if dt is None:
            raise _BadArray(f"array dtype {dtype!r} not allowed")
        if type(shape) is not list or not all(type(s) is int and s >= 0 for s in shape):
            raise _BadArray(f"array shape {shape!r} is not a list of non-negative ints")
        if type(data) is not bytes:
            raise _BadArray("array data is not bytes")
        want = dt.itemsize * math.prod(shape)
        if len(data) != want:
            raise _BadArray(f"array of {dtype} {tuple(shape)} needs {want} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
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


def decode(data: bytes | bytearray | memoryview, expected_type: str) -> dict:
    """Decode and validate a message that must be of ``expected_type``; returns its body."""
    mt = get(expected_type)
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
