"""``eval sim`` / ``demo`` with ``--detector onnx``: the configs they run put the rendered frames
and the dataset's rig into the inference service (no services are started here)."""

from __future__ import annotations

import pytest

from appliance.errors import ApplianceError
from tests._synthetic_scene import make_rig


def _dataset(tmp_path, images: bool):
    ds = tmp_path / "studio-img"
    ds.mkdir()
    make_rig(6).save(ds / "calibration.json")
    if images:
        (ds / "images").mkdir()
    return ds


def _check_onnx_services(services, ds):
    grabbers = sorted(n for n, s in services.items() if s.get("module", n) == "sim_grabber")
    assert len(grabbers) == 6
    assert all(services[g]["blank_images"] is False and services[g]["dataset"] == str(ds) for g in grabbers)
    inf = [s for n, s in services.items() if s.get("module", n) == "inference"]
    assert len(inf) == 1 and not any(s.get("module", n) == "sim_detector" for n, s in services.items())
    assert inf[0]["calibration"] == str(ds / "calibration.json")
    assert sorted(inf[0]["grabbers"]) == grabbers


def test_eval_sim_onnx_config_feeds_the_rendered_frames_to_the_inference_service(tmp_path):
    from appliance.commands.eval_sim import DETECTOR_CONFIGS, pipeline_config

    ds = _dataset(tmp_path, images=True)
    cfg = pipeline_config(ds, tmp_path / "rec.msgpack", tmp_path / "out.jsonl", DETECTOR_CONFIGS["onnx"])
    assert cfg["mode"] == "replay"
    _check_onnx_services(cfg["services"], ds)
    # the sim detector's config keeps grey frames
    sim = pipeline_config(ds, tmp_path / "rec.msgpack", tmp_path / "out.jsonl", DETECTOR_CONFIGS["sim"])
    assert all(s["blank_images"] for s in sim["services"].values() if s.get("module") == "sim_grabber")


def test_demo_onnx_config_feeds_the_rendered_frames_to_the_inference_service(tmp_path):
    from appliance.commands.demo import ONNX_CONFIG, studio_config

    ds = _dataset(tmp_path, images=True)
    cfg = studio_config(ds, tmp_path / "studio.jsonl", None, ONNX_CONFIG)
    _check_onnx_services(cfg["services"], ds)


def test_onnx_configs_refuse_a_dataset_without_images(tmp_path):
    from appliance.commands.demo import ONNX_CONFIG, studio_config
    from appliance.commands.eval_sim import DETECTOR_CONFIGS, pipeline_config

    ds = _dataset(tmp_path, images=False)
    with pytest.raises(ApplianceError, match="no rendered images"):
        pipeline_config(ds, tmp_path / "rec.msgpack", tmp_path / "out.jsonl", DETECTOR_CONFIGS["onnx"])
    with pytest.raises(ApplianceError, match="no rendered images"):
        studio_config(ds, tmp_path / "studio.jsonl", None, ONNX_CONFIG)


def test_demo_runs_the_real_networks_end_to_end(tmp_path):
    """``appliance demo --detector onnx`` on 4 rendered frames: every frame set goes through the
    inference service's networks and comes out fitted, with no error anywhere (this caught a
    service method that shadowed the base class's queueing and dropped every frame)."""
    import json
    import os
    import subprocess
    import sys

    from appliance.inference.models import load_manifest

    if len(load_manifest().get("models", {})) < 6:
        pytest.skip("models not installed (run `appliance models install`)")
    res = subprocess.run([sys.executable, "-m", "appliance.cli", "demo", "--detector", "onnx", "--frames", "4",
                          "--no-rrd", "--json", "--timeout", "120", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=240, env=dict(os.environ))
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["errors"] == 0 and out["dropped"] == 0, out
    assert out["hand_detections"]["messages"] == 4 and out["hand_detections"]["hands"] > 0, out
    assert out["face_detections"]["messages"] == 4, out
    assert out["fitting"]["frames"] == 4 and out["num_tracks"] == 2, out


def test_onnx_pipeline_fits_without_detector_offsets_and_its_ablation_refits_alike(tmp_path):
    """The real networks' BODY25 points are mapped to the model's joint centres: the onnx
    pipeline's fitting turns the detector observation model off, the run config carries that
    to the fitting service, and eval sim's ablation refits with the same table."""
    from appliance.commands.eval_sim import DETECTOR_CONFIGS, _fitting_table, pipeline_config
    from appliance.fitting import FittingConfig

    ds = _dataset(tmp_path, images=True)
    cfg = pipeline_config(ds, tmp_path / "rec.msgpack", tmp_path / "out.jsonl", DETECTOR_CONFIGS["onnx"])
    assert FittingConfig.from_table(cfg.get("fitting", {})).offset_frames == 0
    assert _fitting_table(DETECTOR_CONFIGS["onnx"]) == cfg["fitting"]
    # the sim detector keeps the default (offsets off there: body 8.2 -> 7.9 mm, hands 2.0 -> 2.1 mm)
    assert FittingConfig.from_table(_fitting_table(DETECTOR_CONFIGS["sim"])).offset_frames == FittingConfig().offset_frames > 0
