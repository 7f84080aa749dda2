"""Poses between the stream's frames: blend's ends are the two records, its middle rotation is
the half-way slerp (the shorter way, also across the quaternion sign), the timeline blends
while the playback time is between two frames and holds past the newest; the VMC bridge with
send_hz sends the poses in between."""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial.transform import Rotation

from _stream_people import smplx_message, stream_people
from appliance.client.interpolation import PoseTimeline, blend
from appliance.fitting.layout import make_layout

LAYOUT = make_layout(52)


def _pair():
    a = stream_people(LAYOUT, frames=1, track_id=3)[0]
    b = dict(a, transl=(a["transl"] + np.array([0.3, 0.0, 0.0])).astype(np.float32),
             global_orient=np.array([0.0, 0.0, 1.0], np.float32))
    a = dict(a, global_orient=np.array([0.0, 0.0, 0.2], np.float32))
    return a, b


def test_blend_ends_are_the_records_and_the_middle_is_the_half_way_slerp():
    a, b = _pair()
    for w, want in ((0.0, a), (1.0, b)):
        got = blend(a, b, w)
        for name in ("transl", "global_orient", "body_pose", "left_hand_pose", "expression"):
            assert np.allclose(got[name], want[name], atol=1e-5), (w, name)
    mid = blend(a, b, 0.5)
    assert np.allclose(mid["transl"], (np.asarray(a["transl"], float) + np.asarray(b["transl"], float)) / 2, atol=1e-6)
    assert np.allclose(mid["global_orient"], [0.0, 0.0, 0.6], atol=1e-5)          # half way about z
    assert mid["transl"].dtype == np.float32 and mid["left_hand_pose"].dtype == a["left_hand_pose"].dtype
    # across a half turn: pi - 0.1 about z to pi - 0.1 about -z are 0.2 rad apart the short way
    near = dict(a, global_orient=np.array([0.0, 0.0, np.pi - 0.1], np.float32))
    far = dict(a, global_orient=np.array([0.0, 0.0, -(np.pi - 0.1)], np.float32))
    half = Rotation.from_rotvec(blend(near, far, 0.5)["global_orient"].astype(float))
    assert (half * Rotation.from_rotvec([0.0, 0.0, np.pi]).inv()).magnitude() < 1e-4


def test_the_timeline_blends_between_two_frames_and_holds_past_the_newest():
    a, b = _pair()
    tl = PoseTimeline(delay_s=0.1)
    assert tl.people() == ([], None)
    tl.add(dict(smplx_message([a], 0), timestamp_ns=1_000_000_000, epoch=1), arrival_s=10.0)
    tl.add(dict(smplx_message([b], 1), timestamp_ns=1_100_000_000, epoch=1), arrival_s=10.1)
    at = {now: tl.people(now)[0][0]["transl"][0] for now in (10.1, 10.15, 10.2, 10.5)}
    x0, x1 = float(a["transl"][0]), float(b["transl"][0])
    assert abs(at[10.1] - x0) < 1e-5                                  # playback at the older frame
    assert abs(at[10.15] - (x0 + x1) / 2) < 1e-5                      # half way
    assert abs(at[10.2] - x1) < 1e-5 and abs(at[10.5] - x1) < 1e-5    # the newest, then held
    tl.add(dict(smplx_message([a], 0), timestamp_ns=1_050_000_000, epoch=1), arrival_s=10.6)   # late: ignored
    assert tl.frames[-1][0] == 1_100_000_000
    tl.add(dict(smplx_message([a], 0), timestamp_ns=5_000, epoch=2), arrival_s=10.7)   # a new epoch starts over
    assert len(tl.frames) == 1 and tl.frames[0][0] == 5_000


def test_the_bridge_with_send_hz_sends_the_poses_between_frames():
    from appliance.client.vmc import UNITY_BONES, PersonToVmc
    from appliance.fitting.posing import Poser
    from services.vmc_bridge import VmcBridge

    class Sent:
        def __init__(self):
            self.poses = []

        def send(self, pose, blend, t_s):
            self.poses.append(pose)

    a, b = _pair()
    svc = VmcBridge({"bus": {"rig": "t"}, "services": {"vmc_bridge": {"send_hz": 100.0, "send_delay_s": 0.2}}},
                    "vmc_bridge")
    svc.sender, svc.converter = Sent(), PersonToVmc(Poser())
    svc.converter.pose(a)                     # the first pose loads the compiled kernels (~0.3 s)
    now = time.time_ns()
    svc._on_smplx(dict(smplx_message([a], 0), timestamp_ns=now - 200_000_000), "smplx")
    svc._on_smplx(dict(smplx_message([b], 1), timestamp_ns=now), "smplx")
    assert svc.sender.poses == []                                       # sent by tick(), not on arrival
    end = time.monotonic() + 0.35
    while time.monotonic() < end:
        svc.tick()
        time.sleep(0.002)
    hips = np.array([p.bone_pos[UNITY_BONES.index("Hips")] for p in svc.sender.poses])
    assert 20 <= len(hips) <= 40                                        # ~100 a second
    step = np.linalg.norm(np.diff(hips, axis=0), axis=1)
    total = np.linalg.norm(hips[-1] - hips[0])
    assert 0.25 < total < 0.35 and step.max() < total / 5               # in small steps, not one jump
