"""Dataset export: byte-for-byte determinism and round trip through the dataset readers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from appliance.datasets.fourda import load_dataset
from appliance.datasets.groundtruth import read_skeleton_file
from appliance.errors import ConfigError
from appliance.sim.config import SimConfig, load_sim_config, sim_config_from_dict
from appliance.sim.detections import FrameSimulator
from appliance.sim.export import export_sequence, load_sim_dataset
from appliance.sim.rig import make_rig
from appliance.skeletons.shelf import from_body25
from test_sim_standin import StandInSequence, standin_gt_shelf


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    rig = make_rig(num_cameras=3, width=320, height=240, seed=5)
    seq = StandInSequence([(-0.4, 0.0), (0.45, 0.2)], T=3, ids=[4, 9])
    roots = []
    for name in ("a", "b"):
        root = tmp_path_factory.mktemp(name)
        export_sequence(seq, rig, root, SimConfig(), seed=11, gt_frame=standin_gt_shelf)
        roots.append(root)
    return rig, seq, roots


def test_same_seed_same_bytes(exported):
    _, _, (a, b) = exported
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b
    assert {"calibration.json", "gt.txt", "groundtruth.npz", "visibility.npz", "scene.json"} <= {str(f) for f in files_a}
    for f in files_a:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_detections_round_trip_through_the_4da_reader(exported):
    rig, seq, (root, _) = exported
    ds = load_dataset(root)
    assert ds.num_frames == 3 and ds.cameras.names == rig.names
    for cam_a, cam_b in zip(ds.cameras, rig):
        np.testing.assert_allclose(cam_a.K, cam_b.K)
        np.testing.assert_allclose(cam_a.dist, cam_b.dist)
    again = FrameSimulator(rig, SimConfig(), seed=11)
    for t in range(3):
        fd = again.simulate(seq, t)
        for v, cam in enumerate(rig):
            got = ds.frames[t][v]
            for j in range(25):
                want = fd.body[v].joints[j]
                assert got.joints[j].shape == want.shape
                # 6 decimals of normalised coordinates
                np.testing.assert_allclose(got.joints[j][:, :2], want[:, :2], atol=1e-6 * cam.width)
                np.testing.assert_allclose(got.joints[j][:, 2], want[:, 2], atol=1e-6)
            for p in range(26):
                np.testing.assert_allclose(got.pafs[p], fd.body[v].pafs[p], atol=1e-6)


def test_ground_truth_is_in_the_shelf_layout(exported):
    _, seq, (root, _) = exported
    J, frames = read_skeleton_file(root / "gt.txt")
    assert J == 15 and len(frames) == 3
    for t, people in enumerate(frames):
        assert sorted(people) == [4, 9]
        for p, pid in enumerate(seq.person_ids):
            m = people[int(pid)]
            np.testing.assert_allclose(m[:, :3], from_body25(seq.joints_body25[t, p]), atol=1e-6)
            np.testing.assert_array_equal(m[:, 3], 1.0)
            hips = 0.5 * (seq.joints_body25[t, p, 9] + seq.joints_body25[t, p, 12])
            np.testing.assert_allclose(m[14, :3], hips, atol=1e-6)


def test_sim_dataset_loads_back_for_the_services(exported):
    _, seq, (root, _) = exported
    data = load_sim_dataset(root)
    assert data.num_frames == 3
    assert data.cfg == SimConfig()
    assert data.visibility["hands"].shape == (3, 3, 2, 2, 21)
    np.testing.assert_allclose(data.groundtruth["hands"], seq.hands, atol=1e-6)
    rec = data.hands[0][0]
    assert rec["frame"] == 0 and all(r["side"] in ("left", "right") for r in rec["rois"])
    info = json.loads((root / "scene.json").read_text())
    assert info["seed"] == 11 and info["person_ids"] == [4, 9]


def test_sim_config_rejects_unknown_keys_and_bad_values(tmp_path):
    with pytest.raises(ConfigError, match="body.noise_pxx"):
        sim_config_from_dict({"body": {"noise_pxx": 1.0}})
    with pytest.raises(ConfigError, match="hand.miss_rate"):
        sim_config_from_dict({"hand": {"miss_rate": "a lot"}})
    path = tmp_path / "s.toml"
    path.write_text("[sim.body]\nnoise_px = 3.5\n[sim.hand]\nvisible_score = [0.5, 0.9]\n")
    cfg = load_sim_config(path)
    assert cfg.body.noise_px == 3.5 and cfg.hand.visible_score == (0.5, 0.9)


def test_configs_sim_toml_lists_the_defaults():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "configs" / "sim.toml"
    assert load_sim_config(path) == SimConfig()


@pytest.mark.slow
def test_appliance_sim_command_on_a_real_scene_is_deterministic(tmp_path):
    """`appliance sim` on an anny scene: same arguments, same bytes; the dataset loads back."""
    from appliance.cli import main

    outs = []
    for name in ("one", "two"):
        out = tmp_path / name
        argv = ["sim", "--scene", "duo_close", "--frames", "3", "--cameras", "3", "--seed", "2",
                "--width", "256", "--height", "256", "--out", str(out), "--json"]
        assert main(argv) == 0
        outs.append(out)
    files = sorted(p.relative_to(outs[0]) for p in outs[0].rglob("*") if p.is_file())
    assert len(files) >= 13
    for f in files:
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes(), f
    data = load_sim_dataset(outs[0])
    assert data.num_frames == 3 and len(data.cameras) == 3
    J, gt = read_skeleton_file(outs[0] / "gt.txt")
    assert J == 15 and sorted(gt[0]) == sorted(int(i) for i in data.groundtruth["person_ids"])
    # some body joints are seen and the candidates lie near the projected ground truth
    b25 = data.groundtruth["joints_body25"][0]
    cam = data.cameras[0]
    uv = cam.project(b25.reshape(-1, 3)).reshape(b25.shape[0], 25, 2)
    det = data.body[0][0]
    near = [np.min(np.linalg.norm(uv[:, j] - c[:2], axis=1)) for j in range(25) for c in det.joints[j]]
    assert len(near) > 20 and np.median(near) < 3.0


def test_sim_rrd_has_the_recording_layout(exported, tmp_path):
    """`appliance sim --rrd`: ground-truth skeletons, candidates and the layout of the appliance's recordings."""
    import subprocess
    import sys
    from pathlib import Path

    from appliance.sim.export import write_rrd

    rig, seq, (root, _) = exported
    rrd = write_rrd(seq, rig, tmp_path / "sim.rrd", dataset_dir=root)
    rerun = Path(sys.executable).with_name("rerun")
    assert subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, timeout=120).returncode == 0
    printed = subprocess.run([str(rerun), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120).stdout
    for entity in ("/viewport", "/world/skeletons/people", f"/world/cams/{rig.names[0]}/skeletons",
                   f"/world/cams/{rig.names[0]}/detections"):
        assert f"- {entity} -" in printed, entity


def test_a_dataset_written_over_another_keeps_none_of_its_images(tmp_path, capsys):
    """`appliance sim --images` and then, into the same folder, another scene without images
    (what `make demo` does to out/studio): before, the first scene's frames stayed and every
    consumer of images took them for the new scene's -- the networks scored against another
    scene's ground truth."""
    from appliance.cli import main
    from appliance.sim.playback import rendered_images

    out = tmp_path / "studio"
    common = ["--cameras", "2", "--width", "128", "--height", "128", "--out", str(out)]
    assert main(["sim", "--scene", "duo_close", "--frames", "2", "--seed", "1", "--images", *common]) == 0
    assert rendered_images(out) == out / "images" and len(list((out / "images").rglob("*.jpg"))) == 4
    assert main(["sim", "--scene", "duo_close", "--frames", "3", "--seed", "2", *common]) == 0
    assert not (out / "images").exists() and rendered_images(out) is None
    # a folder written before the fix: its scene.json says no images, the stale folder is not read
    (out / "images" / "0").mkdir(parents=True)
    (out / "images" / "0" / "000000.jpg").write_bytes(b"stale")
    assert rendered_images(out) is None
    capsys.readouterr()
    assert main(["eval", "inference", "--data", str(out), "--frames", "1"]) == 2
    assert "no rendered images of this dataset" in capsys.readouterr().err
