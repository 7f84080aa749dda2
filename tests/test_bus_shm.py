"""Big payloads (camera frames) go through Zenoh shared memory where available, plain bytes otherwise."""

from __future__ import annotations

import numpy as np

from appliance.bus import keys
from appliance.bus.codec import decode
from appliance.bus.session import BusSettings, free_local_port, open_session, shm_provider
from appliance.service.base import SHM_MIN_BYTES, Publisher
from appliance.service.testing import BusProbe


def frame_msg(h: int, w: int, seq: int) -> dict:
    img = (np.arange(h * w * 3, dtype=np.uint32) % 251).astype(np.uint8).reshape(h, w, 3)
    return {"camera": "cam0", "seq": seq, "t_trigger_ns": 10 * seq, "t_host_ns": 10 * seq + 1, "encoding": "rgb8", "image": img}


def test_camera_frames_over_shm_and_tcp():
    settings = BusSettings(rig="shm", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    key = keys.camera_frame("shm", "cam0")
    with BusProbe(settings) as probe, open_session(settings, "client") as client:
        probe.collect(key)
        zpub = client.declare_publisher(key)
        pub = Publisher(zpub, key, "camera_frame", use_shm=True)
        big, small = frame_msg(776, 1032, 1), frame_msg(8, 8, 2)
        assert big["image"].nbytes >= SHM_MIN_BYTES > small["image"].nbytes
        probe.wait(lambda: zpub.matching_status.matching, 30, "the probe's subscription to reach the publisher")
        pub.put(big)
        pub.put(small)
        got = [decode(b, "camera_frame") for b in probe.wait_messages(key, 2, timeout=30)]
    assert [g["seq"] for g in got] == [1, 2]
    np.testing.assert_array_equal(got[0]["image"], big["image"])
    np.testing.assert_array_equal(got[1]["image"], small["image"])
    if shm_provider() is not None:
        assert pub.shm_puts == 1 and pub.tcp_puts == 1
    else:
        assert pub.tcp_puts == 2


def test_router_endpoint_in_use_is_a_clear_error():
    import pytest

    from appliance.bus.session import BusError

    settings = BusSettings(rig="shm", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    with open_session(settings, "router"):
        with pytest.raises(BusError, match=r"cannot open a router session to listen on tcp/127\.0\.0\.1:\d+"):
            open_session(settings, "router")


def test_shared_memory_is_reused_past_the_pool_size():
    """More big frames than the SHM pool holds at once still all go through shared memory (the
    buffers receivers released are reclaimed), not over TCP once the pool was used up."""
    import time

    if shm_provider() is None:
        import pytest

        pytest.skip("no Zenoh shared memory on this platform")
    settings = BusSettings(rig="shm", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    key = keys.camera_frame("shm", "cam0")
    with BusProbe(settings) as probe, open_session(settings, "client") as client:
        probe.collect(key)
        zpub = client.declare_publisher(key)
        pub = Publisher(zpub, key, "camera_frame", use_shm=True)
        probe.wait(lambda: zpub.matching_status.matching, 30, "the probe's subscription to reach the publisher")
        img = np.zeros((2048, 2048), np.uint8)                  # 4 MiB: 16 fill the 64 MiB pool
        for k in range(40):
            pub.put({"camera": "cam0", "seq": k, "t_trigger_ns": 0, "t_host_ns": 0, "encoding": "mono8", "image": img})
            time.sleep(0.01)
        got = probe.wait_messages(key, 40, timeout=30)
    assert len(got) == 40 and pub.shm_puts == 40 and pub.tcp_puts == 0


def test_publisher_matching_says_whether_a_subscriber_listens():
    settings = BusSettings(rig="match", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    key = keys.camera_frame("match", "cam0")
    with BusProbe(settings) as probe, open_session(settings, "client") as client:
        pub = Publisher(client.declare_publisher(key), key, "camera_frame")
        assert pub.matching is False
        probe.collect(key)
        probe.wait(lambda: pub.matching, 30, "the probe's subscription to reach the publisher")
        assert pub.matching is True


_PUBLISH_MID_SIZE = """
import sys, time
from appliance.bus.session import BusSettings, open_session
s = BusSettings(rig="shm", endpoint=sys.argv[1])
with open_session(s, "client") as z:
    pub = z.declare_publisher(sys.argv[2])
    time.sleep(0.5)
    for k in range(30):
        pub.put(bytes([k % 251]) * 20000)   # 20 kB: over Zenoh's 3 kB implicit-SHM threshold
        time.sleep(0.01)
    time.sleep(0.5)
"""


def _shm_mappings() -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for line in f if "/dev/shm/" in line)


def test_a_restarted_sender_of_mid_size_messages_leaves_no_shm_mapping_behind():
    """Zenoh receivers keep a sender's SHM pool mapped after it died (eclipse-zenoh/zenoh#2787),
    so the bus sends only the explicit big payloads through SHM: three generations of a
    process publishing 20 kB messages leave no new shared-memory mapping in the subscriber."""
    import subprocess
    import sys
    from pathlib import Path

    import pytest

    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc")
    settings = BusSettings(rig="shm", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    key = "shm/test/mid"
    root = Path(__file__).resolve().parents[1]
    with BusProbe(settings) as probe:
        probe.collect(key)
        before = _shm_mappings()
        for _ in range(3):
            subprocess.run([sys.executable, "-c", _PUBLISH_MID_SIZE, settings.endpoint, key], cwd=root, check=True,
                           timeout=60, env={**__import__("os").environ, "PYTHONPATH": str(root)})
        got = probe.wait_messages(key, 90, timeout=30)
        after = _shm_mappings()
    assert len(got) >= 90
    assert after == before, f"{after - before} new /dev/shm mappings in the subscriber"
