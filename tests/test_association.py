"""4D association on a synthetic multi-view scene with known skeletons."""

from __future__ import annotations

import numpy as np
import pytest

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.association import AssociationConfig, Associator, Person3D
from appliance.errors import ConfigError


def _match(people: list[Person3D], truth: list[np.ndarray]) -> dict[int, tuple[int, float]]:
    """true index -> (reported id, mean joint error in metres) by nearest mean error."""
    out = {}
    for k, pose in enumerate(truth):
        best = None
        for p in people:
            err = np.nanmean(np.linalg.norm(p.joints[:, :3] - pose, axis=1))
            if best is None or err < best[1]:
                best = (p.id, err)
        if best is not None:
            out[k] = best
    return out


def _scene(frame: int) -> list[np.ndarray]:
    """Three people walking slowly; a fourth is present in frames 8..19 only."""
    people = [
        person_pose((-1.2 + 0.01 * frame, 0.2), 0.3, 0.3 * frame),
        person_pose((1.0, 0.6 - 0.01 * frame), 2.0, 0.2 * frame),
        person_pose((0.1, -1.1), -1.2 + 0.02 * frame, 0.25 * frame),
    ]
    if 8 <= frame < 20:
        people.append(person_pose((0.2 + 0.02 * (frame - 8), 1.3), 3.5, 0.0))
    return people


@pytest.mark.parametrize("n_cameras", [3, 5])
def test_people_recovered_with_stable_ids_birth_and_death(n_cameras):
    rng = np.random.default_rng(n_cameras)
    cams = make_rig(n_cameras)
    cfg = AssociationConfig(birth_frames=2, death_frames=3)
    assoc = Associator(cams, cfg)
    ids_of = {}
    seen_ids = set()
    for f in range(30):
        truth = _scene(f)
        frame, owners = render_detections(cams, truth, rng)
        people = assoc.step(frame)
        assert all(isinstance(p, Person3D) and p.joints.shape == (25, 4) for p in people)
        for p in people:
            conf = p.joints[:, 3]
            assert np.all((conf >= 0) & (conf <= 1))
            assert np.all(np.isnan(p.joints[conf == 0, :3]))
        if f < 2:
            continue  # tracks are reported from their second frame on
        matched = _match(people, truth)
        # everybody present for >= 2 frames is reported, accurately, exactly once
        present = [k for k in range(len(truth)) if k < 3 or f >= 9]
        for k in present:
            pid, err = matched[k]
            assert err < 0.02, f"frame {f}: person {k} error {err:.3f} m"
        assert len({matched[k][0] for k in present}) == len(present)
        assert len(people) == len(present), f"frame {f}: {len(people)} reported, {len(present)} present"
        for k in present:
            pid = matched[k][0]
            if k in ids_of:
                assert ids_of[k] == pid, f"frame {f}: id of person {k} changed {ids_of[k]} -> {pid}"
            else:
                assert pid not in seen_ids, "a new person must get a new id"
                ids_of[k] = pid
            seen_ids.add(pid)
        # last_assignment: candidates of a person carry its id
        asg = assoc.last_assignment
        assert len(asg) == n_cameras and all(len(v) == 25 for v in asg)
        for v in range(n_cameras):
            for j in (1, 4, 8, 11):
                for c, true_k in enumerate(owners[v][j]):
                    if true_k in ids_of and true_k in present:
                        assert asg[v][j][c] == ids_of[true_k]
    assert 3 in ids_of  # the visitor was born ...
    assert ids_of[3] not in {p.id for p in people}  # ... and is gone


def test_joints_of_a_person_seen_by_two_cameras_only():
    rng = np.random.default_rng(7)
    cams = make_rig(2)
    assoc = Associator(cams)
    for f in range(4):
        truth = [person_pose((0.0, 0.0), 0.5, 0.0), person_pose((1.0, 0.8), 2.5, 0.0)]
        people = assoc.step(render_detections(cams, truth, rng)[0])
    matched = _match(people, truth)
    assert len(people) == 2 and all(err < 0.02 for _, err in matched.values())


def test_empty_frames_and_reset():
    cams = make_rig(3)
    assoc = Associator(cams)
    rng = np.random.default_rng(1)
    empty = render_detections(cams, [], rng)[0]
    assert assoc.step(empty) == []
    truth = [person_pose((0.0, 0.0), 0.0)]
    for _ in range(3):
        people = assoc.step(render_detections(cams, truth, rng)[0])
    assert [p.id for p in people] == [0]
    assoc.reset()
    for _ in range(3):
        people = assoc.step(render_detections(cams, truth, rng)[0])
    assert [p.id for p in people] == [0]


