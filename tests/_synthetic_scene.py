"""A synthetic multi-view scene for association tests: known BODY25 skeletons projected
into synthetic cameras (one with lens distortion), with ideal PAF scores."""

from __future__ import annotations

import numpy as np

from appliance.datasets.detections import ViewDetections
from appliance.geometry import Camera, CameraGroup
from appliance.skeletons import body25

#: A standing person, BODY25, metres, facing +y, z up, root on the floor at the origin.
TEMPLATE = np.array([
    [0.00, 0.08, 1.62], [0.00, 0.00, 1.48], [0.18, 0.00, 1.45], [0.22, 0.02, 1.18], [0.24, 0.06, 0.95],
    [-0.18, 0.00, 1.45], [-0.22, 0.02, 1.18], [-0.24, 0.06, 0.95], [0.00, 0.00, 0.95], [0.10, 0.00, 0.93],
    [0.11, 0.02, 0.50], [0.12, 0.00, 0.08], [-0.10, 0.00, 0.93], [-0.11, 0.02, 0.50], [-0.12, 0.00, 0.08],
    [0.035, 0.07, 1.66], [-0.035, 0.07, 1.66], [0.08, 0.00, 1.63], [-0.08, 0.00, 1.63],
    [-0.13, 0.15, 0.02], [-0.17, 0.13, 0.02], [-0.12, -0.05, 0.03],
    [0.13, 0.15, 0.02], [0.17, 0.13, 0.02], [0.12, -0.05, 0.03],
])


def look_at_camera(name: str, center, target, f: float, width: int, height: int, dist=None) -> Camera:
    """A camera at ``center`` (metres) looking at ``target``, z-up world."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    return Camera(name=name, K=K, R=R, t=-R @ center, width=width, height=height,
                  dist=np.zeros(5) if dist is None else dist)


def make_rig(n_cameras: int = 4, radius: float = 4.5) -> CameraGroup:
    """Cameras on a circle around the origin, various image sizes, camera 1 distorted."""
    sizes = [(1280, 720), (1032, 776), (1920, 1080), (800, 600), (1280, 960), (640, 480)]
    cams = []
    for i in range(n_cameras):
        ang = 2 * np.pi * i / n_cameras + 0.3
        w, h = sizes[i % len(sizes)]
        dist = np.array([-0.15, 0.03, 0.001, -0.001, 0.0]) if i == 1 else None
        cams.append(look_at_camera(str(i), [radius * np.cos(ang), radius * np.sin(ang), 2.4], [0, 0, 1.0],
                                   0.8 * w, w, h, dist))
    return CameraGroup(cams)


def person_pose(position, heading: float, phase: float = 0.0) -> np.ndarray:
    """(25, 3) skeleton at ``position`` (x, y) rotated by ``heading`` radians; arms swing with phase."""
    p = TEMPLATE.copy()
    swing = 0.1 * np.sin(phase)
    p[[3, 4], 1] += swing
    p[[6, 7], 1] -= swing
    c, s = np.cos(heading), np.sin(heading)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return p @ Rz.T + np.array([position[0], position[1], 0.0])


def render_detections(cams: CameraGroup, people: list[np.ndarray], rng: np.random.Generator,
                      noise_px: float = 0.5, cross_paf: float = 0.0) -> list[ViewDetections]:
    """Project people into every camera; candidates are shuffled, PAF = 0.9 within a person.

    Returns the detections and, per view and joint, the true person index of each candidate.
    """
    frame, truth = [], []
    for cam in cams:
        joints, owners = [], []
        for j in range(body25.NUM_JOINTS):
            rows, own = [], []
            for k, pose in enumerate(people):
                uv = cam.project(pose[j])
                if not (0 <= uv[0] < cam.width and 0 <= uv[1] < cam.height):
                    continue
                rows.append([*(uv + rng.normal(0, noise_px, 2)), rng.uniform(0.6, 0.95)])
                own.append(k)
            order = rng.permutation(len(rows))
            joints.append(np.asarray(rows, float).reshape(-1, 3)[order])
            owners.append(np.asarray(own, int)[order])
        pafs = []
        for a, b in body25.PAF_PAIRS:
            m = np.where(owners[a][:, None] == owners[b][None, :], 0.9, cross_paf)
            pafs.append(m.astype(float))
        frame.append(ViewDetections(joints, pafs))
        truth.append(owners)
    return frame, truth
