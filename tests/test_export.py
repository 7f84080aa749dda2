"""appliance export: a recording written by the stream recorder's format becomes per-person
BVH and AMASS-style .npz files that parse back to the recording's joints within 1 mm."""

from __future__ import annotations

import numpy as np
import pytest

from _bvh_reader import read_bvh, world_positions
from _stream_people import smplx_message, stream_people
from appliance.bus.codec import encode
from appliance.bus.recording import write_record
from appliance.skeletons.smplx_layout import JOINT_NAMES, PARENTS


@pytest.fixture(scope="module")
def poser():
    from appliance.fitting.posing import Poser

    return Poser()


@pytest.fixture(scope="module")
def recording(tmp_path_factory, poser):
    """4 frames at 30 fps: person 3 throughout, person 8 in frames 1 and 3 (absent in 2)."""
    a = stream_people(poser.layout, frames=4, track_id=3)
    b = stream_people(poser.layout, frames=4, seed=9, track_id=8, offset=(1.5, 0.5))
    path = tmp_path_factory.mktemp("rec") / "rec.msgpack"
    with path.open("wb") as fh:
        for t in range(4):
            people = [a[t]] + ([b[t]] if t in (1, 3) else [])
            body = smplx_message(people, frame=100 + t, rig="studio")
            body["timestamp_ns"] = 1_000_000_000 + t * 33_333_333
            write_record(fh, "mocap/studio/smplx", "smplx", body["timestamp_ns"], encode("smplx", body))
        fh.write(b"\x85\xa3key")  # a partial last record, as a crash leaves it
    expected = {3: [poser.joints(p) for p in a], 8: [poser.joints(b[1]), poser.joints(b[1]), poser.joints(b[3])]}
    return path, expected


@pytest.mark.parametrize("rigid, tol", [(False, 0.001), (True, 0.012)])
def test_bvh_parses_back_to_the_recorded_joints(recording, tmp_path, rigid, tol):
    from appliance.cli import main

    path, expected = recording
    args = ["export", str(path), "--format", "bvh", "--out", str(tmp_path)] + (["--rigid"] if rigid else [])
    assert main(args) == 0
    for tid, joints in expected.items():
        names, parents, offsets, channels, data, dt = read_bvh((tmp_path / f"person_{tid}.bvh").read_text())
        assert sorted(names) == sorted(JOINT_NAMES)  # depth-first order in the file
        assert all(p < 0 and PARENTS[JOINT_NAMES.index(n)] < 0 or
                   names[p] == JOINT_NAMES[PARENTS[JOINT_NAMES.index(n)]] for n, p in zip(names, parents))
        assert dt == pytest.approx(1 / 30, rel=1e-3) and len(data) == len(joints)
        pos = world_positions(names, parents, offsets, channels, data)
        world = np.stack([pos[..., 0], -pos[..., 2], pos[..., 1]], axis=-1) / 100.0  # cm, Y up -> m, z up
        world = world[:, [names.index(n) for n in JOINT_NAMES]]
        offsets = offsets[[names.index(n) for n in JOINT_NAMES]]
        err = np.linalg.norm(world - np.stack(joints), axis=-1)
        if rigid:  # anny's jaw point moves with the jawOpen blendshape, which no rigid chain has
            err[:, JOINT_NAMES.index("jaw")] = 0.0
        assert err.max() < tol, f"person {tid}: {err.max() * 1000:.2f} mm"
        # offsets are the fitted shape's: the thigh bone length in the file matches the rest body
        knee, hip = JOINT_NAMES.index("left_knee"), JOINT_NAMES.index("left_hip")
        bone = np.linalg.norm(joints[0][knee] - joints[0][hip]) * 100
        assert np.linalg.norm(offsets[knee]) == pytest.approx(bone, rel=0.02)


def test_amass_npz_poses_back_to_the_recorded_joints(recording, tmp_path, poser):
    from appliance.cli import main

    path, expected = recording
    assert main(["export", str(path), "--format", "amass", "--out", str(tmp_path)]) == 0
    d = np.load(tmp_path / "person_8.npz")
    assert d["poses"].shape == (3, 165) and d["trans"].shape == (3, 3) and d["betas"].shape == (6,)
    assert str(d["gender"]) == "neutral" and float(d["mocap_frame_rate"]) == pytest.approx(30.0, rel=1e-3)
    assert d["present"].tolist() == [True, False, True]
    for t in range(3):
        rest = dict(zip(("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose",
                         "right_hand_pose"), np.split(d["poses"][t], [3, 66, 69, 72, 75, 120])))
        person = {**{k: v.reshape(-1, 3) if v.size > 3 else v for k, v in rest.items()},
                  "transl": d["trans"][t], "shape": d["betas"], "expression": d["expression"][t]}
        err = np.linalg.norm(poser.joints(person) - expected[8][t], axis=-1).max()
        assert err < 0.001, f"frame {t}: {err * 1000:.2f} mm"
        assert np.abs(d["joints"][t] - expected[8][t]).max() < 1e-6


def test_export_of_a_file_without_smplx_messages_says_so(tmp_path):
    from appliance.cli import main

    empty = tmp_path / "empty.msgpack"
    empty.write_bytes(b"")
    assert main(["export", str(empty), "--format", "bvh", "--out", str(tmp_path / "o")]) == 2
