"""`appliance replay --recording`: a stream recording republished as if live.

A recording written as the stream recorder writes it (appliance.bus.recording.write_record,
with uneven capture spacing) is replayed by the CLI through a loopback router; a client
(appliance.client.StudioClient) receives the same frames with the same parameters, in order,
spaced roughly as recorded, with capture times moved to now. Looping keeps frame numbers and
times increasing; bad files stop with a message naming the file; a partial tail is fine.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from _stream_people import smplx_message, stream_people
from appliance.bus.codec import encode
from appliance.bus.recording import write_record
from appliance.bus.replay import RecordingReplay
from appliance.bus.session import BusSettings, free_local_port, open_session
from appliance.client import StudioClient
from appliance.errors import DataFormatError

#: recorded capture spacing (ms), uneven so that a replay at a fixed rate would not match
GAPS_MS = [60, 140, 60, 140, 60, 140, 60, 140, 60, 140, 60]
T0_NS = 1_700_000_000_000_000_000   # capture time of the first frame (long ago)
LAG_NS = 40_000_000                  # recorded capture -> recorder delay


@pytest.fixture(scope="module")
def people_frames():
    from appliance.fitting.layout import make_layout

    layout = make_layout(52)
    a = stream_people(layout, frames=len(GAPS_MS) + 1, track_id=3)
    b = stream_people(layout, frames=len(GAPS_MS) + 1, seed=7, track_id=8, offset=(1.0, 0.5))
    return [[pa, pb] for pa, pb in zip(a, b)]


def _write(path, people_frames, rig="studio"):
    stamps = np.cumsum([0] + GAPS_MS) * 1_000_000 + T0_NS
    with path.open("wb") as fh:
        for k, (people, ts) in enumerate(zip(people_frames, stamps)):
            msg = smplx_message(people, frame=100 + k, rig=rig)
            msg.update(timestamp_ns=int(ts), publish_ns=int(ts) + LAG_NS - 5_000_000)
            if k == 2:   # another stream in the same file is skipped
                write_record(fh, f"mocap/{rig}/skeletons", "skeletons", int(ts) + LAG_NS,
                             encode("skeletons", {"frame": 100 + k, "timestamp_ns": int(ts), "people": []}))
            write_record(fh, f"mocap/{rig}/smplx", "smplx", int(ts) + LAG_NS, encode("smplx", msg))
    return [int(s) for s in stamps]


def test_client_receives_the_recorded_frames_in_order_at_the_recorded_spacing(tmp_path, people_frames):
    rec = tmp_path / "rec.msgpack"
    stamps = _write(rec, people_frames)
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    got = []
    with open_session(BusSettings(endpoint=endpoint, rig="studio"), mode="router"):
        with StudioClient(endpoint, "studio", timeout_s=10, queue_size=1000) as studio:
            studio.on_frame(lambda f: got.append((time.monotonic(), f)))
            res = subprocess.run([sys.executable, "-m", "appliance.cli", "replay", "--recording", str(rec),
                                  "--endpoint", endpoint, "--wait", "20", "--json"],
                                 capture_output=True, text=True, timeout=120)
            assert res.returncode == 0, res.stderr
            deadline = time.monotonic() + 10
            while len(got) < len(stamps) and time.monotonic() < deadline:
                time.sleep(0.05)
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["messages"] == len(stamps) and out["passes"] == 1 and out["router"] is False
    frames = [f for _, f in got]
    assert [f.frame for f in frames] == [100 + k for k in range(len(stamps))]
    for f, people in zip(frames, people_frames):
        assert [p.id for p in f.people] == [3, 8] and f.rig == "studio"
        for p, want in zip(f.people, people):
            for name in ("transl", "global_orient", "body_pose", "left_hand_pose", "expression", "shape"):
                np.testing.assert_array_equal(getattr(p, name), want[name], err_msg=name)
    # capture times: moved to now, recorded spacing kept exactly; latency about the recorded lag
    ts = np.array([f.timestamp_ns for f in frames])
    np.testing.assert_array_equal(np.diff(ts), np.diff(stamps))
    assert abs(frames[0].receive_ns - ts[0]) < 5e9
    # arrival spacing: roughly the recorded one (generous: a loaded machine)
    arrivals = np.diff([t for t, _ in got]) * 1e3
    total = (stamps[-1] - stamps[0]) / 1e6
    assert 0.7 * total < sum(arrivals) < total + 1500, (sum(arrivals), total)
    long_gaps, short_gaps = arrivals[1::2], arrivals[0::2]   # 140 ms vs 60 ms recorded
    assert np.median(long_gaps) > np.median(short_gaps) + 30, arrivals


def test_replay_serves_its_own_router_and_speed_scales_the_timing(tmp_path, people_frames):
    rec = tmp_path / "rec.msgpack"
    stamps = _write(rec, people_frames)
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "replay", "--recording", str(rec),
                             "--endpoint", endpoint, "--rig", "other", "--speed", "2", "--wait", "60", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got = []
    try:
        with StudioClient(endpoint, "other", timeout_s=60, queue_size=1000) as studio:
            studio.on_frame(lambda f: got.append((time.monotonic(), f)))
            stdout, stderr = proc.communicate(timeout=120)
            time.sleep(0.3)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "serving one there" in stderr and json.loads(stdout.splitlines()[-1])["router"] is True
    assert [f.frame for _, f in got] == [100 + k for k in range(len(stamps))]
    assert all(f.rig == "other" for _, f in got)
    span = got[-1][0] - got[0][0]
    recorded = (stamps[-1] - stamps[0]) / 1e9
    assert 0.3 * recorded < span < 0.5 * recorded + 1.5, (span, recorded)


def test_loop_keeps_frames_and_times_increasing(tmp_path, people_frames):
    rec = tmp_path / "rec.msgpack"
    stamps = _write(rec, people_frames)
    replay = RecordingReplay(rec, loop=True, speed=1.0)
    items = []
    for item in replay.items(start_wall_ns=5_000_000_000):
        items.append(item)
        if len(items) == 3 * len(stamps):
            break
    frames = [i.body["frame"] for i in items]
    times = [i.body["timestamp_ns"] for i in items]
    n = len(stamps)
    assert frames == list(range(100, 100 + 3 * n))
    assert all(np.diff(times) > 0) and all(np.diff([i.at_s for i in items]) > 0)
    assert times[0] == 5_000_000_000 - LAG_NS          # the recorded capture -> recorder delay
    assert times[n] - times[n - 1] == int(np.median(GAPS_MS)) * 1_000_000   # one median interval
    assert replay.passes == 2 and {i.key for i in items} == {"mocap/studio/smplx"}


def test_original_timestamps_are_kept_untouched(tmp_path, people_frames):
    rec = tmp_path / "rec.msgpack"
    stamps = _write(rec, people_frames)
    items = list(RecordingReplay(rec, retime=False).items())
    assert [i.body["timestamp_ns"] for i in items] == stamps
    assert [i.body["frame"] for i in items] == list(range(100, 100 + len(stamps)))
    assert items[-1].at_s == pytest.approx((stamps[-1] - stamps[0]) / 1e9)


def test_segments_replay_as_one_recording_and_a_window_cuts_it(tmp_path, people_frames):
    """A writer's segments given in any order replay in the order they were written; since /
    until keep the frames captured in the window, spaced from the window's first frame."""
    whole = tmp_path / "whole.msgpack"
    stamps = _write(whole, people_frames)
    from appliance.bus.recording import _raw_records

    with whole.open("rb") as fh:
        raw = [(rec, end) for _, rec, end in _raw_records(whole, fh)]
    data, cuts = whole.read_bytes(), [0, raw[4][1], raw[9][1], len(whole.read_bytes())]
    parts = [tmp_path / "rec.000001.msgpack", tmp_path / "rec.000002.msgpack", tmp_path / "rec.msgpack"]
    for part, a, b in zip(parts, cuts, cuts[1:]):
        part.write_bytes(data[a:b])
    items = list(RecordingReplay([parts[2], parts[0], parts[1]], retime=False).items())
    assert [i.body["frame"] for i in items] == list(range(100, 100 + len(stamps)))
    window = RecordingReplay(parts[::-1], retime=False, since_ns=stamps[3], until_ns=stamps[8])
    items = list(window.items())
    assert [i.body["frame"] for i in items] == list(range(103, 109))
    assert items[0].at_s == 0.0 and items[-1].at_s == pytest.approx((stamps[8] - stamps[3]) / 1e9)
    with pytest.raises(DataFormatError, match="time window"):
        RecordingReplay(parts, since_ns=stamps[-1] + 1).first()


