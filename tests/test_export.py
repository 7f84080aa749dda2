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


T0_NS = 1_798_000_000_000_000_000   # 2026-12-24, about 16:26 UTC


@pytest.fixture(scope="module")
def segmented(tmp_path_factory, poser):
    """A 2-s recording at 30 fps cut into three segments as the stream recorder cuts them
    (``rec.000001``, ``rec.000002``, then ``rec`` the newest): track 3 and track 8 in epoch 11
    (frames 0-29), then the association started its ids again: epoch 12's track 3 (frames
    30-59) is another person."""
    a = stream_people(poser.layout, frames=30, track_id=3)
    b = stream_people(poser.layout, frames=30, seed=9, track_id=8, offset=(1.5, 0.5))
    c = stream_people(poser.layout, frames=30, seed=4, track_id=3, offset=(-1.0, 0.0))
    folder = tmp_path_factory.mktemp("seg")
    files = [folder / "rec.000001.msgpack", folder / "rec.000002.msgpack", folder / "rec.msgpack"]
    handles = [f.open("wb") for f in files]
    for k in range(60):
        people, epoch = ([a[k], b[k]], 11) if k < 30 else ([c[k - 30]], 12)
        body = smplx_message(people, frame=k, rig="studio")
        body["timestamp_ns"] = T0_NS + k * 33_333_333
        body["epoch"] = epoch
        write_record(handles[k // 20], "mocap/studio/smplx", "smplx", body["timestamp_ns"] + 20_000_000,
                     encode("smplx", body))
    for fh in handles:
        fh.close()
    return files


def test_segments_in_any_order_export_one_window_per_person_and_epoch(segmented, tmp_path):
    from appliance.cli import main

    files = [str(f) for f in (segmented[2], segmented[0], segmented[1])]   # as a glob may list them
    out = tmp_path / "take"
    assert main(["export", *files, "--format", "amass", "--out", str(out), "--since", "+0.49", "--until", "+1.5",
                 "--person", "3"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["epoch1_person_3.npz", "epoch2_person_3.npz"]
    first, second = np.load(out / "epoch1_person_3.npz"), np.load(out / "epoch2_person_3.npz")
    assert first["frame"].tolist() == list(range(15, 30))      # 0.5 s in .. the end of epoch 11
    assert second["frame"].tolist() == list(range(30, 46))     # epoch 12 up to 1.5 s in
    assert first["present"].all() and second["present"].all()
    # the two "track 3"s are different people: epoch 12's starts where person c stands
    assert second["trans"][0][0] < first["trans"][-1][0] - 0.5


def test_list_says_who_each_epoch_holds_and_the_files_in_recording_order(segmented, capsys):
    import json

    from appliance.cli import main

    assert main(["export", *map(str, reversed(segmented)), "--list", "--json"]) == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [f["path"] for f in got["files"]] == [str(f) for f in segmented]
    people = {p["name"]: p for p in got["people"]}
    assert sorted(people) == ["epoch1_person_3", "epoch1_person_8", "epoch2_person_3"]
    assert people["epoch1_person_8"]["frames"] == 30 and people["epoch1_person_8"]["epoch"] == 11
    assert people["epoch2_person_3"]["frames"] == 30 and people["epoch2_person_3"]["epoch"] == 12


def test_a_window_outside_the_recording_or_a_bad_time_is_a_clear_error(segmented, tmp_path, capsys):
    from appliance.cli import main

    files = list(map(str, segmented))
    assert main(["export", *files, "--format", "bvh", "--out", str(tmp_path), "--since", "+10"]) == 2
    assert "no smplx messages in the time window" in capsys.readouterr().err
    assert main(["export", *files, "--format", "bvh", "--out", str(tmp_path), "--until", "noon"]) == 2
    assert "--until 'noon'" in capsys.readouterr().err
    assert main(["export", *files, "--format", "bvh", "--out", str(tmp_path), "--person", "5"]) == 2
    assert "none of the track ids [5]" in capsys.readouterr().err


def test_window_times_read_clock_times_iso_and_offsets():
    import datetime as dt

    from appliance.commands._common import window_time_ns
    from appliance.errors import ConfigError

    day = dt.datetime.fromtimestamp(T0_NS / 1e9)
    at = dt.datetime.combine(day.date(), dt.time(14, 2, 30))
    assert window_time_ns("14:02:30", T0_NS, "--since") == int(at.astimezone().timestamp() * 1e9)
    assert window_time_ns(at.isoformat(), T0_NS, "--since") == int(at.astimezone().timestamp() * 1e9)
    assert window_time_ns("2026-12-24T14:02:30+00:00", T0_NS, "--since") == int(
        dt.datetime(2026, 12, 24, 14, 2, 30, tzinfo=dt.timezone.utc).timestamp() * 1e9)
    assert window_time_ns("+1.5", T0_NS, "--since") == T0_NS + 1_500_000_000
    assert window_time_ns(None, T0_NS, "--since") is None
    with pytest.raises(ConfigError, match="--since"):
        window_time_ns("yesterday", T0_NS, "--since")


def test_a_recording_of_an_empty_studio_says_nobody_was_tracked(tmp_path, capsys):
    from appliance.cli import main

    path = tmp_path / "empty_room.msgpack"
    with path.open("wb") as fh:
        for k in range(3):
            body = smplx_message([], frame=k, rig="studio")
            write_record(fh, "mocap/studio/smplx", "smplx", body["timestamp_ns"], encode("smplx", body))
    assert main(["export", str(path), "--format", "bvh", "--out", str(tmp_path / "o")]) == 2
    assert "nobody tracked in this recording" in capsys.readouterr().err


def test_export_smooth_writes_the_smoothed_take(recording, tmp_path, poser):
    """--smooth: each person smoothed with no lag before writing (their joints posed from the
    smoothed parameters); the files differ from the plain export's, within the motion."""
    from appliance.cli import main

    path, expected = recording
    assert main(["export", str(path), "--format", "amass", "--out", str(tmp_path / "plain")]) == 0
    assert main(["export", str(path), "--format", "amass", "--out", str(tmp_path / "smooth"), "--smooth", "5"]) == 0
    plain, smooth = (np.load(tmp_path / k / "person_3.npz") for k in ("plain", "smooth"))
    assert plain["poses"].shape == smooth["poses"].shape
    moved = np.abs(smooth["joints"] - plain["joints"]).max()
    assert 1e-5 < moved < 0.05
    rest = dict(zip(("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose",
                     "right_hand_pose"), np.split(smooth["poses"][1], [3, 66, 69, 72, 75, 120])))
    person = {**{k: v.reshape(-1, 3) if v.size > 3 else v for k, v in rest.items()},
              "transl": smooth["trans"][1], "shape": smooth["betas"], "expression": smooth["expression"][1]}
    assert np.abs(poser.joints(person) - smooth["joints"][1]).max() < 0.001   # joints of the smoothed pose
    assert main(["export", str(path), "--format", "bvh", "--out", str(tmp_path / "x"), "--smooth", "0"]) != 0
