"""Trigger box protocol (appliance.capture.trigger_box) against a fake pyusb backend: one test
per request, bad replies and USB faults included, the box clock, and frames tagged with the
box's counter meeting in the synchronizer (a skipped count is a gap)."""

from __future__ import annotations

import struct

import pytest

from appliance.capture import trigger_box as tb
from appliance.capture.fake_trigger_box import FakeTriggerBoxBackend
from appliance.capture.sync import FrameSetSynchronizer
from appliance.capture.trigger_box import BoxClock, TriggerBox, TriggerBoxError


class Clock:
    def __init__(self, t_us=1_000_000):
        self.t = t_us

    def __call__(self):
        return self.t


@pytest.fixture
def box():
    clock = Clock()
    backend = FakeTriggerBoxBackend(serial="TB0042", clock_us=clock)
    return TriggerBox(backend=backend), backend, clock


def test_found_by_serial_and_missing_boxes_are_named():
    backend = FakeTriggerBoxBackend(serial="TB0042")
    assert TriggerBox(serial="TB0042", backend=backend).serial == "TB0042"
    with pytest.raises(TriggerBoxError, match="serial TB9999: not found"):
        TriggerBox(serial="TB9999", backend=backend)
    with pytest.raises(TriggerBoxError, match="1209:0002: not found"):
        TriggerBox(pid=0x0002, backend=backend)


def test_set_rate(box):
    dev, backend, _ = box
    dev.set_rate(60.0, pulse_us=500)
    assert (backend.rate_mhz, backend.pulse_us) == (60_000, 500) and backend.requests == [tb.SET_RATE]
    with pytest.raises(TriggerBoxError, match="out of range"):
        dev.set_rate(5000.0)
    with pytest.raises(TriggerBoxError, match="does not fit"):
        dev.set_rate(100.0, pulse_us=20_000)
    backend.stall.add(tb.SET_RATE)
    with pytest.raises(TriggerBoxError, match="SET_RATE failed .*stalled"):
        dev.set_rate(30.0)


def test_start_and_get_counter(box):
    dev, backend, clock = box
    dev.set_rate(100.0)
    assert dev.counter() == 0
    dev.start()
    clock.t += 1000 + 10_000 * 4 + 5          # first pulse 1 ms after START, then every 10 ms
    assert dev.counter() == 5
    backend.replies[tb.GET_COUNTER] = b"\x01\x02\x03"
    with pytest.raises(TriggerBoxError, match="GET_COUNTER: reply of 3 bytes, expected 8"):
        dev.counter()


def test_stop_keeps_the_count_and_start_can_keep_it(box):
    dev, _, clock = box
    dev.set_rate(100.0)
    dev.start()
    clock.t += 1000 + 10_000 * 2
    dev.stop()
    clock.t += 1_000_000
    assert dev.counter() == 3 and not dev.info().running
    dev.start(keep_count=True)
    clock.t += 1000
    assert dev.counter() == 4
    dev.start()
    assert dev.counter() == 0


def test_get_last_pulse(box):
    dev, backend, clock = box
    dev.set_rate(50.0)
    t0 = clock.t
    dev.start()
    clock.t += 1000 + 20_000 * 9 + 7_000
    p = dev.last_pulse()
    assert p.count == 10 and p.t_pulse_us == t0 + 1000 + 20_000 * 9 and p.t_now_us == clock.t
    backend.replies[tb.GET_LAST_PULSE] = struct.pack("<QQQ", 3, 900, 100)
    with pytest.raises(TriggerBoxError, match="after the box's clock"):
        dev.last_pulse()
    backend.replies[tb.GET_LAST_PULSE] = b"\x00" * 16
    with pytest.raises(TriggerBoxError, match="reply of 16 bytes, expected 24"):
        dev.last_pulse()


def test_get_info(box):
    dev, backend, _ = box
    dev.set_rate(25.0, pulse_us=2000)
    info = dev.info()
    assert (info.version, info.running, info.rate_hz, info.pulse_us) == (1, False, 25.0, 2000)
    backend.replies[tb.GET_INFO] = struct.pack("<4sBBIH", b"NOPE", 1, 0, 1000, 10)
    with pytest.raises(TriggerBoxError, match="magic b'NOPE'"):
        dev.info()
    backend.replies[tb.GET_INFO] = struct.pack("<4sBBIH", b"MCTB", 7, 0, 1000, 10)
    with pytest.raises(TriggerBoxError, match="protocol version 7"):
        dev.info()


def test_timeouts_and_unplugging_are_named(box):
    dev, backend, _ = box
    backend.timeout.add(tb.GET_COUNTER)
    with pytest.raises(TriggerBoxError, match="GET_COUNTER failed .*timeout"):
        dev.counter()
    backend.unplugged = True
    with pytest.raises(TriggerBoxError, match="START failed .*unplugged"):
        dev.start()


def test_box_clock_maps_pulses_to_host_time(box):
    dev, _, clock = box
    dev.set_rate(100.0)
    dev.start()
    bc = BoxClock()
    host_offset = 5_000_000_000_000           # host ns = box us * 1000 + offset
    for k, rtt in enumerate((900_000, 80_000, 400_000)):
        clock.t += 10_000
        t_mid = clock.t * 1000 + host_offset
        # the slow round trips are skewed; the fastest one is symmetric
        bc.update(dev.last_pulse(), t_mid - rtt // 2 - (200_000 if rtt > 100_000 else 0), t_mid + rtt // 2)
    assert abs(bc.offset_ns - host_offset) < 1000
    assert bc.to_host_ns(clock.t) == pytest.approx(clock.t * 1000 + host_offset, abs=1000)


def test_frames_tagged_with_the_box_count_meet_and_a_skipped_count_is_a_gap(box):
    from appliance.capture.trigger_box import seq_from_box

    dev, backend, clock = box
    dev.set_rate(100.0)
    dev.start()
    sync = FrameSetSynchronizer(["a", "b"], deadline_s=1.0)
    sets = []
    for k in range(6):
        clock.t += 10_000 if k else 1000
        if k == 3:
            backend.skip_pulses(1)            # the box's count jumps by one (a lost pulse number)
        p = dev.last_pulse()
        for cam, delay_us in (("a", 3000), ("b", 4500)):   # frames arrive a few ms after the pulse
            seq = seq_from_box(p.count, p.t_pulse_us * 1000, 10_000_000, (p.t_pulse_us + delay_us) * 1000, 4_000_000)
            sets += sync.add(cam, (cam, k), seq, p.t_pulse_us * 1000, now=0.0)
    assert [s.seq for s in sets] == [1, 2, 3, 5, 6, 7] and all(s.complete for s in sets)
    assert sync.stats.gaps == 1
