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
