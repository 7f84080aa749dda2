"""`appliance soak`, short: the live pipeline keeps running while services and the router are
killed and garbage arrives; every kill recovers, nothing is stuck, garbage is rejected."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.datasets.detections import write_detection_file

REPO = Path(__file__).resolve().parents[1]


def test_short_soak_recovers_every_kill(tmp_path):
    cams = make_rig(3)
    data = tmp_path / "data"
    cams.save(data / "calibration.json") if data.mkdir() is None else None
    (data / "detection").mkdir()
    rng = np.random.default_rng(0)
    frames = [render_detections(cams, [person_pose((0, 0), 0.05 * f)], rng)[0] for f in range(60)]
    for v, cam in enumerate(cams):
        write_detection_file(data / "detection" / f"{cam.name}.txt", [fr[v] for fr in frames], cam.width, cam.height)
    cfg = tmp_path / "soak.toml"
    # the rig names its calibration source, as the studio configs do: a restarted service that
    # has no calibration yet would otherwise take the soak's stray one-camera calibration first
    cfg.write_text(f'[bus]\ncalibration_from = "replay_source"\n\n'
                   f'[services.replay_source]\ndataset = "{data}"\nfps = 30.0\n\n[services.association]\n\n'
                   f'[services.recorder]\nout = "{tmp_path / "x.jsonl"}"\n')
    res = subprocess.run([sys.executable, "-m", "appliance.cli", "soak", "--config", str(cfg), "--minutes", "0.4",
                          "--kill-every", "4", "--burst-every", "8", "--json"], cwd=REPO, capture_output=True,
                         text=True, timeout=180)
    assert "NaN" not in res.stdout
    fig = json.loads(res.stdout.strip().splitlines()[-1])
    assert res.returncode == 0, res.stdout + res.stderr
    assert fig["kills"] >= 2 and fig["recovered"] == fig["kills"]
    assert fig["stuck"] == 0
    assert fig["rejected"] > 0 and fig["frames"] > 0
    assert set(fig) >= {"kills", "recovered", "max_recovery_s", "frames_lost_pct", "rejected", "rss_growth_pct", "stuck"}
    # the recorder's file holds the run's frames, its kills' downtime apart (a restart continues it)
    assert fig["recorded_pct"]["recorder"] >= 50.0, (fig["recorded_pct"], fig["kills_by_service"])


def test_rss_growth_counts_a_leak_not_a_restart():
    from appliance.service.soak import _rss_figures

    def series(pid0, kb_at, t_end=600, restart_at=None):
        out, pid, born = [], pid0, -60.0
        for t in range(0, t_end, 2):
            if restart_at is not None and t >= restart_at and pid == pid0:
                pid, born = pid0 + 1, float(t)
            out.append((float(t), pid, kb_at(t - born), t - born))
        return out

    steady = lambda age: 100_000 + min(age, 60) * 500          # noqa: E731 - warms up, then flat
    rss_by = {"a": series(10, steady), "b": series(20, steady, restart_at=500)}
    total = [(t, sum(kb for tt, _, kb, _ in v if tt == t)) for t in range(0, 600, 2) for v in [rss_by["a"] + rss_by["b"]]]
    fig = _rss_figures(total, rss_by, 600.0, 120.0)
    assert abs(fig["rss_growth_pct"]) < 1.0                    # a warm-up and a restart are no growth
    assert fig["rss_by_service"]["b"]["processes"] == 2
    rss_by["a"] = series(10, lambda age: 100_000 + 100 * age)  # a leak: 100 kB/s
    fig = _rss_figures(total, rss_by, 600.0, 120.0)
    assert fig["rss_by_service"]["a"]["growth_pct"] > 20
    assert fig["rss_growth_pct"] > 10


def test_a_spare_that_took_over_is_labelled_as_the_service():
    """A warm spare keeps --standby in its command line after it takes over; the soak's RSS
    labels follow the service's heartbeat pid instead."""
    from appliance.service.soak import _service_of

    import time

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)", "--section", "fitting", "--standby"])
    try:
        deadline = time.monotonic() + 10  # until the child has exec'd (its command line is its own)
        while b"--standby" not in Path(f"/proc/{proc.pid}/cmdline").read_bytes() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _service_of(proc.pid) == "fitting~standby"
        assert _service_of(proc.pid, {"fitting": proc.pid + 1}) == "fitting~standby"
        assert _service_of(proc.pid, {"fitting": proc.pid}) == "fitting"
    finally:
        proc.kill()
        proc.wait()


