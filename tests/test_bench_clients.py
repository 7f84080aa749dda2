"""`appliance bench clients` at tiny size: the live sim studio with and without 2 client
processes; the JSON has the documented keys and types, every client received smplx frames,
and the windows alternate as documented. (The <= 5 % target is a benchmark figure, not
asserted here: docs/figures.md.)"""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_clients_tiny_run_reports_every_subscriber():
    res = subprocess.run([sys.executable, "-m", "appliance.cli", "bench", "clients", "--subscribers", "2",
                          "--seconds", "5", "--pairs", "1", "--warmup", "1", "--settle", "1", "--cameras", "2",
                          "--fps", "10", "--json"], capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["subscribers"] == 2
    for key in ("fps_without", "fps_with", "cpu_pipeline_pct_without", "cpu_pipeline_pct_with"):
        assert isinstance(out[key], (int, float)) and out[key] >= 0, key
    # a figure is null only where its window had no smplx message (a starved pipeline on a loaded host)
    if out["fps_without"] > 0:
        assert isinstance(out["slowdown_pct"], float) and out["slowdown_pct"] >= 0.0
        assert isinstance(out["fps_slowdown_pct"], float)
    assert out["camera_fps"] == 10.0
    for key in ("latency_ms_p50_without", "latency_ms_p50_with", "latency_slowdown_pct",
                "publish_latency_ms_p50_without", "publish_latency_ms_p50_with", "publish_latency_slowdown_pct"):
        assert out[key] is None or isinstance(out[key], (int, float)), key
    assert out["every_subscriber_received"] is True
    assert len(out["subscriber_frames"]) == 2 and all(n > 0 for n in out["subscriber_frames"])
    assert len(out["subscriber_fps"]) == 2 and all(isinstance(f, (int, float)) for f in out["subscriber_fps"])
    assert all(isinstance(c, (int, float)) and c >= 0 for c in out["subscriber_cpu_pct"])
    assert out["subscriber_rejected"] == 0
    assert [w["subscribers"] for w in out["windows"]] == [0, 2]
    assert all(w["stream"] == "smplx" for w in out["windows"])
    # the pipeline's own latency (to the smplx publication) is never above the delivery latency
    for w in out["windows"]:
        if w["publish_latency_ms_p50"] is not None:
            assert 0 < w["publish_latency_ms_p50"] <= w["latency_ms_p50"]
    assert len(out["load_avg"]) == 2
