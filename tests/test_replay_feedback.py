"""`appliance replay --feedback on`: the multi-process pipeline with the fitting service (body
only) and the feedback renderer; the association uses the rendered masks of the frame before,
waiting for them, so two runs write the same bytes."""

from __future__ import annotations

from appliance.commands.replay import base_config
from appliance.service.pipeline import replay_config, run_replay


def test_replay_config_with_feedback_runs_fitting_and_renderer(tmp_path):
    cfg = replay_config("ds", tmp_path / "o.jsonl", base=base_config(), feedback=True)
    svc = cfg["services"]
    assert svc["association"]["feedback"] == "rendered"
    assert svc["fitting"]["hands"] is False and svc["fitting"]["faces"] is False
    assert "feedback_renderer" in svc
    assert {"fitting", "feedback_renderer"} <= set(svc["replay_source"]["wait_for"])
    plain = replay_config("ds", tmp_path / "o.jsonl", base=base_config())["services"]
    assert "fitting" not in plain and plain["association"].get("feedback", "off") == "off"


def test_replay_with_feedback_is_the_same_every_run(tmp_path, shelf_dir):
    outs = []
    for i in range(2):
        res = run_replay(shelf_dir, tmp_path / f"run{i}.jsonl", max_frames=6, base=base_config(), timeout_s=240,
                         feedback=True)
        assert res.exit_code == 0 and res.frames_written == 6
        fb = res.stats["association"]["feedback"]
        # frames with tracks waited for the masks rendered from the frame before and used them
        assert fb["used"] >= 4 and fb["late"] == 0 and fb["missing"] == 0, fb
        outs.append(res.out.read_bytes())
    assert outs[0] == outs[1]
