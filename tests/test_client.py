"""The client library against a loopback router: frames decode into dataclasses, posing
matches the body model, a message of another schema version is rejected (counted, the
stream goes on), no router -> a clear error within the timeout; the example client prints
people and latency."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest

from _stream_people import smplx_message, stream_people
from appliance.bus import keys
from appliance.bus.codec import encode
from appliance.bus.session import BusSettings, free_local_port, open_session
from appliance.client import Frame, Person, StudioClient, StudioConnectionError


@pytest.fixture(scope="module")
def layout():
    from appliance.fitting.layout import make_layout

    return make_layout(52)


def _publish_until(pub_s, key, payloads, done, timeout=15.0):
    pub = pub_s.declare_publisher(key)
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        for p in (payloads() if callable(payloads) else payloads):
            pub.put(p)
        time.sleep(0.05)
    pub.undeclare()


def test_client_receives_frames_rejects_other_versions_and_poses(layout):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    people = stream_people(layout, frames=1, track_id=4) + stream_people(layout, frames=1, seed=2, track_id=9)
    good = encode("smplx", dict(smplx_message(people, 12, rig="studio"), epoch=1798))
    env = msgpack.unpackb(good, raw=False)
    env["v"] = 99
    future = msgpack.packb(env, use_bin_type=True)
    with open_session(BusSettings(endpoint=endpoint, rig="studio"), mode="router"):
        with StudioClient(endpoint, "studio", timeout_s=5) as studio, \
                open_session(BusSettings(endpoint=endpoint, rig="studio")) as pub_s:
            _publish_until(pub_s, keys.smplx("studio"), [future, good],
                           lambda: studio.received >= 2 and studio.rejected >= 1)
            frame = studio.next_frame(5)
            assert isinstance(frame, Frame) and frame.frame == 12 and frame.rig == "studio" and frame.epoch == 1798
            assert [p.id for p in frame.people] == [4, 9] and isinstance(frame.people[0], Person)
            assert frame.people[0].body_pose.shape == (21, 3) and frame.expression_labels[24] == "jawOpen"
            assert frame.expressions(frame.people[0])["jawOpen"] == pytest.approx(float(people[0]["expression"][24]))
            assert 0 <= frame.latency_ms < 10_000
            assert studio.rejected >= 1 and "version 99" in studio.last_error
            joints = studio.joints(frame.person(9))
            expected = studio.poser().joints(people[1])
            assert joints.shape == (55, 3) and np.abs(joints - expected).max() < 1e-6
            assert np.linalg.norm(joints[0] - people[1]["transl"]) < 1e-4  # the pelvis is transl


def test_no_studio_is_a_clear_error_within_the_timeout():
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    t0 = time.monotonic()
    with pytest.raises(StudioConnectionError, match="no studio at"):
        StudioClient(endpoint, "studio", timeout_s=0.5).connect()
    assert time.monotonic() - t0 < 10


def test_non_loopback_endpoint_needs_consent():
    from appliance.errors import ConfigError

    with pytest.raises(ConfigError, match="loopback"):
        StudioClient("tcp/192.0.2.7:7447", "studio")


def test_example_client_prints_people_and_latency(layout, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    people = stream_people(layout, frames=1, track_id=5)
    stop = threading.Event()
    with open_session(BusSettings(endpoint=endpoint, rig="studio"), mode="router"):
        with open_session(BusSettings(endpoint=endpoint, rig="studio")) as pub_s:
            th = threading.Thread(target=_publish_until, args=(
                pub_s, keys.smplx("studio"), lambda: [encode("smplx", smplx_message(people, 1, rig="studio"))], stop.is_set, 60))
            th.start()
            try:
                res = subprocess.run([sys.executable, "-m", "appliance.cli", "client", "--endpoint", endpoint,
                                      "--rig", "studio", "--seconds", "2.5", "--json"],
                                     capture_output=True, text=True, timeout=120)
            finally:
                stop.set()
                th.join()
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["frames"] >= 5 and out["ids"] == [5] and out["people_max"] == 1
    assert out["latency_ms_mean"] is not None and out["latency_ms_mean"] < 5000
