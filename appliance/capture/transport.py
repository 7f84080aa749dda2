"""How frames travel: raw through shared memory on one host, JPEG over TCP to another.

On one host, a grabber's raw frames (``transport = "raw"``, the default) of at least
appliance.service.base.SHM_MIN_BYTES go through shared memory when ``[bus] shm = true``: in
live mode a frame ring (appliance.bus.frame_ring: the bus carries a small ``frame_ref``), in
replay mode a Zenoh SHM buffer; the consumer copies the frame out of shared memory instead of
receiving the bytes through the router's TCP socket (about 2 ms instead of 11 ms for 12 MB here).
A consumer on another host (its router bridged to this one's over TCP) cannot reach a frame
ring: frames for it go with ``transport = "jpeg"`` (a tenth of the size, never through shared
memory: the ``camera_frame`` then has ``encoding = "jpeg"`` and ``image`` the JPEG file bytes,
decoded by appliance.capture.frame.to_rgb) or with ``[bus] shm = false``.
"""

from __future__ import annotations

import numpy as np

from appliance.capture.frame import BAYER_TO_RGB, to_rgb


def jpeg_encode(image: np.ndarray, encoding: str, quality: int = 90) -> np.ndarray:
    """JPEG bytes (uint8 (N,)) of an image in a camera_frame encoding; Bayer mosaics are
    demosaiced first (a JPEG of a mosaic would smear its colours), mono stays grey."""
    import cv2

    if encoding == "mono8":
        src = image
    elif encoding in BAYER_TO_RGB or encoding == "rgb8":
        src = np.ascontiguousarray(to_rgb(image, encoding)[..., ::-1])
    elif encoding == "bgr8":
        src = image
    else:
        raise ValueError(f"cannot JPEG-encode an image of encoding {encoding!r}")
    ok, buf = cv2.imencode(".jpg", src, [cv2.IMWRITE_JPEG_QUALITY, int(min(100, max(1, quality)))])
    if not ok:
        raise ValueError(f"JPEG encoding failed for a {image.shape} {encoding} image")
    return buf.reshape(-1)


def frame_message_parts(body: dict) -> tuple[bytes, memoryview]:
    """A ``camera_frame`` message as (header bytes, image bytes) whose concatenation is exactly
    ``appliance.bus.codec.encode("camera_frame", body)``, without copying the image: the image
    is packed last (the body's last field, its data the array header's last element), so the
    message is the envelope packed with an empty placeholder whose msgpack bin header is then
    given the image's length. For images of at least 64 KiB (bin32); smaller ones: use encode.
    """
    import msgpack

    from appliance.bus.codec import ND_KEY
    from appliance.bus.schemas import get

    mt = get("camera_frame")
    mt.validate(body)
    img = np.ascontiguousarray(body["image"])
    if img.nbytes < 1 << 16:
        raise ValueError("frame_message_parts is for images of at least 64 KiB")
    rest = {k: v for k, v in body.items() if k != "image"}
    rest["image"] = {ND_KEY: [img.dtype.str, list(img.shape), b""]}
    head = msgpack.packb({"type": mt.name, "v": mt.version, "body": rest}, use_bin_type=True)
    assert head[-2:] == b"\xc4\x00", "the empty placeholder must be the message's last bytes"
    head = head[:-2] + b"\xc6" + img.nbytes.to_bytes(4, "big")
    return head, memoryview(img).cast("B")



def decode_camera_frame(data: bytes) -> dict:
    """``appliance.bus.codec.decode(data, "camera_frame")``, a live frame's ``frame_ref`` first
    resolved from its ring (appliance.bus.frame_ring; StaleFrame if it was written over); the
    image of a big frame is a read-only view into the bytes, not a copy (the codec's tail-array path)."""
    from appliance.bus.codec import decode
    from appliance.bus.frame_ring import resolve

    return decode(resolve(data), "camera_frame")


def publish_frame(pub, body: dict) -> None:
    """Publish a ``camera_frame`` body (image last) on ``pub`` (appliance.service.base.Publisher):
    big images through :func:`frame_message_parts` (one copy), others through the codec."""
    if body["image"].nbytes >= 1 << 16 and hasattr(pub, "put_parts"):
        pub.put_parts(frame_message_parts(body), header={k: v for k, v in body.items() if k != "image"})
    else:
        pub.put(body)
