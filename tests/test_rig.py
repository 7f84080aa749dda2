"""Synthetic studio rig: geometry, intrinsics, determinism, calibration round trip."""

import json

import numpy as np
import pytest

from appliance.errors import ConfigError
from appliance.geometry.camera import CameraGroup
from appliance.render.room import Room
from appliance.sim.rig import RigConfig, horizontal_fov_deg, make_rig


@pytest.fixture(scope="module")
def rig():
    return make_rig(num_cameras=6, width=1024, height=1024, seed=0)


def test_defaults_names_and_size(rig):
    assert len(rig) == 6
    assert rig.names == [str(i) for i in range(6)]
    assert all((c.width, c.height) == (1024, 1024) for c in rig)


def test_fov_heights_and_radius_within_ranges():
    for seed in range(5):
        cams = make_rig(num_cameras=8, width=640, height=480, seed=seed)
        for c in cams:
            assert 50.0 <= horizontal_fov_deg(c) <= 70.0
            assert 1.5 <= c.center[2] <= 2.5
            assert 3.0 * 0.95 - 1e-9 <= np.linalg.norm(c.center[:2]) <= 3.0 * 1.05 + 1e-9
            assert np.allclose(c.R @ c.R.T, np.eye(3), atol=1e-9)
            assert np.linalg.det(c.R) == pytest.approx(1.0)
            assert c.K[0, 0] == c.K[1, 1]
            assert abs(c.K[0, 2] - 319.5) <= 0.005 * 640 + 1e-9


def test_cameras_see_the_capture_area_centre_looking_slightly_down(rig):
    for c in rig:
        for point in ([0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.8]):
            uv, z = c.project(np.array([point]), return_depth=True)
            assert z[0] > 0
            assert 0 <= uv[0, 0] <= c.width - 1 and 0 <= uv[0, 1] <= c.height - 1, (c.name, point, uv)
        optical_axis_world = c.R[2]
        assert -0.6 < optical_axis_world[2] < 0.0  # slightly downward
        # aimed near the capture-area centre at ~1 m height: centre of image close to it
        uv = c.project(np.array([[0.0, 0.0, 1.0]]))[0]
        assert np.hypot(uv[0] - c.K[0, 2], uv[1] - c.K[1, 2]) < 0.1 * c.width


def test_cameras_evenly_spread_around():
    cams = make_rig(num_cameras=6, seed=3)
    az = np.sort(np.arctan2([c.center[1] for c in cams], [c.center[0] for c in cams]))
    gaps = np.diff(np.concatenate([az, az[:1] + 2 * np.pi]))
    assert np.all(np.abs(np.rad2deg(gaps) - 60.0) <= 10.0 + 1e-9)


def test_distortion_mild_and_optional(rig):
    for c in rig:
        k1, k2, p1, p2, k3 = c.dist
        assert -0.05 <= k1 <= 0.05 and -0.01 <= k2 <= 0.01
        assert abs(p1) <= 5e-4 and abs(p2) <= 5e-4 and k3 == 0.0
    assert any(c.has_distortion for c in rig)
    plain = make_rig(seed=0, distortion=False)
    assert not any(c.has_distortion for c in plain)
    # same geometry with and without distortion
    for a, b in zip(rig, plain):
        assert np.allclose(a.K, b.K) and np.allclose(a.R, b.R) and np.allclose(a.t, b.t)


def test_deterministic_for_a_seed():
    a, b, c = make_rig(seed=7), make_rig(seed=7), make_rig(seed=8)
    for x, y in zip(a, b):
        assert np.array_equal(x.K, y.K) and np.array_equal(x.R, y.R) and np.array_equal(x.t, y.t)
        assert np.array_equal(x.dist, y.dist)
    assert not all(np.allclose(x.t, z.t) for x, z in zip(a, c))


def test_config_object_and_resolution():
    cfg = RigConfig(num_cameras=4, width=2048, height=2048, seed=1)
    cams = cfg.make()
    assert len(cams) == 4 and cams[0].width == 2048
    same = make_rig(num_cameras=4, width=2048, height=2048, seed=1)
    assert np.array_equal(cams[2].K, same[2].K)
    # FOV is resolution independent
    small = make_rig(num_cameras=4, width=512, height=512, seed=1)
    assert horizontal_fov_deg(small[1]) == pytest.approx(horizontal_fov_deg(cams[1]))


def test_calibration_json_round_trip(tmp_path, rig):
    path = tmp_path / "calibration.json"
    rig.save(path)
    data = json.loads(path.read_text())
    assert set(data) == set(rig.names)
    assert len(data["0"]["distCoeff"]) == 5 and data["0"]["imgSize"] == [1024, 1024]
    loaded = CameraGroup.load(path)
    assert loaded.names == rig.names
    for a, b in zip(rig, loaded):
        assert np.allclose(a.K, b.K) and np.allclose(a.R, b.R) and np.allclose(a.t, b.t)
        assert np.allclose(a.dist, b.dist) and (a.width, a.height) == (b.width, b.height)
        X = np.array([[0.3, -0.2, 1.1], [0.0, 0.0, 0.0]])
        assert np.allclose(a.project(X), b.project(X), atol=1e-9)


def test_default_rig_stands_inside_default_room():
    room = Room()
    for seed in range(5):
        for c in make_rig(seed=seed):
            assert room.contains(c.center)


@pytest.mark.parametrize("kwargs", [
    {"num_cameras": 0}, {"width": 8}, {"height": 10000}, {"fov_deg_range": (70, 50)},
    {"height_range": (-1, 2)}, {"radius": 0}, {"target": (0, 0)}, {"no_such_field": 1},
])
def test_bad_config_raises_clear_error(kwargs):
    with pytest.raises(ConfigError, match="rig"):
        make_rig(**kwargs)
