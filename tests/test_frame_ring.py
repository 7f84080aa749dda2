"""Live camera frames through named shared-memory rings (appliance.bus.frame_ring): a frame
comes back byte for byte, a slot written over is a stale frame (not a bad message), a bad ref
is rejected naming what is wrong, and a restarted publisher reuses its ring, so a consumer's
shared memory does not grow with restarts (Zenoh SHM pools do: eclipse-zenoh/zenoh#2787)."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from appliance.bus import frame_ring
from appliance.bus.codec import encode
from appliance.bus.schemas import MessageError

pytestmark = pytest.mark.skipif(not frame_ring.available(), reason="no writable /dev/shm")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def endpoint():
    ep = f"tcp/127.0.0.{uuid.uuid4().int % 200 + 2}:{uuid.uuid4().int % 50000 + 10000}"
    yield ep
    frame_ring.remove_rings(ep)


def _mappings_of(path: Path) -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for line in f if str(path) in line)   # a replaced file: "PATH (deleted)"


def test_a_frame_comes_back_byte_for_byte_and_a_lapped_slot_is_stale(endpoint):
    ring = frame_ring.FrameRing(frame_ring.ring_name(endpoint, "mocap/r/cam/0/frame"), slots=3)
    reader = frame_ring.RingReader()
    payloads = [os.urandom(300_000 + k) for k in range(5)]
    refs = [ring.write(p) for p in payloads]
    assert [r["slot"] for r in refs] == [0, 1, 2, 0, 1]
    assert reader.read(refs[4]) == payloads[4] and reader.read(refs[2]) == payloads[2]
    with pytest.raises(frame_ring.StaleFrame):
        reader.read(refs[0])          # slot 0 was written again by frame 3
    # resolve(): a frame_ref message -> the message it points to; anything else unchanged
    assert frame_ring.resolve(encode("frame_ref", refs[3])) == payloads[3]
    assert frame_ring.resolve(b"\x81\xa1a\x01") == b"\x81\xa1a\x01"
    reader.close()
    ring.close()


def test_bad_refs_are_rejected_naming_the_field(endpoint):
    ring = frame_ring.FrameRing(frame_ring.ring_name(endpoint, "k"), slots=2)
    ref = ring.write(b"x" * 1000)
    reader = frame_ring.RingReader()
    for bad, field in ((dict(ref, ring="../etc/passwd"), "ring"), (dict(ref, ring="no-such-ring"), "does not exist"),
                       (dict(ref, slot=7), "slot"), (dict(ref, nbytes=10**9), "nbytes"), (dict(ref, gen=3), "gen"),
                       (dict(ref, slot="0"), "integers")):
        with pytest.raises(MessageError, match=field):
            reader.read(bad)
    assert reader.read(ref) == b"x" * 1000
    reader.close()
    ring.close()


_WRITER = """
import sys
from appliance.bus.frame_ring import FrameRing
ring = FrameRing(sys.argv[1], slots=4)
for k in range(int(sys.argv[2])):
    ref = ring.write(bytes([k % 251]) * 2_000_000)
