"""Calibration health check: per-camera reprojection residuals flag a rotated camera."""

from __future__ import annotations

import numpy as np

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.calibration.reprojection import check_calibration, turned_camera


def _frames(cams, n=12):
    rng = np.random.default_rng(5)
    frames = []
    for f in range(n):
        people = [person_pose((-0.8, 0.2 * np.sin(f / 3)), 0.3, 0.4 * f), person_pose((0.7, -0.3), 2.0, 0.3 * f)]
        frames.append(render_detections(cams, people, rng, noise_px=1.0)[0])
    return frames


def _rotated(cams, k, degrees):
    rig = turned_camera(cams, cams.names[k], degrees)
    np.testing.assert_allclose(rig[k].center, cams[k].center, atol=1e-9)   # same centre, turned
    return rig


def test_consistent_rig_has_no_suspect_and_a_rotated_camera_is_flagged():
    cams = make_rig(4)
    frames = _frames(cams)                               # detections of the true cameras
    good = check_calibration(cams, frames)
    assert good["suspect"] == []
    assert all(c["samples"] > 100 and c["median_px"] < 3.0 for c in good["cameras"].values())
    bad = check_calibration(_rotated(cams, 2, 1.0), frames)
    assert bad["worst"] == "2" and bad["suspect"] == ["2"]
    assert bad["cameras"]["2"]["median_px"] > 3 * good["cameras"]["2"]["median_px"]
    assert all(c["bias_px"] < 1.5 for c in good["cameras"].values()) and bad["cameras"]["2"]["bias_px"] > 5


def test_eval_calibration_command_on_shelf(shelf_dir, capsys):
    import json

    from appliance.cli import main

    assert main(["eval", "calibration", "--data", str(shelf_dir), "--max-frames", "60", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["frames"] == 60 and set(res["cameras"]) == {"0", "1", "2", "3", "4"}
    assert res["suspect"] == [] and all(c["median_px"] < 15 and c["bias_px"] < 4 for c in res["cameras"].values())
    assert main(["eval", "calibration", "--data", str(shelf_dir), "--ratio", "0.5"]) == 2


def test_a_half_degree_turn_of_one_shelf_camera_is_found(shelf_dir, capsys):
    import json

    from appliance.cli import main

    assert main(["eval", "calibration", "--data", str(shelf_dir), "--max-frames", "120", "--turn-camera", "4:0.5",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["suspect"] == ["4"] and res["worst"] == "4"
    assert main(["eval", "calibration", "--data", str(shelf_dir), "--turn-camera", "9:1"]) == 2
