"""`appliance demo` (what `make demo` runs) on a short studio scene, `appliance up --until-done`
on configs/studio.toml, and the lossless form of a live config."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from appliance.cli import main
from appliance.errors import ConfigError
from appliance.service.config import load_config
from appliance.service.supervisor import until_done_config

STUDIO_TOML = Path(__file__).resolve().parents[1] / "configs" / "studio.toml"


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_until_done_config_of_the_studio():
    live = load_config(STUDIO_TOML)
    cfg = until_done_config(live, STUDIO_TOML)
    assert live["mode"] == "live" and cfg["mode"] == "replay"
    s = cfg["services"]
    grabbers = [n for n, sec in s.items() if sec.get("module") == "sim_grabber"]
    assert len(grabbers) == 6
    for g in grabbers:
        assert set(s[g]["wait_for"]) == {"sim_detector", "association", "bootstrap", "fitting", "recorder",
                                         "stream_recorder", "rerun_logger"}
    assert s["recorder"]["eos_from"] == ["association", "bootstrap", "fitting"] and s["recorder"]["sink"] is True
    assert s["stream_recorder"]["eos_from"] == ["association", "bootstrap", "fitting"] and s["stream_recorder"]["sink"]
    assert s["rerun_logger"]["eos_from"] == ["sim_detector", "association", "bootstrap", "fitting"]
    assert s["rerun_logger"]["sink"]
    assert "wait_for" not in live["services"]["grabber_0"]          # the input is not modified
    with pytest.raises(ConfigError, match="source that ends"):
        until_done_config({"services": {"association": {}, "recorder": {}}})
    with pytest.raises(ConfigError, match="recorder or rerun_logger"):
        until_done_config({"services": {"replay_source": {"dataset": "x"}, "association": {}}})


@pytest.mark.slow
def test_demo_on_a_short_studio_scene(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["demo", "--out", str(out), "--frames", "30", "--json"]) == 0
    res = _last_json(capsys)
    assert res["scene"] == "studio" and res["dataset_generated"] is True
    assert res["frames"] == 30 and res["track_ids"] == [0, 1]
    assert res["people_per_frame"]["max"] == 2 and res["people_per_frame"]["mean"] > 1.8
    assert res["head_rule"] == "studio" and res["pcp"]["average"] >= 99.0
    assert res["hand_detections"]["messages"] == 30 and res["hand_detections"]["hands"] > 30
    assert res["face_detections"]["messages"] == 30 and res["face_detections"]["faces"] > 0
    # the bootstrap service associates every frame's hands (2 people: up to 4 hands a frame)
    assoc = res["hand_associations"]
    assert assoc["messages"] == 30 and 90 <= assoc["hands"] <= 120 and assoc["views_per_hand"] >= 3
    faces = res["face_associations"]
    assert faces["messages"] == 30 and 30 <= faces["faces"] <= 60 and faces["views_per_face"] >= 1
    assert res["errors"] == 0 and res["dropped"] == 0 and res["pipeline_fps"] > 0
    fit = res["fitting"]
    assert fit["frames"] == 30 and fit["person_frames"] >= 55 and fit["ms_per_person_frame"] > 0
    assert fit["mpjpe_mm"]["body"] < 40 and fit["mpjpe_mm"]["head"] < 30
    assert fit["mpjpe_mm"]["left_hand"] < 30 and fit["mpjpe_mm"]["right_hand"] < 30
    assert fit["hand_assignment_pct"] > 95
    assert set(res["latency_ms"]) >= {"sim_detector", "association", "bootstrap", "recorder"}
    jsonl, rrd = out / "studio.jsonl", out / "studio.rrd"
    assert Path(res["jsonl"]) == jsonl and rrd.stat().st_size > 1000
    assert len(jsonl.read_text().splitlines()) == 31
    assert not list(out.glob("*.run-config.json")) and not list(out.glob("*.stats.json"))
    # the second run reuses the dataset
    assert main(["demo", "--out", str(out), "--frames", "30", "--no-rrd", "--json"]) == 0
    res2 = _last_json(capsys)
    assert res2["dataset_generated"] is False and res2["frames"] == 30 and res2["rrd"] is None

    # `appliance up --config <studio.toml> --until-done`: the same services, from the command line
    dataset = Path(res["dataset"])
    text = STUDIO_TOML.read_text().replace('"out/studio"', json.dumps(str(dataset)))
    text = text.replace('"tcp/127.0.0.1:7447"', '"tcp/127.0.0.1:%d"' % _free_port())
    cfg_path = tmp_path / "studio_test.toml"
    cfg_path.write_text(text)
    work = tmp_path / "work"
    work.mkdir()
    import os

    cwd = os.getcwd()
    os.chdir(work)
    try:
        assert main(["up", "--config", str(cfg_path), "--until-done", "--timeout", "300"]) == 0
    finally:
        os.chdir(cwd)
    lines = (work / "out" / "studio_live.jsonl").read_text().splitlines()
    assert len(lines) == 31 and (work / "out" / "studio_live.rrd").exists()


def _free_port() -> int:
    from appliance.bus.session import free_local_port

    return free_local_port()
