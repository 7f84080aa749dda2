"""The whole config is checked before any process starts: every table, the services' own
declared settings, "did you mean" for typos, types and ranges, loopback endpoints, ports;
the services' settings docs are generated from their declarations."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from appliance.bus.session import BusSettings, parse_endpoint
from appliance.errors import ConfigError
from appliance.service import config_check as cc
from appliance.service.config import Setting, Settings, check_table, load_config

REPO = Path(__file__).resolve().parents[1]


def base_cfg(**services):
    return {"bus": {"rig": "c", "endpoint": "tcp/127.0.0.1:7999"},
            "services": services or {"recorder": {"out": "out/x.jsonl"}}}


def problems(cfg) -> str:
    with pytest.raises(ConfigError) as info:
        cc.check_config(cfg, "t.toml")
    return str(info.value)


def test_every_shipped_config_passes():
    for path in sorted((REPO / "configs").glob("*.toml")):
        cfg = load_config(path)
        if "services" in cfg or "bus" in cfg:
            cc.check_config(cfg, str(path))


def test_misspelt_service_key_gets_did_you_mean():
    msg = problems(base_cfg(recorder={"out": "x.jsonl", "flush_evry": 3}))
    assert "[services.recorder]" in msg and "'flush_evry' (did you mean 'flush_every'?)" in msg


def test_wrong_type_and_range_are_named():
    msg = problems(base_cfg(bootstrap={"iou_threshold": "0.5"}))
    assert "[services.bootstrap] iou_threshold = '0.5': expected a number" in msg
    msg = problems(base_cfg(bootstrap={"iou_threshold": 1.5}))
    assert "iou_threshold = 1.5: must be <= 1.0" in msg
    msg = problems(base_cfg(sim_detector={"dataset": "d", "hand_rois": "boxes"}))
    assert "hand_rois = 'boxes': expected one of 'skeletons', 'ground_truth'" in msg


def test_supervisor_and_bus_values_are_checked():
    cfg = base_cfg()
    cfg["supervisor"] = {"restart_backoff_s": "0.5"}
    cfg["bus"]["shm"] = "yes"
    msg = problems(cfg)
    assert "[supervisor] restart_backoff_s = '0.5': expected a number" in msg
    assert "[bus] shm = 'yes': expected true or false" in msg
    assert "2 problem(s)" in msg  # every problem at once, not one per attempt


def test_unknown_top_level_key_and_bad_mode():
    cfg = base_cfg()
    cfg["asociation"] = {}
    cfg["mode"] = "batch"
    msg = problems(cfg)
    assert "'asociation' (did you mean 'association'?)" in msg
    assert "mode = 'batch'" in msg


def test_library_table_is_checked():
    cfg = base_cfg()
    cfg["association"] = {"min_veiws": 2}
    assert "min_veiws" in problems(cfg)


def test_required_setting_unknown_module_and_bad_references():
    assert "[services.replay_source] dataset: required" in problems(base_cfg(replay_source={}))
    assert "no services/recordr.py (did you mean 'recorder'?)" in problems(base_cfg(rec={"module": "recordr"}))
    msg = problems(base_cfg(recorder={"eos_from": ["asociation"]}, association={}))
    assert "eos_from: no service 'asociation' (did you mean 'association'?)" in msg
    assert "set rrd, connect or spawn" in problems(base_cfg(rerun_logger={}))


@pytest.mark.parametrize("endpoint,ok", [
    ("tcp/127.0.0.1:7447", True), ("tcp/127.0.0.2:7447", True), ("tcp/127.255.0.9:1", True),
    ("tcp/[::1]:7447", True), ("tcp/localhost:7447", True),
    ("tcp/0.0.0.0:7447", False), ("tcp/10.0.0.1:7447", False), ("tcp/[::]:7447", False),
])
def test_all_of_127_8_and_ipv6_loopback_count_as_loopback(endpoint, ok):
    if ok:
        BusSettings.from_dict({"endpoint": endpoint})
    else:
        with pytest.raises(ConfigError, match="not a loopback"):
            BusSettings.from_dict({"endpoint": endpoint})


@pytest.mark.parametrize("endpoint,why", [
    ("tcp/127.0.0.1", "no port"), ("tcp/127.0.0.1:99999", "not in 1..65535"), ("tcp/127.0.0.1:0", "not in 1..65535"),
    ("tcp/127.0.0.1:abc", "not in 1..65535"), ("udp/127.0.0.1:7447", "expected tcp/HOST:PORT"),
    ("tcp/::1:7447", "in brackets"),
])
def test_malformed_endpoints_and_ports(endpoint, why):
    with pytest.raises(ConfigError, match=why):
        parse_endpoint(endpoint)


def test_settings_declared_get_checks_and_legacy_get_still_works():
    decl = (Setting("n", 3, "count", min=1), Setting("names", [], "names", items=str))
    s = Settings({"n": 2, "old": "x"}, "services.t", decl)
    assert s.get("n") == 2 and s.get("names") == []
    assert s.get("old", "d", str) == "x"  # an undeclared key, read the older way
    s.finish()
    with pytest.raises(ConfigError, match="must be >= 1"):
        Settings({"n": 0}, "w", decl).get("n")
    with pytest.raises(ConfigError, match="item 0 3 is not a string"):
        Settings({"names": [3]}, "w", decl).get("names")
    with pytest.raises(ConfigError, match="did you mean 'names'"):
        Settings({"nmes": []}, "w", decl).finish()
    assert check_table({"n": 5}, decl, "w") == {"n": 5, "names": []}


def test_every_service_declares_its_settings_and_docs_are_in_step():
    for module in cc.service_modules():
        assert cc.service_class(module).SETTINGS is not None, f"services/{module}.py declares no SETTINGS"
    assert cc.stale_docs() == [], "run `appliance services --write-docs`"


def test_up_refuses_a_bad_config_before_starting_anything(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[bus]\nrig = "c"\nendpoint = "tcp/127.0.0.1:99999"\n[services.recorder]\nflush_evry = 3\n')
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg)], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert time.monotonic() - t0 < 10
    assert res.returncode != 0
    assert "99999" in res.stderr and "did you mean 'flush_every'" in res.stderr
    assert "Traceback" not in res.stderr
