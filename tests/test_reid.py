"""Identity across absences: a person who leaves and comes back within reid_frames gets the same
track id (matched by bone lengths and where they left), reported from the frame they are back;
a different person, or one away too long, gets a new id."""

from __future__ import annotations

import numpy as np

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.association import AssociationConfig, Associator
from appliance.association.reid import AbsentTracks, bone_lengths, floor_position
from appliance.skeletons import body25

PARENTS = np.asarray(body25.PARENTS, np.int64)


def sized_pose(xy, heading, scale, phase=0.0):
    """person_pose scaled about its floor point (scale 1.2 = 20 % longer bones)."""
    p = person_pose(xy, heading, phase)
    base = np.array([xy[0], xy[1], 0.0])
    return (p - base) * scale + base


def run(assoc, cams, script, rng):
    """script: per frame, a list of (key, pose) present; returns per frame {key: reported id}."""
    out = []
    for people in script:
        frame, owners = render_detections(cams, [pose for _, pose in people], rng)
        reported = assoc.step(frame)
        ids = {}
        for key, pose in people:
            best = min(reported, key=lambda p: np.nanmean(np.linalg.norm(p.joints[:, :3] - pose, axis=1)),
                       default=None)
            if best is not None and np.nanmean(np.linalg.norm(best.joints[:, :3] - pose, axis=1)) < 0.05:
                ids[key] = best.id
        out.append(ids)
    return out


def test_a_returning_person_gets_the_same_id_from_the_first_frame_back():
    cams = make_rig(4)
    assoc = Associator(cams)
    rng = np.random.default_rng(3)
    a = lambda f: ("a", sized_pose((-0.6 + 0.01 * f, 0.0), 0.3, 1.0, 0.2 * f))   # noqa: E731
    b = lambda f: ("b", sized_pose((0.9, 0.5 - 0.01 * f), 2.0, 1.2, 0.2 * f))   # noqa: E731
    script = [[a(f), b(f)] for f in range(10)] + [[a(f)] for f in range(10, 70)] + \
             [[a(f), ("b", sized_pose((0.2, -0.9), 1.0, 1.2, 0.0))] for f in range(70, 75)]
    ids = run(assoc, cams, script, rng)
    b_id = ids[9]["b"]
    assert ids[70].get("b") == b_id, "b is back (60 frames away, 1.7 m from where b left) in frame 70"
    assert all(ids[f]["b"] == b_id for f in range(70, 75))
    assert all(ids[f]["a"] == ids[9]["a"] for f in range(10, 75))
    assert assoc.tracker.next_id == 2  # nobody got a new id


def test_two_people_back_in_each_others_places_are_told_apart_by_their_bones():
    cams = make_rig(4)
    assoc = Associator(cams)
    rng = np.random.default_rng(5)
    pa, pb = (-0.7, 0.2), (0.7, -0.2)
    script = [[("a", sized_pose(pa, 0.0, 1.0)), ("b", sized_pose(pb, 2.0, 1.2))] for _ in range(12)]
    script += [[] for _ in range(40)]
    script += [[("a", sized_pose(pb, 1.0, 1.0)), ("b", sized_pose(pa, 3.0, 1.2))] for _ in range(4)]
    ids = run(assoc, cams, script, rng)
    assert ids[-4] == ids[11] and ids[-1] == ids[11], f"before {ids[11]}, back {ids[-4]}"


def test_someone_else_or_someone_away_too_long_gets_a_new_id():
    cams = make_rig(4)
    assoc = Associator(cams, AssociationConfig(reid_frames=30))
    rng = np.random.default_rng(7)
    script = [[("a", sized_pose((0.0, 0.0), 0.0, 1.0))] for _ in range(8)]
    script += [[] for _ in range(10)]
    script += [[("c", sized_pose((0.1, 0.0), 0.0, 1.25))] for _ in range(4)]   # a taller stranger
    script += [[] for _ in range(40)]                                          # > reid_frames
    script += [[("a", sized_pose((0.0, 0.0), 0.0, 1.0))] for _ in range(4)]
    ids = run(assoc, cams, script, rng)
    a0, c0, a1 = ids[7]["a"], ids[-45]["c"], ids[-1]["a"]
    assert len({a0, c0, a1}) == 3


def test_absent_track_costs_follow_the_gates():
    cfg = AssociationConfig()
    J = body25.NUM_JOINTS
    pose = person_pose((0.0, 0.0), 0.0)
    bones = bone_lengths(pose, PARENTS)
    X = np.stack([pose, sized_pose((0.5, 0.0), 0.0, 1.3)])
    where = np.stack([floor_position(pose), floor_position(X[1]) + [2.5, 0.0]])
    pool = AbsentTracks(J)
    pool.add([4, 9], np.stack([bones, 1.3 * bones]), where, [6, 6], [20, 20])
    cost = pool.costs(X, PARENTS, cfg)
    # newcomer 0 = track 4's bones at its place: cost 0; track 9 is 30 % off: gated out
    assert cost[0, 0] < 1e-9 and cost[0, 1] >= 1e6
    # newcomer 1: track 9's bones, 2.5 m from where it left (gate 1 + 0.06 * 6 = 1.36 m): out
    assert cost[1, 1] >= 1e6 and cost[1, 0] >= 1e6
    pool.gap[:] = 40                     # after 40 frames the gate is 3.4 m: track 9 matches
    cost = pool.costs(X, PARENTS, cfg)
    assert abs(cost[1, 1] - 2.5 / 3.4) < 1e-6
    assert list(pool.match(X, PARENTS, cfg)) == [0, 1]
    # the fitted model's bones take precedence over the running mean
    pool.set_fitted_bones(4, 1.3 * bones)
    assert pool.costs(X[:1], PARENTS, cfg)[0, 0] >= 1e6
    pool.tick(40)                        # gap 41 > 40: both forgotten
    assert len(pool) == 0