class _Sample:
    def __init__(self, data: bytes):
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def test_ids_reused_is_checked_against_the_ground_truth():
    """An id that comes back far away for the same true person is no reuse; an id that moves
    over to the other true person is one (counted once), and a fresh id for them is none."""
    from appliance.bus.codec import encode
    from appliance.bus.session import BusSettings
    from appliance.service.soak import _Monitor

    T = 10
    joints = np.zeros((T, 2, 25, 3))
    joints[:, 0] = np.linspace(0, 0.5, 25)[None, :, None]          # person 0 near the origin
    joints[:, 1] = joints[:, 0] + np.array([3.0, 0.0, 0.0])         # person 1 three metres away
    joints[5:, 0] += np.array([0.0, 2.0, 0.0])                      # person 0 jumps 2 m at frame 5
    mon = _Monitor(BusSettings.from_dict({}), (joints, np.ones((T, 2), bool)))

    def publish(frame, people):
        body = {"frame": frame, "timestamp_ns": frame, "epoch": 1,
                "people": [{"id": i, "joints": np.concatenate([joints[frame % T, p] + 0.01, np.ones((25, 1))], 1)}
                           for i, p in people]}
        mon.on_skeletons(_Sample(encode("skeletons", body)))

    publish(0, [(7, 0), (8, 1)])
    publish(6, [(7, 0), (8, 1)])          # person 0 came back 2 m away with its id: not a reuse
    assert mon.ids_reused == 0 and mon.gt_matched == 4
    publish(7, [(7, 1), (9, 0)])          # id 7 now names person 1: a reuse; 9 is new
    publish(8, [(7, 1), (9, 0)])          # the same reuse is not counted again
    assert mon.ids_reused == 1
    assert mon.ids_reused_detail == [{"track": [1, 7], "was": 0, "now": 1, "frame": 7}]
    publish(12, [(8, 1)])                 # frame 12 is scene frame 2 (the source loops)
    assert mon.ids_reused == 1 and mon.gt_matched == mon.gt_checked == 9


def test_soak_kill_names_a_service_of_the_config(tmp_path):
    """``--kill`` restricts the kills to named services; a name the config does not have is
    refused before anything starts, naming it and the services there are."""
    cfg = tmp_path / "soak.toml"
    cfg.write_text(f'[services.replay_source]\ndataset = "{tmp_path}"\nfps = 30.0\n\n[services.association]\n')
    res = subprocess.run([sys.executable, "-m", "appliance.cli", "soak", "--config", str(cfg), "--minutes", "0.1",
                          "--kill", "association,asociation"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode != 0
    assert "asociation" in res.stderr and "not a service of this config" in res.stderr
    assert "replay_source" in res.stderr and "router" in res.stderr


def test_recorded_pct_matches_frames_and_counts_when_they_repeat(tmp_path):
    from appliance.service.soak import recorded_pct

    rec = tmp_path / "s.jsonl"
    rec.write_text('{"joint_names": []}\n' + "".join(f'{{"frame":{f}}}\n' for f in [5, 6, 7, 99]) + '{"fra')
    cfg = {"services": {"recorder": {"out": str(rec)}, "other": {"module": "association"}}}
    assert recorded_pct(cfg, [4, 5, 6, 7]) == {"recorder": 75.0}       # 99 was never seen: not counted
    assert recorded_pct(cfg, [5, 6, 5, 6, 7, 8, 5, 6]) == {"recorder": 50.0}  # a looping source: counts


def test_a_held_shape_that_changes_is_counted_once_per_change():
    """The shape of (epoch, id) may change over its first fits; once held, each change counts
    (a fitting service that estimated it again after a restart); another epoch is another person."""
    from appliance.bus.codec import encode
    from appliance.bus.session import BusSettings
    from _stream_people import smplx_message, stream_people
    from appliance.fitting.layout import make_layout
    from appliance.service.soak import _Monitor

    LAYOUT = make_layout(52, False)
    mon = _Monitor(BusSettings.from_dict({}))
    mon.shape_held_after = 3

    def publish(frame, shape, epoch=1):
        person = stream_people(LAYOUT, frames=1, track_id=4)[0]
        person["shape"] = np.full(6, shape, np.float32)
        body = dict(smplx_message([person], frame), epoch=epoch)
        mon.on_smplx(_Sample(encode("smplx", body)))

    for f, shape in enumerate([0.1, 0.2, 0.5, 0.5, 0.5]):    # estimated over the first fits, then held
        publish(f, shape)
    assert mon.shape_changes == 0
    publish(5, 0.6)                                          # estimated again: a change
    publish(6, 0.6)
    assert mon.shape_changes == 1
    for f, shape in enumerate([0.9, 0.3, 0.3, 0.3], 7):     # a new epoch's person 4 is someone else
        publish(f, shape, epoch=2)
    assert mon.shape_changes == 1
    assert sum(held is not None for _, held in mon.shapes.values()) == 2
