"""Frame-set synchronizer (appliance.capture.sync): complete, superseded, expired, late, gaps."""

from __future__ import annotations

import pytest

from appliance.capture.sync import FrameSetSynchronizer

CAMS = ["a", "b", "c"]


def feed(sync, frames, now=0.0):
    """frames: [(camera, seq)] -> the sets emitted (seq, sorted cameras, missing)."""
    out = []
    for cam, seq in frames:
        out += sync.add(cam, f"{cam}{seq}", seq, t_ns=1000 * seq, now=now)
    return [(s.seq, sorted(s.frames), s.missing) for s in out]


def test_a_set_is_emitted_as_soon_as_it_is_complete():
    sync = FrameSetSynchronizer(CAMS, deadline_s=1.0)
    assert feed(sync, [("a", 0), ("b", 0)]) == []
    out = sync.add("c", "c0", 0, t_ns=5, now=0.0)
    assert len(out) == 1 and out[0].complete and out[0].frames == {"a": "a0", "b": "b0", "c": "c0"}
    assert out[0].t_ns == 0 and out[0].reason == "complete"
    assert sync.stats.complete == 1 and sync.open_sets == 0


def test_a_set_missing_a_camera_that_moved_on_is_partial_at_once():
    sync = FrameSetSynchronizer(CAMS, deadline_s=10.0)
    got = feed(sync, [("a", 0), ("b", 0), ("a", 1), ("b", 1), ("c", 1)])
    # c delivered trigger 1, so it will never deliver trigger 0: set 0 goes out partial, before set 1
    assert got == [(0, ["a", "b"], ["c"]), (1, ["a", "b", "c"], [])]
    assert sync.stats.partial == 1 and sync.stats.complete == 1 and sync.stats.missing["c"] == 1


def test_a_dead_camera_is_given_up_after_the_deadline_partial_or_dropped():
    for mode, want in (("partial", [(0, ["a", "b"], ["c"])]), ("drop", [])):
        sync = FrameSetSynchronizer(CAMS, deadline_s=0.1, incomplete=mode)
        assert feed(sync, [("a", 0), ("b", 0)], now=0.0) == []
        assert sync.poll(now=0.05) == []
        got = [(s.seq, sorted(s.frames), s.missing) for s in sync.poll(now=0.11)]
        assert got == want
        assert (sync.stats.partial, sync.stats.dropped) == ((1, 0) if mode == "partial" else (0, 1))


def test_sets_come_out_in_trigger_order_and_late_frames_are_counted():
    sync = FrameSetSynchronizer(["a", "b"], deadline_s=1.0)
    assert feed(sync, [("a", 5), ("a", 6), ("b", 6)]) == [(5, ["a"], ["b"]), (6, ["a", "b"], [])]
    assert feed(sync, [("b", 5)]) == []                 # b's frame 5 after set 5 was resolved
    assert sync.stats.late == 1
    assert feed(sync, [("a", 7), ("a", 7)]) == []
    assert sync.stats.duplicate == 1


def test_skipped_trigger_counts_are_gaps():
    sync = FrameSetSynchronizer(["a", "b"], deadline_s=1.0)
    feed(sync, [("a", 0), ("b", 0), ("a", 1), ("b", 1), ("a", 4), ("b", 4)])
    assert sync.stats.gaps == 2 and sync.stats.complete == 3
    assert sync.stats.camera_gaps == {"a": 2, "b": 2}


def test_min_views_drops_thin_partial_sets():
    sync = FrameSetSynchronizer(CAMS, deadline_s=0.1, min_views=2)
    feed(sync, [("a", 0)], now=0.0)
    assert sync.poll(now=1.0) == [] and sync.stats.dropped == 1


def test_replay_never_expires_and_flush_resolves():
    sync = FrameSetSynchronizer(CAMS, deadline_s=0.0)
    feed(sync, [("a", 0), ("b", 0)], now=0.0)
    assert sync.poll(now=1e6) == []
    got = sync.flush()
    assert [(s.seq, s.missing, s.reason) for s in got] == [(0, ["c"], "flushed")]


def test_open_sets_are_bounded():
    sync = FrameSetSynchronizer(CAMS, deadline_s=0.0, max_open=4)
    out = []
    for k in range(10):
        out += sync.add("a", k, k, now=0.0)
    assert sync.open_sets == 4 and [s.seq for s in out] == list(range(6))


def test_grouping_by_timestamp_within_a_tolerance():
    sync = FrameSetSynchronizer(["a", "b"], deadline_s=1.0, key="timestamp", tolerance_ns=2_000_000)
    out = sync.add("a", "a0", t_ns=100_000_000, now=0.0)
    out += sync.add("b", "b0", t_ns=101_500_000, now=0.0)
    out += sync.add("a", "a1", t_ns=133_000_000, now=0.0)
    out += sync.add("b", "b1", t_ns=134_000_000, now=0.0)
    assert [(s.seq, s.frames) for s in out] == [(0, {"a": "a0", "b": "b0"}), (1, {"a": "a1", "b": "b1"})]
    assert out[0].t_ns == 100_000_000


def test_bad_arguments_are_named():
    sync = FrameSetSynchronizer(CAMS)
    with pytest.raises(ValueError, match="unknown camera 'z'"):
        sync.add("z", None, 0)
    with pytest.raises(ValueError, match="incomplete"):
        FrameSetSynchronizer(CAMS, incomplete="wait")
    with pytest.raises(ValueError, match="distinct"):
        FrameSetSynchronizer(["a", "a"])


def test_a_trigger_numbering_that_starts_over_restarts_the_sets_instead_of_making_every_frame_late():
    """The host-clock grid (huge seq) hands over to a trigger box counting from 0: after the
    switch the sets complete again; a frame a few triggers late is still just late."""
    sync = FrameSetSynchronizer(["a", "b"], deadline_s=1.0)
    grid = 52_000_000_000
    assert feed(sync, [("a", grid), ("b", grid), ("a", grid + 1), ("b", grid + 1)]) == [
        (grid, ["a", "b"], []), (grid + 1, ["a", "b"], [])]
    assert feed(sync, [("a", 0), ("b", 0), ("a", 1), ("b", 1)]) == [(0, ["a", "b"], []), (1, ["a", "b"], [])]
    assert sync.stats.restarts == 1 and sync.stats.late == 0 and sync.stats.complete == 4
    assert feed(sync, [("a", 0)]) == [] and sync.stats.late == 1 and sync.stats.restarts == 1
