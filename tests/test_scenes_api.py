"""Scenes: API shapes, determinism, heights, floor, contact, no interpenetration, sides."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from appliance.errors import ConfigError
from appliance.sim.scenes import SCENES, build_scene, scene_gt_shelf15
from appliance.skeletons import body25 as B25
from appliance.skeletons import shelf
from appliance.skeletons.smplx_layout import JOINT_INDEX as SJ
from tests._sim_geometry import min_distance, penetration_depth


@pytest.fixture(scope="module")
def studio():
    return build_scene("studio", 40, 0)


@pytest.fixture(scope="module")
def duo():
    return build_scene("duo_close", 140, 0)


@pytest.fixture(scope="module")
def crowd():
    return build_scene("crowd", 24, 0)


def _arrays(seq):
    out = {k: getattr(seq, k) for k in ("faces", "vertex_colors", "vertex_part", "person_ids", "present",
                                      "joints_smplx", "joints_body25", "hands", "face68", "head_top",
                                      "hand_pose", "contact")}
    out.update({f"params.{k}": v for k, v in seq.params.items()})
    return out


def test_scene_table():
    assert {"solo", "duo_close", "crowd", "studio"} <= set(SCENES)
    assert SCENES["studio"]["num_people"] == 2 and SCENES["studio"]["num_cameras"] == 6
    assert SCENES["crowd"]["num_people"] >= 5
    for v in SCENES.values():
        assert v["description"]


def test_api_shapes_and_types(studio):
    s = studio
    T, P = 40, 2
    assert (s.num_frames, s.num_people, s.fps) == (T, P, 30.0)
    V = s.vertex_part.shape[0]
    assert s.faces.dtype == np.int32 and s.faces.shape[1] == 3 and s.faces.max() < V
    assert s.vertex_colors.shape == (P, V, 3) and s.vertex_colors.dtype == np.uint8
    assert s.vertex_part.dtype == np.int8 and set(np.unique(s.vertex_part)) == {0, 1, 2, 3, 4, 5}
    assert s.present.shape == (T, P) and s.present.all()
    v = s.vertices(3)
    assert v.shape == (P, V, 3) and v.dtype == np.float32
    assert np.array_equal(s.vertices_range(3, 5)[0], v)
    assert s.joints_smplx.shape == (T, P, 55, 3) and s.joints_smplx.dtype == np.float32
    assert s.joints_body25.shape == (T, P, 25, 3)
    assert s.hands.shape == (T, P, 2, 21, 3)
    assert s.face68.shape == (T, P, 68, 3)
    assert s.hand_pose.shape == (T, P, 2, 45)
    for key in ("phenotype", "bone_rotvec", "root_translation", "root_yaw", "finger_curl", "expression"):
        assert s.params[key].shape[:2] == (T, P), key
    assert s.params["bone_rotvec"].shape[2:] == (len(s.bone_labels), 3)
    assert s.params["expression"].shape[2] == len(s.expression_labels) == 52
    # distinct clothes per person
    up = s.vertex_part == 1
    assert not np.array_equal(s.vertex_colors[0, up][0], s.vertex_colors[1, up][0])
    with pytest.raises(IndexError):
        s.vertices(T)


def test_same_seed_same_bytes_other_seed_differs(studio):
    again = build_scene("studio", 40, 0)
    a, b = _arrays(studio), _arrays(again)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k
    assert studio.vertices(17).tobytes() == again.vertices(17).tobytes()
    other = build_scene("studio", 40, 1)
    assert not np.array_equal(other.joints_smplx, studio.joints_smplx)
    assert not np.array_equal(other.params["phenotype"], studio.params["phenotype"])


@pytest.mark.parametrize("which", ["studio", "crowd"])
def test_heights_floor_and_capture_area(which, request):
    s = request.getfixturevalue(which)
    h = s.params["height_m"][0]
    assert (h >= 1.5).all() and (h <= 1.95).all()
    # the posed crown stays near the standing height (rest sole-to-crown)
    assert (s.head_top[..., 2] <= h[None] + 0.045).all()  # walking bobs ~4 cm and (s.head_top[..., 2] > 0.85 * h[None]).all()
    for t in (0, s.num_frames - 1):
        v = s.vertices(t)
        lowest = v[..., 2].min(axis=1)
        assert np.abs(lowest).max() < 0.01, "every body stands on the floor z=0"
    root = s.params["root_translation"]
    assert np.abs(root[..., :2]).max() <= 2.0


def test_heights_span_the_range():
    s = build_scene("crowd", 2, 5, num_people=8)
    h = s.params["height_m"][0]
    assert h.min() < 1.62 and h.max() > 1.82 and h.min() >= 1.5 and h.max() <= 1.95
    assert len(np.unique(s.params["phenotype"][0, :, 0].round(2))) > 2, "varied gender/build"


def test_crowd_has_five_or_more_and_no_interpenetration(crowd):
    assert crowd.num_people >= 5
    for t in (0, 12, 23):
        v = crowd.vertices(t)
        for a, b in itertools.combinations(range(crowd.num_people), 2):
            assert min_distance(v[a], v[b]) > 0.05


def test_duo_close_within_half_metre_with_hand_contact(duo):
    from appliance.bodymodels.anny_model import dominant_bone, load_anny_model

    model = load_anny_model()
    dom = dominant_bone(model)
    hand = np.array([model.bone_labels[b].startswith(("wrist", "finger", "metacarpal")) for b in dom])
    assert duo.contact.sum() >= 10
    for t in range(0, duo.num_frames, 7):
        v = duo.vertices(t)
        assert min_distance(v[0], v[1]) <= 0.5
        # small tolerance: the local signed-distance estimate is noisy on curved fingers
        assert penetration_depth(v[0], v[1], duo.faces) < 0.005
        assert penetration_depth(v[1], v[0], duo.faces) < 0.005
    for t in np.nonzero(duo.contact)[0][::6]:
        v = duo.vertices(int(t))
        assert min_distance(v[0][hand], v[1][hand]) < 0.02, "hands touch"


def test_body25_left_is_own_left_and_face_in_front(studio, duo):
    for s in (studio, duo):
        yaw = s.params["root_yaw"].astype(np.float64)
        left = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], -1)
        fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], -1)
        b = s.joints_body25.astype(np.float64)
        for n in ("shoulder", "hip", "ear", "eye"):
            d = b[..., B25.JOINT_INDEX[f"l_{n}"], :] - b[..., B25.JOINT_INDEX[f"r_{n}"], :]
            assert ((d * left).sum(-1) > 0).all(), n
        ears = 0.5 * (b[..., B25.JOINT_INDEX["l_ear"], :] + b[..., B25.JOINT_INDEX["r_ear"], :])
        assert (((b[..., B25.JOINT_INDEX["nose"], :] - ears) * fwd).sum(-1) > 0.03).all()
        face_c = s.face68.astype(np.float64).mean(axis=2)
        head = s.joints_smplx[..., SJ["head"], :]
        assert (((face_c - head) * fwd).sum(-1) > 0.03).all()


def test_landmarks_lie_on_the_mesh_in_the_right_region(studio):
    s = studio
    for t in (0, 25):
        v = s.vertices(t)
        for p in range(s.num_people):
            tree = cKDTree(v[p])
            assert tree.query(s.face68[t, p])[0].max() < 1e-4, "face landmarks are mesh vertices"
            tips = s.hands[t, p][:, [4, 8, 12, 16, 20]].reshape(-1, 3)
            assert tree.query(tips)[0].max() < 1e-4, "finger tips are mesh vertices"
            # hand joints inside their own hand: near the mesh, near the right wrist
            assert tree.query(s.hands[t, p].reshape(-1, 3))[0].max() < 0.03
            for k, w in ((0, "left_wrist"), (1, "right_wrist")):
                d_own = np.linalg.norm(s.hands[t, p, k] - s.joints_smplx[t, p, SJ[w]], axis=-1)
                other = "right_wrist" if k == 0 else "left_wrist"
                d_other = np.linalg.norm(s.hands[t, p, k] - s.joints_smplx[t, p, SJ[other]], axis=-1)
                assert d_own.max() < 0.22 and (d_other > d_own).all()
            assert np.allclose(s.hands[t, p, 0, 0], s.joints_smplx[t, p, SJ["left_wrist"]], atol=1e-6)
            # the crown: above the face, on the skull, 10-25 cm from the head joint
            assert s.head_top[t, p, 2] > s.face68[t, p, :, 2].max()
            d = np.linalg.norm(s.head_top[t, p] - s.joints_smplx[t, p, SJ["head"]])
            assert 0.10 < d < 0.25


def test_shelf15_ground_truth(studio):
    gt = scene_gt_shelf15(studio, 10)
    assert set(gt) == set(studio.person_ids.tolist())
    for pid, j in gt.items():
        assert j.shape == (15, 3)
        assert j[13, 2] > j[12, 2] + 0.1, "head top above head bottom"
        assert j[12, 2] > j[8, 2] and j[12, 2] > j[9, 2], "neck top above the shoulders"
        assert np.allclose(j[14], 0.5 * (j[2] + j[3]))
        assert len(shelf.JOINT_NAMES) == 15


def test_bad_input_is_rejected():
    with pytest.raises(ConfigError, match="unknown scene"):
        build_scene("nope", 10, 0)
    with pytest.raises(ConfigError, match="crowd"):
        build_scene("crowd", 10, 0, num_people=3)
    with pytest.raises(ConfigError, match="num_frames"):
        build_scene("studio", 0, 0)


def test_bytes_do_not_depend_on_torch_threads():
    import torch

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a = build_scene("solo", 8, 4)
        torch.set_num_threads(2)
        b = build_scene("solo", 8, 4)
    finally:
        torch.set_num_threads(before)
    assert a.joints_smplx.tobytes() == b.joints_smplx.tobytes()
    assert a.vertices(5).tobytes() == b.vertices(5).tobytes()


def test_studio_people_meet_for_a_handshake():
    from appliance.bodymodels.anny_model import dominant_bone, load_anny_model

    s = build_scene("studio", 240, 0)
    assert s.contact.sum() >= 10, "the default scene has a handshake"
    model = load_anny_model()
    dom = dominant_bone(model)
    hand = np.array([model.bone_labels[b].startswith(("wrist", "finger", "metacarpal")) for b in dom])
    root = s.params["root_translation"][..., :2]
    apart = np.linalg.norm(root[:, 0] - root[:, 1], axis=-1)
    first = int(np.nonzero(s.contact)[0][0])
    assert apart[:60].min() >= 1.0 - 1e-6, "walking apart they keep >= 1 m"
    assert apart[first] < 0.8
    for t in np.nonzero(s.contact)[0][::8]:
        v = s.vertices(int(t))
        assert min_distance(v[0][hand], v[1][hand]) < 0.02
        assert penetration_depth(v[0], v[1], s.faces) < 0.005
        assert penetration_depth(v[1], v[0], s.faces) < 0.005