def test_wrong_number_of_views_is_a_clear_error():
    from appliance.errors import DataFormatError

    cams = make_rig(3)
    frame = render_detections(cams, [person_pose((0, 0), 0)], np.random.default_rng(0))[0]
    with pytest.raises(DataFormatError, match="views"):
        Associator(cams).step(frame[:2])


def test_config_from_dict_and_errors():
    cfg = AssociationConfig.from_dict({"max_epi_dist": 0.2, "death_frames": 7})
    assert cfg.max_epi_dist == 0.2 and cfg.death_frames == 7
    assert AssociationConfig.from_dict({}) == AssociationConfig()
    with pytest.raises(ConfigError, match="unknown key"):
        AssociationConfig.from_dict({"max_epi_distance": 0.2})
    with pytest.raises(ConfigError, match="integer"):
        AssociationConfig.from_dict({"death_frames": 2.5})
    with pytest.raises(ConfigError, match="> 0"):
        AssociationConfig.from_dict({"max_epi_dist": 0})


def test_config_file_lists_every_default():
    import tomllib
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "configs" / "association.toml"
    table = tomllib.loads(path.read_text())["association"]
    assert AssociationConfig.from_dict(table) == AssociationConfig()
    assert set(table) == set(AssociationConfig().to_dict())


def test_noisy_pafs_between_people_do_not_merge_them():
    """Every wrong limb pair gets a PAF score of 0.1 (0.63 after the power 0.2)."""
    rng = np.random.default_rng(3)
    cams = make_rig(4)
    assoc = Associator(cams)
    for f in range(5):
        truth = [person_pose((-1.0, 0.0), 0.2, 0.3 * f), person_pose((1.0, 0.3), 2.0, 0.2 * f),
                 person_pose((0.0, -1.2), -1.0, 0.0), person_pose((0.2, 1.3), 3.0, 0.1 * f)]
        people = assoc.step(render_detections(cams, truth, rng, cross_paf=0.1)[0])
    matched = _match(people, truth)
    assert len(people) == 4
    assert len({pid for pid, _ in matched.values()}) == 4
    assert all(err < 0.02 for _, err in matched.values())


def test_a_bad_first_frame_bone_does_not_lock_in_through_the_clamp():
    """A new track whose first frame has its right hip 2.5 cm from the pelvis instead of 10 cm
    (a birth in a crowded frame): with ``bone_birth_frames`` that bone becomes the median of
    its first frames' triangulated bones, so the true width wins by the third frame; with 0,
    the clamp (every later frame limited to +-5 % of the running bone) keeps the bad width. The
    left hip, 8 % short at birth (within ``bone_birth_tolerance``), keeps its slow update."""
    from appliance.association import AssociationConfig
    from appliance.association.tracking import Tracker
    from appliance.association.triangulation import clamp_bones
    from appliance.skeletons import body25

    J = body25.NUM_JOINTS
    parents = np.asarray(body25.PARENTS, np.int64)
    rng = np.random.default_rng(1)
    true = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.3, (J, 3))
    r_hip, mid_hip = body25.JOINT_INDEX["r_hip"], body25.JOINT_INDEX["mid_hip"]
    true[r_hip] = true[mid_hip] + np.array([0.10, 0.0, 0.0])
    l_hip = body25.JOINT_INDEX["l_hip"]
    true[l_hip] = true[mid_hip] + np.array([-0.10, 0.0, 0.0])
    bad = true.copy()
    bad[r_hip] = true[mid_hip] + np.array([0.025, 0.0, 0.0])
    bad[l_hip] = true[mid_hip] + np.array([-0.092, 0.0, 0.0])
    widths, left = {}, {}
    for n in (15, 0):
        tr = Tracker(AssociationConfig(bone_birth_frames=n))
        multi = np.ones((1, J), bool)
        for t in range(6):
            X = (bad if t == 0 else true)[None].copy()
            ptrk = np.array([0 if t else -1])
            raw = X.copy()
            if t:
                clamp_bones(X, np.ones(1, bool), ptrk, parents, tr.bone, 0.05)
            tr.update(X, np.ones((1, J)), multi, ptrk, np.ones(1, bool), X_raw=raw)
            if t == 2:
                widths[n], left[n] = float(tr.bone[0, r_hip]), float(tr.bone[0, l_hip])
    assert abs(widths[15] - 0.10) < 0.005, widths
    assert widths[0] < 0.03, widths
    assert abs(left[15] - left[0]) < 1e-9 and left[15] < 0.095, left
