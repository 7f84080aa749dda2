"""Rig calibration from a ChArUco board: rendering, detection, bundle adjustment, the commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from appliance.calibration.board import parse_board, world_from_floor_board
from appliance.calibration.bundle import _jacobian, _slices, bundle_adjust, predict, rotation_exp
from appliance.calibration.calibrate import calibrate, compare_rigs
from appliance.calibration.charuco import CharucoFinder
from appliance.calibration.synthetic import synthetic_problem
from appliance.errors import ConfigError
from appliance.sim.charuco import BoardRenderer, CharucoSceneConfig, board_poses, render_sequence
from appliance.sim.rig import make_rig

BOARD = parse_board(None)


def test_board_spec_parsing_and_errors(tmp_path):
    b = parse_board("5x4:0.05:0.035:4X4_50")
    assert (b.squares_x, b.squares_y, b.dictionary, b.num_corners) == (5, 4, "DICT_4X4_50", 12)
    np.testing.assert_allclose(b.corners()[5], [0.1, 0.1, 0.0])
    (tmp_path / "b.json").write_text(json.dumps(b.to_dict()))
    assert parse_board(str(tmp_path / "b.json")) == b
    for bad in ("8x6:0.1", "8x6:0.1:0.2", "2x6:0.1:0.05", "8x6:0.1:0.05:DICT_NOPE"):
        with pytest.raises(ConfigError):
            parse_board(bad)
    R, t = world_from_floor_board(BOARD)
    centre = R @ np.r_[np.array(BOARD.size) / 2, 0] + t
    np.testing.assert_allclose(centre, 0, atol=1e-12)
    assert R[2, 2] == -1.0  # board z (into the board) points down: the printed face looks up
    from appliance.calibration.calibrate import _floor_world

    rig = make_rig(num_cameras=2, seed=0)
    Rs, ts = board_poses(rig, BOARD, CharucoSceneConfig(frames=5, seed=0))
    Rw, tw = _floor_world(BOARD, Rs[:3], ts[:3])  # three boards on the floor of the true world
    np.testing.assert_allclose(Rw, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(tw, 0, atol=1e-12)
    turn = rotation_exp(np.array([0.0, 0.0, 0.3]))  # the same seen from a turned, raised frame
    Rw, tw = _floor_world(BOARD, turn @ Rs[:3], ts[:3] @ turn.T + [0, 0, 2.0])
    np.testing.assert_allclose(Rw @ turn, np.eye(3), atol=1e-12)


def test_rendered_board_corners_sit_where_the_distorted_camera_projects_them():
    rig = make_rig(num_cameras=2, width=640, height=640, seed=4)
    assert rig[0].has_distortion
    Rs, ts = board_poses(rig, BOARD, CharucoSceneConfig(frames=12, seed=4))
    ren, finder = BoardRenderer(BOARD), CharucoFinder(BOARD)
    errs = []
    for f in range(1, 12):
        for cam in rig:
            d = finder.find(ren.render(cam, Rs[f], ts[f], noise=1.0), f)
            if d is not None:
                errs.append(d.uv - cam.project(BOARD.corners()[d.ids] @ Rs[f].T + ts[f]))
    e = np.linalg.norm(np.concatenate(errs), axis=1)
    assert len(e) > 100
    assert np.median(e) < 0.15 and np.abs(np.concatenate(errs).mean(0)).max() < 0.05  # sub-pixel, unbiased


def test_analytic_jacobian_matches_finite_differences():
    rig = make_rig(num_cameras=3, seed=1)
    _, state, obs = synthetic_problem(rig, BOARD, poses=12, seed=1)
    state.intr[:, 4:] = [0.03, -0.01, 3e-4, -2e-4, 0.002]
    obs = obs.subset(np.arange(0, len(obs), 7))
    Jc, Jp, _ = _jacobian(state, obs, _slices(obs, 3))
    h = 1e-6
    for k in (0, 3, 4, 7, 8):
        a, b = state.copy(), state.copy()
        a.intr[:, k] += h
        b.intr[:, k] -= h
        np.testing.assert_allclose((predict(a, obs) - predict(b, obs)) / (2 * h), Jc[:, :, k], rtol=1e-4, atol=1e-3)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        a, b = state.copy(), state.copy()
        a.Rc, b.Rc = rotation_exp(e) @ a.Rc, rotation_exp(-e) @ b.Rc
        np.testing.assert_allclose((predict(a, obs) - predict(b, obs)) / (2 * h), Jc[:, :, 9 + k], rtol=1e-4, atol=1e-3)
        a, b = state.copy(), state.copy()
        a.Rp, b.Rp = rotation_exp(e) @ a.Rp, rotation_exp(-e) @ b.Rp
        np.testing.assert_allclose((predict(a, obs) - predict(b, obs)) / (2 * h), Jp[:, :, k], rtol=1e-4, atol=1e-3)
        a, b = state.copy(), state.copy()
        a.tp[:, k] += h
        b.tp[:, k] -= h
        np.testing.assert_allclose((predict(a, obs) - predict(b, obs)) / (2 * h), Jp[:, :, 3 + k], rtol=1e-4, atol=1e-3)


def test_bundle_adjustment_recovers_a_perturbed_rig():
    rig = make_rig(num_cameras=4, seed=2)
    truth, start, obs = synthetic_problem(rig, BOARD, poses=60, noise_px=0.1, seed=2)
    res = bundle_adjust(start, obs)
    assert res.rms_initial > 10 and abs(res.rms - 0.1 * np.sqrt(2)) < 0.02  # down to the noise
    st = res.state
    assert np.abs(st.intr[:, :2] / truth.intr[:, :2] - 1).max() < 2e-3
    ang = np.degrees(np.arccos(np.clip((np.trace(st.Rc @ truth.Rc.transpose(0, 2, 1), axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 0.3
    np.testing.assert_allclose(st.tc, truth.tc, atol=1e-2)
    np.testing.assert_allclose(st.intr[:, 4], truth.intr[:, 4], atol=5e-3)  # k1
    best = bundle_adjust(truth, obs)  # started at the answer: the same minimum
    assert abs(best.rms - res.rms) < 1e-6
    np.testing.assert_allclose(best.state.intr, st.intr, rtol=1e-5, atol=1e-6)


def test_calibration_from_rendered_images_recovers_the_true_rig():
    rig = make_rig(num_cameras=4, width=640, height=640, seed=5)
    finder = CharucoFinder(BOARD)
    dets = {c.name: [] for c in rig}
    for f, v, img in render_sequence(rig, BOARD, CharucoSceneConfig(frames=70, seed=5)):
        d = finder.find(img, f)
        if d is not None:
            dets[rig[v].name].append(d)
    cal = calibrate(dets, {c.name: (c.width, c.height) for c in rig}, BOARD)
    cmp = compare_rigs(cal.cameras, rig)
    assert cal.cameras.names == rig.names and cal.world.startswith("floor board")
    assert cal.rms_px < 0.4
    assert cmp["rotation_error_deg_max"] < 0.5 and cmp["center_error_mm_max"] < 25  # small images, few poses: the strict figures are `appliance eval calibrate`
    assert cmp["focal_error_pct_max"] < 0.5
    assert all(s.connected and s.views_used >= 10 for s in cal.stats.values())
    from appliance.calibration.calibrate import align_rigid

    aligned = compare_rigs(align_rigid(cal.cameras, rig), rig)
    assert aligned["center_error_mm_max"] <= cmp["center_error_mm_max"] + 1e-9


def test_calibrate_command_on_the_charuco_scene(tmp_path, last_json):
    import cv2

    from appliance.cli import main

    data = tmp_path / "scene"
    assert main(["sim", "--scene", "charuco", "--cameras", "4", "--frames", "70", "--width", "640",
                 "--height", "640", "--seed", "5", "--out", str(data), "--json"]) == 0
    assert last_json()["frames"] == 70
    assert len(list((data / "images" / "2").glob("*.png"))) == 70
    blank = data / "images" / "9"  # a camera that never saw the board
    blank.mkdir()
    for k in range(70):
        cv2.imwrite(str(blank / f"{k:06d}.png"), np.full((640, 640), 110, np.uint8))
    out = tmp_path / "cal" / "calibration.toml"
    assert main(["calibrate", "--images", str(data), "--board", str(data / "board.json"), "--out", str(out),
                 "--report", str(tmp_path / "report"), "--json"]) == 0
    rep = last_json()
    assert set(rep["cameras"]) == {"0", "1", "2", "3", "9"}
    assert rep["cameras"]["9"]["views_detected"] == 0 and not rep["cameras"]["9"]["connected"]
    assert any(w.startswith("camera 9: too few views") for w in rep["warnings"])
    assert rep["rms_px"] < 0.5 and rep["graph"]
    assert (tmp_path / "report" / "coverage_0.png").exists() and (tmp_path / "report" / "report.json").exists()
    from appliance.calibration.formats import load_calibration
    from appliance.geometry import CameraGroup

    got, true = load_calibration(out), CameraGroup.load(data / "calibration.json")
    assert compare_rigs(got, true)["center_error_mm_max"] < 30
    assert main(["calibrate", "--camera", f"0={data / 'images' / '0'}", "--out", str(out)]) == 2  # one camera
    assert main(["calibrate", "--camera", "0=/nonexistent", "--camera", "1=/nonexistent2", "--out", str(out)]) == 2


def test_guided_capture_coverage_and_floor_frame(tmp_path):
    from appliance.calibration.guided import CoverageRerunLog, GuidedCapture

    rig = make_rig(num_cameras=3, width=640, height=640, seed=5)
    clock = iter(np.arange(0, 100, 0.5))
    g = GuidedCapture(BOARD, rig.names, min_views=5, min_cover=0.05, clock=lambda: next(clock))
    assert not g.ready() and g.floor_frame is None
    images: dict = {}
    rrd = tmp_path / "coverage.rrd"
    log = CoverageRerunLog(rrd=str(rrd))
    for f, v, img in render_sequence(rig, BOARD, CharucoSceneConfig(frames=30, seed=5, floor_poses=1)):
        images[rig[v].name] = img
        if len(images) == 3:
            g.add(100 + f, images)
            log.log(g)
            images = {}
    log.close()
    # the coverage went to rerun: per camera the grid image and the corners seen
    import subprocess
    import sys
    from pathlib import Path

    rerun = Path(sys.executable).with_name("rerun")
    assert subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    printed = subprocess.run([str(rerun), "rrd", "print", str(rrd)], capture_output=True, text=True).stdout
    for cam in rig.names:
        assert f"- /calibration/{cam}/coverage -" in printed and f"- /calibration/{cam}/corners -" in printed
    assert g.floor_frame == 100  # the floor board: seen by every camera in the first seconds
    assert g.ready() and all(len(g.detections[c]) >= 5 for c in rig.names)
    lines = g.coverage_lines()
    assert len(lines) == 9 and lines[0].startswith("0:") and any(ch in "".join(lines) for ch in ".o#")


@pytest.mark.slow
def test_live_calibration_from_grabber_frames_on_the_bus(last_json, tmp_path):
    import threading
    import time

    from appliance.bus import keys
    from appliance.bus.codec import encode
    from appliance.bus.session import BusSettings, free_local_port
    from appliance.cli import main
    from appliance.service.testing import BusProbe

    rig = make_rig(num_cameras=4, width=640, height=640, seed=5)
    sets: list[dict] = [{} for _ in range(70)]
    for f, v, img in render_sequence(rig, BOARD, CharucoSceneConfig(frames=70, seed=5, floor_poses=1)):
        sets[f][rig[v].name] = img
    settings = BusSettings(rig="cal", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    out = tmp_path / "live.json"
    codes = []
    with BusProbe(settings) as probe:
        t = threading.Thread(target=lambda: codes.append(main([
            "calibrate", "--live", "--cameras", "0,1,2,3", "--endpoint", settings.endpoint, "--rig", "cal",
            "--seconds", "120", "--interval", "0", "--buffer", "80", "--frame-sets", "70", "--min-views", "1000", "--out", str(out), "--json"])))
        t.start()
        # until the command subscribes to every camera (its start-up is slow on a loaded machine:
        # a fixed 1 s lost the first frame sets once in CI)
        pubs = [probe.session.declare_publisher(keys.camera_frame("cal", c)) for c in "0123"]
        probe.wait(lambda: all(p.matching_status.matching for p in pubs), 120, "the calibrate command's subscriptions")
        probe.put(keys.camera_frame("cal", "0"), b"\x00garbage")  # rejected, not fatal
        for seq, images in enumerate(sets):
            for name, img in images.items():
                body = {"camera": name, "seq": seq, "t_trigger_ns": seq, "t_host_ns": time.time_ns(),
                        "encoding": "mono8", "image": img}
                # blocking: Zenoh drops a put on a full queue (seen once in CI: a frame set lost)
                probe.put(keys.camera_frame("cal", name), encode("camera_frame", body), block=True)
            time.sleep(0.02)
        t.join(timeout=150)
    assert codes == [0]
    rep = last_json()
    assert rep["world"].startswith("floor board (frame 0)")
    assert rep["frames_read"] == {"0": 70, "1": 70, "2": 70, "3": 70}  # every frame set searched, in order
    assert sum(c["views_detected"] for c in rep["cameras"].values()) > 80
    got = __import__("appliance.geometry", fromlist=["CameraGroup"]).CameraGroup.load(out)
    assert compare_rigs(got, rig)["center_error_mm_max"] < 30
