"""The message bus: Zenoh sessions (session.py), key expressions (keys.py), message schemas
(schemas.py), the msgpack codec (codec.py) and library<->message conversions (convert.py).

Library stages never import this package; services (services/*.py) do.
"""

from appliance.bus.codec import decode, decode_any, encode
from appliance.bus.schemas import REGISTRY, MessageError, MessageType
from appliance.bus.session import BusSettings, free_local_port, open_session

__all__ = [
    "decode",
    "decode_any",
    "encode",
    "REGISTRY",
    "MessageError",
    "MessageType",
    "BusSettings",
    "free_local_port",
    "open_session",
]
