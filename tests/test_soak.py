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
    cfg.write_text(f'[services.replay_source]\ndataset = "{data}"\nfps = 30.0\n\n[services.association]\n\n'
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

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)", "--section", "fitting", "--standby"])
    try:
        assert _service_of(proc.pid) == "fitting~standby"
        assert _service_of(proc.pid, {"fitting": proc.pid + 1}) == "fitting~standby"
        assert _service_of(proc.pid, {"fitting": proc.pid}) == "fitting"
    finally:
        proc.kill()
        proc.wait()
