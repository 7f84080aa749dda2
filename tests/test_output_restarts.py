"""Output files that grow for as long as the appliance runs (appliance.service.output_files): a
recorder or rerun logger that the supervisor restarts within a run continues its file (a
partial last record cut off); a new run replaces it; a file of the wrong kind is moved aside,
never overwritten; files are cut into numbered segments, the oldest deleted past a disk budget;
nothing is written while the disk is short of room."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from _stream_people import smplx_message
from appliance.bus import keys
from appliance.bus.codec import encode
from appliance.bus.recording import ReadStatus, read_recording, whole_records, write_record
from appliance.bus.session import BusSettings, free_local_port
from appliance.errors import DataFormatError
from appliance.service.output_files import GrowingFile, continues
from appliance.service.testing import BusProbe
from services.recorder import _whole_lines_end
from services.rerun_logger import RerunLogger

REPO = Path(__file__).resolve().parents[1]


def _skeletons(frame: int) -> dict:
    j = np.zeros((25, 4))
    j[:, 3] = 1.0
    j[:, 0] = frame
    return {"frame": frame, "timestamp_ns": time.time_ns(), "people": [{"id": 1, "joints": j}]}


def _publish(probe, rig: str, frames) -> None:
    for k in frames:
        probe.put(keys.smplx(rig), encode("smplx", smplx_message([], frame=k, rig=rig)))
        probe.put(keys.skeletons(rig), encode("skeletons", _skeletons(k)))
        time.sleep(0.02)


@contextlib.contextmanager
def _appliance_up(cfg: Path, rig: str, endpoint: str, names):
    """`appliance up --config cfg`; yields a bus probe once ``names`` are up; Ctrl-C at the end."""
    sup = subprocess.Popen([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg)], cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with BusProbe(BusSettings(rig=rig, endpoint=endpoint), mode="client") as probe:
            probe.pids = {n: probe.wait_heartbeat(n, lambda hb: hb["state"] in ("ready", "running"), timeout=90)["pid"]
                          for n in names}
            yield probe
            time.sleep(1.0)  # past the flush bounds
    finally:
        sup.send_signal(signal.SIGINT)
        _, err = sup.communicate(timeout=90)
    assert sup.returncode == 0, err[-3000:]


def _recording_id(rrd: Path) -> str:
    out = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "print", str(rrd)],
                         capture_output=True, text=True, timeout=60).stdout
    found = re.search(r'Recording,\s*"[^"]*",\s*"([^"]+)"', out)
    assert found, f"no recording id in `rerun rrd print {rrd}`: {out[:500]}"
    return found.group(1)


def _settings(**kw):
    values = {"on_start": "replace", "segment_mb": 0.0, "keep_mb": 0.0, "min_free_mb": 0.0, **kw}
    return SimpleNamespace(get=values.__getitem__)


_LOG = SimpleNamespace(info=lambda *a: None, warning=lambda *a: None)


WRITERS = ("stream_recorder", "recorder", "rerun_logger")


def _writers_config(tmp_path: Path, rig: str, supervisor: str = "", **extra: str):
    """An `appliance up` config with the three file writers (``extra``: more lines of a
    writer's table); returns (config, endpoint, recording, skeleton file, rrd)."""
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    rec, skel, rrd = tmp_path / "rec.msgpack", tmp_path / "skel.jsonl", tmp_path / "live.rrd"
    cfg = tmp_path / "up.toml"
    tables = {"stream_recorder": f'out = "{rec}"\nstreams = ["smplx"]',
              "recorder": f'out = "{skel}"',
              "rerun_logger": f'rrd = "{rrd}"\nlog_images = false\nlog_meshes = false'}
    text = f'[bus]\nrig = "{rig}"\nendpoint = "{endpoint}"\n\n[supervisor]\n{supervisor}\n'
    for name, lines in tables.items():
        text += f"\n[services.{name}]\n{lines}\nheartbeat_s = 0.2\n{extra.get(name, '')}\n"
    cfg.write_text(text)
    return cfg, endpoint, rec, skel, rrd


def test_restarted_writers_continue_their_files_and_a_new_run_replaces_them(tmp_path):
    rig = "rst"
    cfg, endpoint, rec, skel, rrd = _writers_config(
        tmp_path, rig, supervisor="restart_backoff_s = 0.2\nstatus_interval_s = 0.5",
        stream_recorder="flush_s = 0.1", recorder="flush_every = 1")
    names = WRITERS
    with _appliance_up(cfg, rig, endpoint, names) as probe:
        _publish(probe, rig, range(0, 30))
        time.sleep(1.0)  # past the flush bound
        for n in names:
            os.kill(probe.pids[n], signal.SIGKILL)
        for n in names:
            probe.wait_heartbeat(n, lambda hb, _p=probe.pids[n]: hb["pid"] != _p and hb["state"] in ("ready", "running"),
                                 timeout=90)
        _publish(probe, rig, range(30, 60))
    status = ReadStatus()
    frames = [r.body["frame"] for r in read_recording(rec, {"smplx"}, status=status)]
    assert frames == list(range(60)), f"recording after a restart: {frames}"
    assert status.partial_bytes == 0
    lines = skel.read_text().splitlines()
    assert json.loads(lines[0])["joint_names"][0] == "nose" and not any("joint_names" in ln for ln in lines[1:])
    assert [json.loads(ln)["frame"] for ln in lines[1:]] == list(range(60))
    seg1 = tmp_path / "live.000001.rrd"  # the killed logger's file, closed as a segment
    assert rrd.is_file() and seg1.is_file(), sorted(p.name for p in tmp_path.iterdir())
    assert _recording_id(rrd) == _recording_id(seg1)  # the viewer opens both as one recording

    # a new run of the appliance replaces the files (and the old recording's segments)
    with _appliance_up(cfg, rig, endpoint, names) as probe:
        _publish(probe, rig, range(100, 110))
    assert [r.body["frame"] for r in read_recording(rec, {"smplx"})] == list(range(100, 110))
    assert [json.loads(ln)["frame"] for ln in skel.read_text().splitlines()[1:]] == list(range(100, 110))
    assert not seg1.exists()


def test_continues_only_within_a_run_or_when_asked(tmp_path, monkeypatch):
    f = tmp_path / "out.bin"
    f.write_bytes(b"x")
    monkeypatch.delenv("APPLIANCE_RUN_DIR", raising=False)
    assert not continues("s", f, "replace")          # no supervised run: a start is a new run
    assert continues("s", f, "append")
    run = tmp_path / "run"
    run.mkdir()
    monkeypatch.setenv("APPLIANCE_RUN_DIR", str(run))
    assert not continues("s", f, "replace")          # the run's first process replaces
    assert continues("s", f, "replace")              # a restart in the same run continues
    assert not continues("other", f, "replace")      # another service's marker is its own
    assert not continues("s", tmp_path / "missing.bin", "replace")
    assert not continues("s", tmp_path / "missing.bin", "replace")  # nothing to continue
    with pytest.raises(ValueError, match="on_start"):
        continues("s", f, "keep")


def test_a_torn_recording_is_cut_back_to_its_last_whole_record(tmp_path):
    f = tmp_path / "r.msgpack"
    with f.open("wb") as fh:
        for k in range(3):
            write_record(fh, "k", "smplx", k, encode("smplx", smplx_message([], frame=k)))
    whole = f.stat().st_size
    assert whole_records(f) == (3, whole)
    half = msgpack.packb({"key": "k", "type": "smplx", "t_ns": 9, "data": b"\0" * 400})[:150]
    with f.open("ab") as fh:
        fh.write(half)
    assert whole_records(f) == (3, whole)
    g = tmp_path / "g.msgpack"
    g.write_bytes(msgpack.packb([1, 2, 3]) + b"\xc1" * 10)
    with pytest.raises(DataFormatError, match="g.msgpack: record 0"):
        whole_records(g)


def test_a_skeleton_file_keeps_its_whole_lines_and_rejects_a_foreign_file(tmp_path):
    f = tmp_path / "s.jsonl"
    head = json.dumps({"joint_names": ["Nose"]}) + "\n"
    f.write_text(head + '{"frame":0}\n{"frame":1}\n{"fra')
    assert _whole_lines_end(f) == len(head) + 2 * len('{"frame":0}\n')
    f.write_text(head)
    assert _whole_lines_end(f) == len(head)
    f.write_text(head + "x" * 200000)  # one long partial line, read backwards in chunks
    assert _whole_lines_end(f) == len(head)
    f.write_text("not json\n")
    with pytest.raises(DataFormatError, match="s.jsonl: not a skeleton file"):
        _whole_lines_end(f)


def test_a_foreign_file_at_the_recorders_path_is_moved_aside_not_appended_to(tmp_path):
    from services.stream_recorder import StreamRecorder

    f = tmp_path / "rec.msgpack"
    f.write_bytes(b"\xc1not a recording")
    rec = SimpleNamespace(out_path=f, log=_LOG, output=GrowingFile("stream_recorder", f, _settings(on_start="append"), _LOG))
    fh = StreamRecorder._open(rec)
    fh.close()
    moved = [p for p in tmp_path.iterdir() if p.name.startswith("rec.msgpack.unreadable-")]
    assert len(moved) == 1 and moved[0].read_bytes() == b"\xc1not a recording"
    assert f.stat().st_size == 0


def test_segments_are_numbered_in_order_and_the_oldest_go_past_the_budget(tmp_path):
    f = tmp_path / "out.msgpack"
    out = GrowingFile("s", f, _settings(segment_mb=0.001, keep_mb=0.0035), _LOG)
    assert out.start() is False
    for k in range(6):
        f.write_bytes(bytes([k]) * 1000)
        assert out.due(f.stat().st_size)
        out.rotate()
    names = [p.name for p in out.segments()]
    assert names == ["out.000004.msgpack", "out.000005.msgpack", "out.000006.msgpack"], names
    assert [p.read_bytes()[0] for p in out.segments()] == [3, 4, 5]
    assert out.status()["deleted_segments"] == 3 and out.status()["segments"] == 3
    (tmp_path / "out.unrelated.msgpack").write_bytes(b"x")  # not a segment: never touched
    f.write_bytes(b"new")
    assert GrowingFile("s", f, _settings(), _LOG).start() is False  # a new run: segments deleted
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.msgpack", "out.unrelated.msgpack"]


def test_nothing_is_written_while_the_disk_is_short_of_room(tmp_path, monkeypatch):
    import appliance.service.output_files as of

    free = {"bytes": 10**6}
    monkeypatch.setattr(of.shutil, "disk_usage", lambda _p: SimpleNamespace(free=free["bytes"]))
    monkeypatch.setattr(of, "CHECK_EVERY_S", 0.0)
    warned = []
    out = GrowingFile("s", tmp_path / "o.bin", _settings(min_free_mb=5.0),
                      SimpleNamespace(info=lambda *a: None, warning=lambda *a: warned.append(a)))
    assert [out.writable() for _ in range(3)] == [False] * 3
    assert out.status()["dropped_disk"] == 3 and out.status()["paused"] and len(warned) == 1
    free["bytes"] = 6 * 10**6
    assert out.writable() and not out.status()["paused"] and out.status()["dropped_disk"] == 3


def test_writers_cut_segments_that_each_read_on_their_own(tmp_path):
    rig = "seg"
    cfg, endpoint, rec, skel, rrd = _writers_config(
        tmp_path, rig, stream_recorder="segment_mb = 0.002", recorder="segment_mb = 0.003",
        rerun_logger="segment_mb = 0.004")
    with _appliance_up(cfg, rig, endpoint, WRITERS) as probe:
        _publish(probe, rig, range(0, 80))
        hb = probe.wait_heartbeat("stream_recorder", lambda hb: hb.get("output", {}).get("segments", 0) >= 3, timeout=30)
        assert hb["output"]["file"] == str(rec) and hb["output"]["dropped_disk"] == 0
    segs = sorted(tmp_path.glob("rec.0*.msgpack"))
    assert len(segs) >= 3
    frames = [r.body["frame"] for p in segs + [rec] for r in read_recording(p, {"smplx"})]
    assert frames == list(range(80))  # every segment a whole recording, in order, nothing lost
    assert all(p.stat().st_size < 2000 + 400 for p in segs)
    skel_segs = sorted(tmp_path.glob("skel.0*.jsonl"))
    assert len(skel_segs) >= 2
    frames = []
    for p in skel_segs + [skel]:
        lines = p.read_text().splitlines()
        assert "joint_names" in json.loads(lines[0])  # each segment opens with the header
        frames += [json.loads(ln)["frame"] for ln in lines[1:]]
    assert frames == list(range(80))
    rrd_segs = sorted(tmp_path.glob("live.0*.rrd"))
    assert len(rrd_segs) >= 1
    rerun = str(Path(sys.executable).parent / "rerun")
    for p in rrd_segs + [rrd]:
        done = subprocess.run([rerun, "rrd", "verify", str(p)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, f"{p.name}: {done.stderr[-500:]}"
    assert len({_recording_id(p) for p in rrd_segs + [rrd]}) == 1