def test_a_growing_files_partial_tail_is_fine(tmp_path, people_frames):
    rec = tmp_path / "rec.msgpack"
    _write(rec, people_frames)
    data = rec.read_bytes()
    rec.write_bytes(data[: len(data) - 700])           # cut inside the last record
    replay = RecordingReplay(rec)
    items = list(replay.items())
    assert len(items) == len(GAPS_MS) and replay.partial_bytes > 0


@pytest.mark.parametrize("content, match", [
    (None, "no such recording file"),
    (b"", "no complete smplx record"),
    (b"\xc1" * 64, "not a recording record"),
    (b"\x93\x01\x02\x03", "keys missing"),
])
def test_bad_recordings_name_the_file(tmp_path, content, match):
    rec = tmp_path / "bad.msgpack"
    if content is not None:
        rec.write_bytes(content)
    with pytest.raises(DataFormatError, match=match) as err:
        list(RecordingReplay(rec).items())
    assert str(rec) in str(err.value)


def test_cli_error_names_the_file(tmp_path):
    rec = tmp_path / "junk.msgpack"
    rec.write_bytes(b"\xc1not msgpack")
    res = subprocess.run([sys.executable, "-m", "appliance.cli", "replay", "--recording", str(rec),
                          "--endpoint", f"tcp/127.0.0.1:{free_local_port()}"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and str(rec) in res.stderr and "Traceback" not in res.stderr
