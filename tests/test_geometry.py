"""Cameras: projection / rays / triangulation round trips, with lens distortion."""

from __future__ import annotations

import numpy as np
import pytest

from _synthetic_scene import look_at_camera, make_rig
from appliance.association.triangulation import _solve_rays
from appliance.errors import DataFormatError
from appliance.geometry import CameraGroup


def _points(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-1.5, -1.5, 0.0], [1.5, 1.5, 2.0], (n, 3))


@pytest.mark.parametrize("dist", [None, np.array([-0.2, 0.05, 0.001, -0.002, 0.01])])
def test_rays_pass_through_projected_points(dist):
    cam = look_at_camera("c", [4.0, 1.0, 2.5], [0, 0, 1], 900.0, 1280, 720, dist)
    X = _points()
    uv = cam.project(X)
    rays = cam.rays(uv)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    w = X - cam.center
    # distance of each point to its own ray
    d = np.linalg.norm(np.cross(w, rays), axis=1)
    assert d.max() < 1e-6
    assert np.all(np.einsum("ij,ij->i", w, rays) > 0)  # in front of the camera


def test_distortion_round_trip_and_effect():
    dist = np.array([-0.25, 0.08, 0.002, -0.001, 0.0])
    cam = look_at_camera("c", [4.0, 0.0, 2.0], [0, 0, 1], 800.0, 1032, 776, dist)
    flat = look_at_camera("c", [4.0, 0.0, 2.0], [0, 0, 1], 800.0, 1032, 776)
    X = _points(seed=3)
    uv = cam.project(X)
    assert np.abs(uv - flat.project(X)).max() > 5.0  # distortion moves pixels
    assert np.allclose(cam.undistort_pixels(uv), flat.project(X), atol=1e-4)
    xy = cam.pixels_to_normalized(uv)
    Xc = cam.world_to_camera(X)
    assert np.allclose(xy, Xc[:, :2] / Xc[:, 2:3], atol=1e-7)


def test_group_triangulation_round_trip_with_distortion():
    cams = make_rig(4)
    assert cams[1].has_distortion
    X = _points(seed=5)
    pts = np.stack([c.project(X) for c in cams])
    assert np.allclose(cams.triangulate(pts), X, atol=1e-6)
    # one view missing everywhere, one point seen by a single view -> NaN
    pts[0, :, :] = np.nan
    pts[1:3, 0, :] = np.nan
    out = cams.triangulate(pts)
    assert np.isnan(out[0]).all() and np.allclose(out[1:], X[1:], atol=1e-6)


def test_ray_least_squares_triangulation_matches():
    cams = make_rig(3)
    X = _points(5, seed=9)
    for x in X:
        rays = np.stack([c.rays(c.project(x)) for c in cams])
        centers = np.stack([c.center for c in cams])
        got = _solve_rays(np.arange(3), 3, np.arange(3), rays, centers, np.ones(3))
        assert np.allclose(got, x, atol=1e-6)


def test_calibration_save_load_round_trip(tmp_path):
    cams = make_rig(3)
    cams.save(tmp_path / "calibration.json")
    back = CameraGroup.load(tmp_path / "calibration.json")
    assert back.names == cams.names
    for a, b in zip(cams, back):
        assert np.allclose(a.P, b.P) and np.allclose(a.dist, b.dist) and (a.width, a.height) == (b.width, b.height)


def test_corrupt_calibration_names_the_file(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_text('{"0": {"K": [1, 0, 0, 0, 1, 0, 0, 0, 1], "RT": [1, 0')
    with pytest.raises(DataFormatError, match="calibration.json.*not valid JSON"):
        CameraGroup.load(path)
    path.write_text('{"0": {"K": [1, 0, 0], "RT": [1,0,0,0, 0,1,0,0, 0,0,1,0], "imgSize": [10, 10]}}')
    with pytest.raises(DataFormatError, match="calibration.json.*'K' has 3 numbers"):
        CameraGroup.load(path)
