"""Output files across restarts (appliance.service.run_files): a recorder or rerun logger that
the supervisor restarts within a run continues its file (a partial last record cut off); a
new run replaces it; a file of the wrong kind is moved aside, never overwritten."""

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
from appliance.service.run_files import continues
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


def test_restarted_writers_continue_their_files_and_a_new_run_replaces_them(tmp_path):
    rig = "rst"
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    rec, skel, rrd = tmp_path / "rec.msgpack", tmp_path / "skel.jsonl", tmp_path / "live.rrd"
    cfg = tmp_path / "up.toml"
    cfg.write_text(f"""
[bus]
rig = "{rig}"
endpoint = "{endpoint}"

[supervisor]
restart_backoff_s = 0.2
status_interval_s = 0.5

[services.stream_recorder]
out = "{rec}"
streams = ["smplx"]
flush_s = 0.1
heartbeat_s = 0.2

[services.recorder]
out = "{skel}"
flush_every = 1
heartbeat_s = 0.2

[services.rerun_logger]
rrd = "{rrd}"
log_images = false
log_meshes = false
heartbeat_s = 0.2
""")
    names = ("stream_recorder", "recorder", "rerun_logger")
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
    part2 = tmp_path / "live.part2.rrd"
    assert rrd.is_file() and part2.is_file(), sorted(p.name for p in tmp_path.iterdir())
    assert _recording_id(rrd) == _recording_id(part2)  # the viewer opens both as one recording

    # a new run of the appliance replaces the files (and the old recording's parts)
    with _appliance_up(cfg, rig, endpoint, names) as probe:
        _publish(probe, rig, range(100, 110))
    assert [r.body["frame"] for r in read_recording(rec, {"smplx"})] == list(range(100, 110))
    assert [json.loads(ln)["frame"] for ln in skel.read_text().splitlines()[1:]] == list(range(100, 110))
    assert not part2.exists()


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
    rec = SimpleNamespace(section="stream_recorder", out_path=f, on_start="append",
                          log=SimpleNamespace(info=lambda *a: None, warning=lambda *a: None))
    fh = StreamRecorder._open(rec)
    fh.close()
    moved = [p for p in tmp_path.iterdir() if p.name.startswith("rec.msgpack.unreadable-")]
    assert len(moved) == 1 and moved[0].read_bytes() == b"\xc1not a recording"
    assert f.stat().st_size == 0


def test_rerun_parts_of_a_run_share_its_recording_id(tmp_path, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    monkeypatch.setenv("APPLIANCE_RUN_DIR", str(run))
    rrd = tmp_path / "live.rrd"
    (tmp_path / "live.part2.rrd").write_bytes(b"old run")  # a part of an earlier run's recording
    logger = SimpleNamespace(section="rerun_logger", on_start="replace", _keep_id=RerunLogger._keep_id,
                             log=SimpleNamespace(info=lambda *a: None))
    path, rid = RerunLogger._rrd_part(logger, rrd)
    assert path == str(rrd) and not (tmp_path / "live.part2.rrd").exists()
    rrd.write_bytes(b"first part")
    path2, rid2 = RerunLogger._rrd_part(logger, rrd)
    assert path2 == str(tmp_path / "live.part2.rrd") and rid2 == rid
    Path(path2).write_bytes(b"second part")
    path3, rid3 = RerunLogger._rrd_part(logger, rrd)
    assert path3 == str(tmp_path / "live.part3.rrd") and rid3 == rid
