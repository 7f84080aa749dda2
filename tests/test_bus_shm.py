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