print(ref["slot"], ref["gen"])
"""


def test_a_restarted_writer_reuses_its_ring_so_readers_do_not_grow(endpoint):
    name = frame_ring.ring_name(endpoint, "mocap/r/cam/1/frame")
    path = frame_ring.ring_path(name)
    reader = frame_ring.RingReader()
    inodes, maps = [], []
    for generation in range(3):   # three processes, one after another, as restarts
        out = subprocess.run([sys.executable, "-c", _WRITER, name, str(5 + generation)], cwd=ROOT, check=True,
                             capture_output=True, text=True, timeout=60,
                             env={**os.environ, "PYTHONPATH": str(ROOT)}).stdout.split()
        slot, gen = int(out[0]), int(out[1])
        data = reader.read({"ring": name, "slot": slot, "gen": gen, "nbytes": 2_000_000})
        assert data == bytes([(4 + generation) % 251]) * 2_000_000
        inodes.append(path.stat().st_ino)
        maps.append(_mappings_of(path))
    assert len(set(inodes)) == 1, "a restarted writer made a new ring file"
    assert maps == [1, 1, 1]
    # a bigger frame needs bigger slots: a new file; the reader drops its old mapping
    ring = frame_ring.FrameRing(name, slots=4)
    ref = ring.write(b"y" * 6_000_000)
    ring.close()                  # (the writer's own mapping, in this process)
    assert path.stat().st_ino != inodes[0]
    assert reader.read(ref) == b"y" * 6_000_000 and _mappings_of(path) == 1
    reader.close()


def test_a_live_publisher_sends_big_frames_through_its_ring(endpoint):
    from appliance.bus import keys
    from appliance.bus.session import BusSettings, free_local_port, open_session
    from appliance.capture.transport import decode_camera_frame, publish_frame
    from appliance.service.base import Publisher
    from appliance.service.testing import BusProbe

    settings = BusSettings(rig="ring", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    key = keys.camera_frame("ring", "cam0")
    img = (np.arange(600 * 800 * 3) % 251).astype(np.uint8).reshape(600, 800, 3)
    try:
        with BusProbe(settings) as probe, open_session(settings, "client") as client:
            probe.collect(key)
            zpub = client.declare_publisher(key)
            pub = Publisher(zpub, key, "camera_frame", use_shm=True, ring_slots=4, endpoint=settings.endpoint)
            probe.wait(lambda: zpub.matching_status.matching, 30, "the probe's subscription to reach the publisher")
            publish_frame(pub, {"camera": "cam0", "seq": 3, "t_trigger_ns": 1, "t_host_ns": 2, "encoding": "rgb8",
                                "image": img})
            got = probe.wait_messages(key, 1, timeout=30)[0]
        assert len(got) < 200 and pub.ring_puts == 1      # the bus carried the small ref only
        frame = decode_camera_frame(got)
        assert frame["seq"] == 3
        np.testing.assert_array_equal(frame["image"], img)
    finally:
        frame_ring.remove_rings(settings.endpoint)


def test_a_header_only_subscription_takes_the_ref_header_without_reading_the_ring(endpoint):
    """The sim detector needs no pixels: its frames come as the ref's header (no image), and the
    ring is not read -- a lapped slot is no drop for it; a full subscription copies the frame."""
    from types import SimpleNamespace

    from appliance.bus.codec import encode
    from appliance.capture.transport import frame_message_parts
    from appliance.service.base import Service, _Subscription

    class _Payload(bytes):
        def to_bytes(self):
            return bytes(self)

    ring = frame_ring.FrameRing(frame_ring.ring_name(endpoint, "mocap/r/cam/0/frame"), slots=2)
    img = np.full((480, 640, 3), 7, np.uint8)
    header = {"camera": "0", "seq": 5, "t_trigger_ns": 11, "t_host_ns": 12, "encoding": "rgb8"}
    ref = ring.write_parts(frame_message_parts(dict(header, image=img)))
    ref_msg = encode("frame_ref", dict(ref, header=header))
    ring.write(b"z" * 100)          # both slots written over: the ref is stale now
    ring.write(b"z" * 100)
    svc = Service({"bus": {"rig": "r"}, "services": {"svc": {}}}, "svc")
    light = _Subscription("k", "camera_frame", lambda b, k: None, False, 4, header_only=True)
    full = _Subscription("k", "camera_frame", lambda b, k: None, False, 4)
    sample = SimpleNamespace(payload=_Payload(ref_msg), key_expr="k")
    svc._on_sample(light, sample)
    assert svc.dropped == 0 and svc.rejected == 0
    body = light.queue[0][3]
    assert body == header and "image" not in body
    svc._on_sample(full, sample)     # the full subscription reads the ring: stale, a live drop
    assert svc.dropped == 1 and not full.queue
    # a ref without a header (an older publisher) is read from the ring like any frame
    ref2 = ring.write_parts(frame_message_parts(dict(header, image=img)))
    svc._on_sample(light, SimpleNamespace(payload=_Payload(encode("frame_ref", ref2)), key_expr="k"))
    np.testing.assert_array_equal(light.queue[-1][3]["image"], img)
    # a malformed header is rejected, naming the field
    import msgpack

    bad = msgpack.packb({"type": "frame_ref", "v": 1, "body": dict(ref2, header=dict(header, seq="x"))})
    svc._on_sample(light, SimpleNamespace(payload=_Payload(bad), key_expr="k"))
    assert svc.rejected == 1 and "header" in svc.last_error and "seq" in svc.last_error
    absurd = msgpack.packb({"type": "frame_ref", "v": 1, "body": dict(ref2, header=dict(header, t_trigger_ns=-5))})
    svc._on_sample(light, SimpleNamespace(payload=_Payload(absurd), key_expr="k"))
    assert svc.rejected == 2 and "header.t_trigger_ns" in svc.last_error
    ring.close()
