"""Inference: engine start-up checks, batching, the OpenPose-style decoder on a generated model,
and the installed MediaPipe models on real pixels (skimage's astronaut photo, an empty frame).

Tests that need the installed models (``appliance models install``, run by ``make install``)
skip with a reason when they are absent.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from appliance.inference.batching import RoleBatch  # noqa: E402
from appliance.inference.crops import Crop  # noqa: E402
from appliance.inference.engine import EngineConfig, Model, ModelError, ProviderError, available_providers  # noqa: E402
from appliance.inference.models import load_manifest, models_dir, sha256_file  # noqa: E402
from appliance.skeletons import body25  # noqa: E402


def _save(model, path) -> str:
    model.ir_version = 8
    onnx.save(model, str(path))
    return str(path)


def pooled_model(path, size: int = 16):
    """A tiny (B, 3, size, size) -> (B, 3) model: the channel means (a crop's own answer)."""
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, size, size])
    y = helper.make_tensor_value_info("mean", TensorProto.FLOAT, ["batch", 3])
    node = helper.make_node("ReduceMean", ["image"], ["mean"], axes=[2, 3], keepdims=0)
    g = helper.make_graph([node], "pooled", [x], [y])
    return _save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), path)


def constant_maps_model(path, maps: np.ndarray, size: int):
    """(1, 3, size, size) -> the fixed (1, C, h, w) ``maps`` (a model whose heatmaps/PAFs are known)."""
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, size, size])
    y = helper.make_tensor_value_info("net_output", TensorProto.FLOAT, list(maps.shape))
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], axes=[1, 2, 3], keepdims=1),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["maps", "z"], ["net_output"])]
    inits = [numpy_helper.from_array(maps.astype(np.float32), "maps"),
             numpy_helper.from_array(np.zeros((1, 1, 1, 1), np.float32), "zero")]
    g = helper.make_graph(nodes, "maps", [x], [y], inits)
    return _save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), path)


# -- engine start-up checks -------------------------------------------------------------------
def test_missing_model_file_names_the_file(tmp_path):
    path = tmp_path / "nope.onnx"
    with pytest.raises(ModelError, match="nope.onnx: model file not found"):
        Model("body", path)


def test_wrong_checksum_names_the_file(tmp_path):
    path = pooled_model(tmp_path / "pooled.onnx")
    Model("x", path, sha256_file(path))        # the right checksum passes
    with pytest.raises(ModelError, match=r"pooled\.onnx: SHA-256 .* differs"):
        Model("x", path, "0" * 64)


def test_wrong_input_shape_names_the_file(tmp_path):
    path = pooled_model(tmp_path / "small.onnx", size=16)
    with pytest.raises(ModelError, match=r"small\.onnx: input image is \(3, 16, 16\).*expects \(3, 256, 256\)"):
        Model("body", path, None, (3, 256, 256))


def test_corrupt_model_file_is_named(tmp_path):
    path = tmp_path / "bad.onnx"
    path.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="bad.onnx: not a readable ONNX model"):
        Model("x", path)


def test_demanded_missing_provider_refuses_to_start(tmp_path):
    if "tensorrt" in available_providers():
        pytest.skip("this onnxruntime has TensorRT")
    path = pooled_model(tmp_path / "p.onnx")
    with pytest.raises(ProviderError, match="tensorrt.*demanded"):
        Model("x", path, cfg=EngineConfig(providers=["tensorrt", "cpu"]))
    m = Model("x", path, cfg=EngineConfig(providers="auto"))
    assert m.provider in available_providers()
    assert m.session.get_providers()[0] == "CPUExecutionProvider" or m.provider != "cpu"


# -- batching -----------------------------------------------------------------------------------
def test_batching_returns_each_request_its_own_result(tmp_path):
    model = Model("pooled", pooled_model(tmp_path / "pooled.onnx"))
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (40, 50, 3), dtype=np.uint8) for _ in range(3)]
    crops = [Crop(np.array([10.0 + 5 * k, 12.0 + 3 * k]), 8.0 + 2 * k) for k in range(7)]

    def decode(outputs, cs, metas):
        return [(m, outputs["mean"][k].copy()) for k, m in enumerate(metas)]

    batch = RoleBatch(model, decode, (0.0, 1.0), max_batch=3)
    reqs = [(images[k % 3], crops[k], f"req{k}") for k in range(7)]
    for img, c, meta in reqs:
        batch.submit(img, c, meta)
    got = batch.run()
    assert [m for m, _ in got] == [f"req{k}" for k in range(7)]
    for (img, c, meta), (_, value) in zip(reqs, got):
        alone = RoleBatch(model, decode, (0.0, 1.0))
        alone.submit(img, c, meta)
        np.testing.assert_allclose(value, alone.run()[0][1], atol=1e-6)
    assert len({tuple(np.round(v, 5)) for _, v in got}) == 7      # distinct crops, distinct answers
    assert set(model.times.ms) == {3, 1}                           # batches of 3, 3, 1 then the singles
    assert len(batch) == 0 and batch.run() == []


# -- OpenPose-style decoder -----------------------------------------------------------------------
def _synthetic_maps(people: list[np.ndarray], size: int, stride: int) -> np.ndarray:
    """Heatmaps (Gaussians at the joints) + PAFs (unit vectors in a band along each limb) of
    ``people`` (25, 2) input px, at 1/stride resolution, appliance layout with background."""
    h = size // stride
    ys, xs = np.mgrid[0:h, 0:h].astype(float)
    maps = np.zeros((78, h, h), np.float32)
    for p in people:
        q = p / stride
        for j in range(25):
            maps[j] = np.maximum(maps[j], np.exp(-((xs - q[j, 0]) ** 2 + (ys - q[j, 1]) ** 2) / (2 * 1.0 ** 2)))
        for k, (a, b) in enumerate(body25.PAF_PAIRS):
            d = q[b] - q[a]
            n = np.linalg.norm(d)
            u = d / n
            rel = np.stack([xs - q[a, 0], ys - q[a, 1]], axis=-1)
            along = rel @ u
            across = np.abs(rel @ np.array([-u[1], u[0]]))
            band = (along >= -0.5) & (along <= n + 0.5) & (across <= 1.0)
            maps[26 + 2 * k][band] = u[0]
            maps[27 + 2 * k][band] = u[1]
    maps[25] = 1.0 - maps[:25].max(axis=0)
    return maps[None]


def test_openpose_decoder_recovers_known_candidates_and_pafs(tmp_path):
    from appliance.inference.openpose import OpenPoseDecoder

    size, stride = 368, 4
    rng = np.random.default_rng(1)
    base = np.array([[0, -60], [0, -45], [-15, -45], [-22, -25], [-25, -5], [15, -45], [22, -25], [25, -5],
                     [0, 0], [-9, 0], [-10, 30], [-10, 60], [9, 0], [10, 30], [10, 60], [-4, -64], [4, -64],
                     [-8, -62], [8, -62], [14, 68], [18, 66], [8, 64], [-14, 68], [-18, 66], [-8, 64]], float)
    base *= 1.8
    people = [base + [100, 180], base * [1, 1.1] + [260, 190] + rng.normal(0, 0.5, (25, 2))]
    maps = _synthetic_maps(people, size, stride)
    model = Model("op", constant_maps_model(tmp_path / "op.onnx", maps, size))
    image = np.zeros((736, 736, 3), np.uint8)          # the frame: 2x the network input
    joints, pafs = OpenPoseDecoder().run(model, image)
    assert len(joints) == 25 and len(pafs) == 26
    truth = [p * 2.0 for p in people]                  # input px -> frame px
    for j in range(25):
        assert joints[j].shape == (2, 3), f"joint {j}: {joints[j].shape}"
        for t in truth:
            d = np.linalg.norm(joints[j][:, :2] - t[j], axis=1).min()
            assert d < 2.0 * stride, f"joint {j}: nearest candidate {d:.1f} px from the truth"
    for k, (a, b) in enumerate(body25.PAF_PAIRS):
        P = pafs[k]
        assert P.shape == (2, 2)
        owner_a = [int(np.argmin([np.linalg.norm(c[:2] - t[a]) for t in truth])) for c in joints[a]]
        owner_b = [int(np.argmin([np.linalg.norm(c[:2] - t[b]) for t in truth])) for c in joints[b]]
        for i in range(2):
            for j in range(2):
                if owner_a[i] == owner_b[j]:
                    assert P[i, j] > 0.5, f"limb {a}-{b}: same person scored {P[i, j]:.2f}"
                else:
                    assert P[i, j] < 0.1, f"limb {a}-{b}: across people scored {P[i, j]:.2f}"


# -- the installed models on real pixels ---------------------------------------------------------------
def _installed():
    m = load_manifest().get("models", {})
    if len(m) < 6:
        pytest.skip(f"models not installed in {models_dir()} (run `appliance models install`)")
    return m


@pytest.fixture(scope="module")
def infer():
    _installed()
    from appliance.inference.frameset import FrameSetInference, load_role_models

    return FrameSetInference(load_role_models(EngineConfig(providers="auto")))


def test_manifest_records_the_litert_check():
    m = _installed()
    for name, e in m.items():
        assert e["check_max_rel_diff"] < 1e-3, name
        assert sha256_file(models_dir() / e["file"]) == e["sha256"], name


#: Points marked by eye on skimage.data.astronaut() (512 x 512, pixels): the person's right
#: is the image left.
ASTRONAUT_BODY = {"nose": (224, 126), "r_eye": (202, 100), "l_eye": (247, 101), "r_shoulder": (105, 240),
                  "l_shoulder": (310, 255)}
#: iBUG 68 index -> point: nose tip, outer eye corners, mouth corners, chin.
ASTRONAUT_FACE = {30: (224, 126), 36: (193, 100), 45: (257, 100), 48: (204, 142), 54: (245, 142), 8: (224, 176)}


def test_astronaut_body_and_face_land_where_they_should(infer):
    skimage_data = pytest.importorskip("skimage.data")
    img = skimage_data.astronaut()
    bodies = infer.body([img], [None])
    assert len(bodies[0].landmarks) == 1, "one person in the photo"
    lm = bodies[0].landmarks[0]
    assert lm.flag > 0.8
    for name, (x, y) in ASTRONAUT_BODY.items():
        j = body25.JOINT_INDEX[name]
        tol = 25.0 if "shoulder" in name else 8.0
        d = float(np.hypot(*(lm.body25[j, :2] - (x, y))))
        assert d < tol, f"{name}: {d:.1f} px from the marked point"
        assert len(bodies[0].joints[j]) == 1
    faces = infer.faces([img], bodies)
    assert len(faces[0]) == 1
    f = faces[0][0]
    for k, (x, y) in ASTRONAUT_FACE.items():
        d = float(np.hypot(*(f.landmarks[k, :2] - (x, y))))
        assert d < 8.0, f"face landmark {k}: {d:.1f} px from the marked point"
    # limbs of the one crop hold together; the message arrays have the schema's shapes
    from appliance.bus.codec import decode, encode
    from appliance.inference.messages import body_view_body, face_view_body

    body = {"frame": 0, "seq": 0, "timestamp_ns": 0, "views": [body_view_body("0", bodies[0])]}
    decode(encode("body_detections", body), "body_detections")
    decode(encode("face_detections", {"frame": 0, "seq": 0, "timestamp_ns": 0,
                                      "views": [face_view_body("0", faces[0])]}), "face_detections")
    assert bodies[0].pafs[0].shape == (1, 1) and bodies[0].pafs[0][0, 0] > 0.5


def test_empty_frame_gives_empty_detections(infer):
    img = np.full((480, 640, 3), 128, np.uint8)
    bodies = infer.body([img, np.zeros((480, 640, 3), np.uint8)], [None, None])
    for vb in bodies:
        assert vb.landmarks == [] and all(len(j) == 0 for j in vb.joints)
        assert all(p.size == 0 for p in vb.pafs)
    assert infer.faces([img, img], bodies) == [[], []]
    assert infer.hands([img, img], [[], []], bodies) == [[], []]


def test_hand_answers_fit_the_schema_and_regression_follows_chirality(infer):
    from appliance.bootstrap.rois import HandRoi
    from appliance.bus.codec import decode, encode
    from appliance.inference.hands import place_regression
    from appliance.inference.messages import hand_view_body

    img = np.full((300, 300, 3), 90, np.uint8)
    rois = [[HandRoi(person=3, side=0, center=np.array([150.0, 150.0]), radius=40.0)]]
    answers = infer.hands([img], rois, [infer.body([img], [None])[0]])
    body = {"frame": 1, "seq": 1, "timestamp_ns": 5, "views": [hand_view_body("0", answers[0])]}
    out = decode(encode("hand_detections", body), "hand_detections")
    assert all(h["roi"]["person"] == 3 for h in out["views"][0]["hands"])
    # the regression posed for the right chirality follows the keypoints, the mirrored one does not
    rng = np.random.default_rng(0)
    world = rng.normal(0, 0.03, (21, 3))
    kp = world[:, :2] * 900.0 + [120.0, 80.0]
    _, same = place_regression(world, kp, mirror=False)
    _, other = place_regression(world, kp, mirror=True)
    assert np.abs(same - kp).max() < 1e-6
    assert np.linalg.norm(other - kp, axis=1).mean() > 5.0


def test_models_install_is_idempotent(capsys):
    _installed()
    from appliance.inference.models import install

    before = json.dumps(load_manifest(), sort_keys=True)
    install(log=print)
    assert "up to date" in capsys.readouterr().out
    assert json.dumps(load_manifest(), sort_keys=True) == before


def test_heatmap_refinement_moves_points_to_the_blob_centre():
    from appliance.inference.body import HM_SIZE, LM_SIZE, refine_with_heatmaps

    # point 0: a blob centred at heatmap cell (20.3, 30.6) -> refined to its weighted mean;
    # point 1: a heatmap below the confidence threshold -> unchanged; point 2: outside the crop
    scale = LM_SIZE / HM_SIZE
    ys, xs = np.mgrid[0:HM_SIZE, 0:HM_SIZE]
    logits = np.full((1, 3, HM_SIZE, HM_SIZE), -10.0, np.float32)
    logits[0, 0] = 8.0 - 4.0 * ((xs - 20.3) ** 2 + (ys - 30.6) ** 2)
    logits[0, 1] = -1.0
    xy = np.array([[[21.5 * scale, 29.5 * scale], [100.0, 120.0], [-60.0, 400.0]]])
    out = refine_with_heatmaps(xy, logits)
    assert np.hypot(*(out[0, 0] / scale - (20.3, 30.6))) < 0.15
    assert np.array_equal(out[0, 1:], xy[0, 1:])


def test_dropped_outputs_leave_their_nodes_out(tmp_path):
    """BlazePose's segmentation and world-landmark heads are left out of the ONNX model with
    every node only they need; what is kept equals the full conversion."""
    _installed()
    import onnx
    import onnxruntime as ort

    from appliance.inference.models import DEFAULT_MODELS
    from appliance.inference.tflite_to_onnx import ConversionError, convert

    spec = DEFAULT_MODELS["pose_landmark_full"]
    tfl = models_dir() / "tflite" / "pose_landmark_full.tflite"
    if not tfl.exists():
        pytest.skip(f"{tfl}: the extracted .tflite is not kept here")
    full, pruned = tmp_path / "full.onnx", tmp_path / "pruned.onnx"
    convert(tfl, full)
    info = convert(tfl, pruned, spec.drop_outputs)
    assert set(spec.drop_outputs) and not set(spec.drop_outputs) & set(info["outputs"])
    n_full, n_pruned = len(onnx.load(str(full)).graph.node), len(onnx.load(str(pruned)).graph.node)
    assert n_pruned < n_full - 20, (n_full, n_pruned)
    x = np.random.default_rng(0).uniform(0, 1, (2, 3, 256, 256)).astype(np.float32)
    a = ort.InferenceSession(str(full), providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(str(pruned), providers=["CPUExecutionProvider"])
    ra = dict(zip([o.name for o in a.get_outputs()], a.run(None, {"image": x})))
    rb = dict(zip([o.name for o in b.get_outputs()], b.run(None, {"image": x})))
    assert set(rb) == set(ra) - set(spec.drop_outputs)
    for name, v in rb.items():
        np.testing.assert_allclose(v, ra[name], rtol=1e-5, atol=1e-5)
    with pytest.raises(ConversionError, match="no output named"):
        convert(tfl, tmp_path / "bad.onnx", ("Identity_9",))
    # the installed model is the pruned one
    entry = load_manifest()["models"]["pose_landmark_full"]
    assert entry["dropped_outputs"] == list(spec.drop_outputs)
    assert not set(spec.drop_outputs) & set(entry["outputs"])


def test_hand_regressor_moves_with_the_hand_and_turns_with_its_crop():
    """The published hand keypoints: rows of the fitted map sum to 1 (a shifted hand gives
    shifted keypoints) and the offsets live in the crop's axes (a rotated hand and crop give
    rotated keypoints)."""
    from appliance.inference.hands import HAND_REGRESSOR

    rng = np.random.default_rng(3)
    pts = rng.uniform(400, 460, (21, 2))
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    out = HAND_REGRESSOR.apply(pts, np.eye(2), 40.0)
    np.testing.assert_allclose(HAND_REGRESSOR.dense(21).sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(HAND_REGRESSOR.apply(pts + (35.0, -12.0), np.eye(2), 40.0), out + (35.0, -12.0),
                               atol=1e-9)
    # rotating the points about the origin by R, and the crop with them (image -> crop axes
    # R^T), rotates the result
    np.testing.assert_allclose(HAND_REGRESSOR.apply(pts @ R.T, R.T, 40.0), out @ R.T, atol=1e-9)
    assert np.abs(out - pts).max() > 0.5      # it is not the identity


def test_skeletons_too_old_for_a_frame_set_place_no_body_crops():
    """Live, behind: skeletons more than ``max_skeleton_age_s`` older than the frame set (trigger
    times) place no crops (the person detector takes over); fresh ones, or untimed ones, do."""
    from appliance.inference.frameset import FrameSetInference, InferenceSettings
    from tests._synthetic_scene import make_rig

    cam = list(make_rig(2))[0]
    infer = FrameSetInference({}, InferenceSettings(max_skeleton_age_s=0.5))
    assert infer._skeleton_crops(cam, 0) == []                       # none yet
    j = np.zeros((1, 25, 3))
    j[0, :, 1] = np.linspace(0.1, 1.7, 25)                           # a standing person at the origin
    infer.set_skeletons(j, [4], t_ns=10_000_000_000)
    fresh = infer._skeleton_crops(cam, 10_000_000_000 + 400_000_000)
    assert len(fresh) == 1 and fresh[0].tag == 4
    assert infer._skeleton_crops(cam, 10_000_000_000 + 600_000_000) == []
    assert infer.skeletons_fresh(None)
    infer.set_skeletons(j, [4])                                      # untimed (offline scoring)
    assert len(infer._skeleton_crops(cam, 10**15)) == 1


def test_prelu_runs_as_depthwise_convolutions_with_the_same_outputs(tmp_path):
    """The converter writes PRelu (per-channel slope, NCHW) as s * x + (1 - s) * relu(x) with
    depthwise 1x1 convolutions (ONNX Runtime's PRelu leaves its blocked layout and was ~2/3 of
    the face mesh's time); it equals ONNX's PRelu, and the installed face mesh has none left."""
    import onnx
    import onnxruntime as ort

    from appliance.inference.tflite_to_onnx import _Graph, _prelu_as_convs

    rng = np.random.default_rng(1)
    slope = rng.uniform(-1.6, 1.4, 8).astype(np.float32)   # the face mesh's slopes span this
    x = rng.normal(0, 2, (2, 8, 5, 7)).astype(np.float32)

    def run(build) -> np.ndarray:
        G = _Graph()
        y = build(G)
        G.node("Identity", [y], ["y"])
        graph = helper.make_graph(G.nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, x.shape)],
                                  [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], G.inits)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
        model.ir_version = 8
        path = tmp_path / f"m{len(list(tmp_path.iterdir()))}.onnx"
        onnx.save(model, str(path))
        return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]

    ours = run(lambda G: _prelu_as_convs(G, "x", slope))
    ref = run(lambda G: G.node("PRelu", ["x", G.const(slope.reshape(8, 1, 1), "k")]))
    np.testing.assert_allclose(ours, np.where(x > 0, x, slope[None, :, None, None] * x), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)
    _installed()
    face = onnx.load(str(models_dir() / load_manifest()["models"]["face_landmark"]["file"]))
    assert not [n for n in face.graph.node if n.op_type == "PRelu"]


def test_eval_hand_crops_from_the_ground_truth_answer_every_visible_hand(tmp_path):
    """``appliance eval inference --hand-crops ground-truth`` (the bound for crop placement):
    one hand_keypoints pass per visible hand on the crop of its true keypoints; every visible
    hand is answered and lands near the truth, and it scores at least the service's crops
    answered view by view; the service's answers from the views score above both."""
    import subprocess
    import sys
    from pathlib import Path

    from appliance.evaluation.inference_accuracy import evaluate
    from appliance.inference.frameset import FrameSetInference, InferenceSettings, load_role_models
    from appliance.sim.export import load_sim_dataset

    _installed()
    ds = tmp_path / "studio"
    res = subprocess.run([sys.executable, "-m", "appliance.cli", "sim", "--scene", "studio", "--frames", "2",
                          "--images", "--out", str(ds)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    data = load_sim_dataset(ds)
    models = load_role_models(EngineConfig(providers="auto"))
    truth = evaluate(data, Path(ds) / "images", [0, 1], FrameSetInference(models), hand_crops="ground-truth")
    per_view = evaluate(data, Path(ds) / "images", [0, 1], FrameSetInference(models, InferenceSettings(
        hand_consensus="off", hand_locate_views=0, hand_keypoint_views=0)))
    service = evaluate(data, Path(ds) / "images", [0, 1], FrameSetInference(models))
    n_visible = int(data.visibility["hands"][:2].sum())
    assert len(truth.hand_err) == len(per_view.hand_err) == len(service.hand_err) == n_visible > 100
    err = np.asarray(truth.hand_err)
    assert np.isfinite(err).all() and np.median(err) < 5.0, np.median(err)
    t, p, s = truth.summary()["hands"], per_view.summary()["hands"], service.summary()["hands"]
    assert t["within_5px_pct"] >= p["within_5px_pct"] - 2.0, (t, p)
    assert s["within_5px_pct"] > max(t["within_5px_pct"], p["within_5px_pct"]), (t, p, s)
    # the per-view run's hand networks ran in every view, the service's in at most 3 / 2 of
    # a grouped hand's views (each view still answered: the counts above)
    inf = FrameSetInference(models)
    for m in models.values():
        m.spent.update(crops=0)
    evaluate(data, Path(ds) / "images", [0], inf)
    n_hands = int(data.visibility["hands"][0].any(axis=-1).sum())      # (view, person, side) seen
    located, ran = models["hand_locate"].spent["crops"], models["hand_keypoints"].spent["crops"]
    assert ran < located < n_hands, (ran, located, n_hands)
    with pytest.raises(ValueError, match="hand_crops"):
        evaluate(data, Path(ds) / "images", [0], FrameSetInference(models), hand_crops="oracle")


def test_multiview_points_reproject_one_hand_consistently_and_drop_an_outlier_view():
    """Each hand's located keypoints, triangulated over its views (a wrong view dropped) and
    reprojected: every view, the wrong one too, gets points near the hand's true projection."""
    from appliance.inference.hands import multiview_points
    from tests._synthetic_scene import make_rig

    rig = make_rig(6)
    rng = np.random.default_rng(3)
    hand = np.array([0.2, -0.1, 1.1]) + rng.normal(0, 0.04, (21, 3))     # metres, a hand-sized cloud
    truth = [c.project(hand) for c in rig]
    sides = [float(np.ptp(t, axis=0).max()) for t in truth]
    located = [t + rng.normal(0, 0.03 * s, t.shape) for t, s in zip(truth, sides)]   # 3 % of the hand
    located[2] = truth[2] + np.array([0.6 * sides[2], -0.4 * sides[2]])               # a wrong hand
    other = [t + 5.0 for t in truth[:3]]                 # a second hand, in three views
    out, out2 = multiview_points(rig, [(list(range(6)), located, [0.9] * 6, sides),
                                       ([0, 1, 2], other, [0.9] * 3, sides[:3])], max_residual=0.15, min_views=3)
    assert out is not None and len(out) == 6 and out2 is not None and len(out2) == 3
    for v in range(6):
        err = np.median(np.linalg.norm(out[v] - truth[v], axis=1)) / sides[v]
        assert err < 0.03, (v, err)
    # the wrong view's own points were far off; its reprojection is not
    assert np.median(np.linalg.norm(located[2] - truth[2], axis=1)) / sides[2] > 0.5
    # too few views, or a view twice: nothing to make consistent
    assert multiview_points(rig, [([0, 1], located[:2], [0.9] * 2, sides[:2]),
                                  ([0, 0, 1], located[:3], [0.9] * 3, sides[:3])], min_views=3) == [None, None]
    # one finger wrong in two views (taken for another finger): only those keypoints are left out
    fingers = [t + rng.normal(0, 0.01 * s, t.shape) for t, s in zip(truth, sides)]
    for v in (1, 4):
        fingers[v][8] = truth[v][12] + 0.3 * sides[v]
    (fixed,) = multiview_points(rig, [(list(range(6)), fingers, [0.9] * 6, sides)], max_residual=0.15)
    for v in range(6):
        e = np.linalg.norm(fixed[v] - truth[v], axis=1) / sides[v]
        assert e[8] < 0.03 and e.max() < 0.05, (v, e[8], e.max())
    # a hand projected into views it was not given in; a weight of 0 leaves a view out
    (into,) = multiview_points(rig, [([0, 1, 2, 3], located[:2] + [located[2], located[3]], [0.9, 0.9, 0.0, 0.9],
                                      sides[:4])], min_views=3, targets=[[4, 5, 2]])
    assert len(into) == 3
    for k, v in enumerate((4, 5, 2)):
        assert np.median(np.linalg.norm(into[k] - truth[v], axis=1)) < 0.05 * sides[v], v     # 3 views of 3 % noise
    assert multiview_points(rig, [([0, 1, 2], located[:3], [0.9, 0.9, 0.0], sides[:3])], min_views=3) == [None]


def test_hand_recheck_runs_the_other_located_views_of_a_hand_whose_views_disagree():
    """Two runs of a hand nearly always agree with their own triangulation; a located third
    view that does not is the check: its crop is run too. Views that all agree add nothing."""
    from appliance.inference.crops import Crop
    from appliance.inference.frameset import FrameSetInference, InferenceSettings
    from appliance.inference.hands import HandResult
    from tests._synthetic_scene import make_rig

    rig = make_rig(6)
    rng = np.random.default_rng(5)
    hand = np.array([0.1, 0.0, 1.0]) + rng.normal(0, 0.04, (21, 3))

    def result(v, shift=0.0, score=0.9):
        uv = rig[v].project(hand)
        side = float(np.ptp(uv, axis=0).max())
        kp = np.concatenate([uv + shift * side, np.full((21, 1), score)], axis=1)
        return HandResult(kp, np.r_[uv.min(0), uv.max(0)], score, 0.2, hand.copy(), Crop(uv.mean(0), 2 * side), side,
                          uv, uv)

    infer = FrameSetInference({}, InferenceSettings())
    crops = [(v, Crop(np.zeros(2), 10.0)) for v in range(3)]
    groups = [[0, 1, 2]]
    final = {0, 1}
    agree = [result(0), result(1), result(2)]
    proj = infer._final_projections(rig, crops, groups, agree, final)
    assert infer._rechecks(groups, proj, agree, final) == []
    wrong = [result(0), result(1, shift=0.5), result(2)]            # run view 1 found another hand
    proj = infer._final_projections(rig, crops, groups, wrong, final)
    assert infer._rechecks(groups, proj, wrong, final) == [2]
    # nothing left to run: no recheck
    assert infer._rechecks(groups, proj, wrong, {0, 1, 2}) == []


def test_hand_arm_gate_leaves_out_a_view_that_answered_with_another_hand():
    """A handshake: in one of a hand's three views the network answered with the other
    person's hand (its wrist far from this person's skeleton wrist). The gate leaves that view
    out of the triangulation, which then lands on the right hand, and the view answers with
    the projection ("views"); without the gate (0) the wrong view pulls the answer off."""
    from appliance.inference.crops import Crop
    from appliance.inference.frameset import FrameSetInference, InferenceSettings
    from appliance.inference.hands import HandResult
    from tests._synthetic_scene import make_rig

    rig = make_rig(6)
    rng = np.random.default_rng(3)
    hand = np.array([0.1, 0.0, 1.0]) + rng.normal(0, 0.03, (21, 3))
    hand[0] = [0.1, 0.0, 1.0]                                         # the wrist
    other = hand + np.array([0.25, 0.0, 0.0])                         # the other person's hand
    skeleton = np.full((1, 25, 3), np.nan)
    skeleton[0, 4] = hand[0] + 0.01                                   # right wrist (BODY25 4), 1 cm off

    def result(v, pts, score=0.9):
        uv = rig[v].project(pts)
        side = float(np.ptp(uv, axis=0).max())
        kp = np.concatenate([uv, np.full((21, 1), score)], axis=1)
        return HandResult(kp, np.r_[uv.min(0), uv.max(0)], score, 0.9, pts.copy(), Crop(uv.mean(0), 2 * side), side,
                          uv, uv)

    crops = [(v, Crop(np.zeros(2), 10.0)) for v in range(3)]
    groups, keys, final = [[0, 1, 2]], [(7, 1)], {0, 1, 2}
    errors = {}
    for gate in (1.0, 0.0):
        infer = FrameSetInference({}, InferenceSettings(hand_arm_gate=gate))
        infer.set_skeletons(skeleton, [7])
        results = [result(0, hand), result(1, other, score=0.95), result(2, hand)]
        arms = infer._arm_points(rig, crops, groups, keys)
        on_arm = infer._on_arm(groups, arms, results)
        assert on_arm == ([[1.0, 0.0, 1.0]] if gate else [[1.0, 1.0, 1.0]])
        proj = infer._final_projections(rig, crops, groups, results, final, on_arm)
        infer._answer_from_views(groups, results, final, proj, on_arm)
        truth = rig[1].project(hand)
        errors[gate] = np.median(np.linalg.norm(results[1].keypoints[:, :2] - truth, axis=1)) / results[0].side_px
        if gate:
            assert results[1].source == "views" and results[0].source == "crop"
    assert errors[1.0] < 0.02, errors
    assert errors[0.0] > 0.3, errors


def test_hand_lift_places_a_hand_that_one_view_shows_at_the_skeleton_wrist_depth():
    """A handshake: of a hand's three located views only one shows it (presence 0.9); the
    other two hold the other person's hand, weakly. With another person's skeleton within
    ``hand_lift_near`` the hand is placed in those views from the good one, at the depth of
    the skeleton wrist plus the network's relative depths, and run in the good view and the
    best-shown other one; with nobody near, or two good views, nothing is lifted."""
    from appliance.inference.crops import Crop
    from appliance.inference.frameset import FrameSetInference, InferenceSettings
    from appliance.inference.hands import HandResult
    from tests._synthetic_scene import make_rig

    rig = make_rig(6)
    rng = np.random.default_rng(4)
    wrist = np.array([0.1, 0.0, 1.0])
    hand = wrist + rng.normal(0, 0.04, (21, 3))
    hand[0] = wrist
    other = hand + np.array([0.0, 0.3, 0.05])                        # the other person's hand

    def result(v, pts, score):
        uv = rig[v].project(pts)
        side = float(np.ptp(uv, axis=0).max())
        cam_pts = rig[v].world_to_camera(pts)                        # the network's world landmarks:
        kp = np.concatenate([uv, np.full((21, 1), score)], axis=1)   # camera axes about the hand's centre
        return HandResult(kp, np.r_[uv.min(0), uv.max(0)], score, 0.9, cam_pts - cam_pts.mean(0),
                          Crop(uv.mean(0), 2 * side), side, uv, uv)

    def skeletons(near_m):
        s = np.full((2, 25, 3), np.nan)
        s[0, 4] = wrist + np.array([0.0, 0.0, 0.01])                  # person 7's right wrist, 1 cm off
        s[1, 1] = wrist + np.array([near_m, 0.0, 0.0])                # person 8's neck
        return s

    crops = [(v, Crop(np.zeros(2), 10.0)) for v in range(3)]
    groups, keys, rank, on_arm = [[0, 1, 2]], [(7, 1)], [3.0, 1.0, 2.0], [[1.0, 1.0, 1.0]]
    infer = FrameSetInference({}, InferenceSettings())
    results = [result(0, hand, 0.9), result(1, other, 0.05), result(2, other, 0.1)]
    infer.set_skeletons(skeletons(0.3), [7, 8])
    points = [r.crop_points.copy() for r in results]
    assert infer._lift_single_views(rig, crops, groups, keys, results, on_arm, points, rank) == {0: [0, 2]}
    for v in (1, 2):
        truth = rig[v].project(hand)
        err = np.median(np.linalg.norm(points[v] - truth, axis=1)) / results[0].side_px
        before = np.median(np.linalg.norm(results[v].crop_points - truth, axis=1)) / results[0].side_px
        assert err < 0.05 < 0.3 < before, (v, err, before)
    # nobody within hand_lift_near (0.5 m): the views are left as they are
    infer.set_skeletons(skeletons(1.5), [7, 8])
    points = [r.crop_points.copy() for r in results]
    assert infer._lift_single_views(rig, crops, groups, keys, results, on_arm, points, rank) == {}
    assert all(np.array_equal(p, r.crop_points) for p, r in zip(points, results))
    # two views show it: they triangulate it (no lift); and hand_lift_near = 0 turns it off
    infer.set_skeletons(skeletons(0.3), [7, 8])
    two = [result(0, hand, 0.9), result(1, hand, 0.8), result(2, other, 0.1)]
    assert infer._lift_single_views(rig, crops, groups, keys, two, on_arm, [r.crop_points for r in two], rank) == {}
    off = FrameSetInference({}, InferenceSettings(hand_lift_near=0.0))
    off.set_skeletons(skeletons(0.3), [7, 8])
    assert off._lift_single_views(rig, crops, groups, keys, results, on_arm, [r.crop_points for r in results],
                                  rank) == {}


def test_body_consensus_moves_only_a_tracked_persons_outlier_joints_to_the_projection():
    """A track's BODY25 joints in 4 views, one joint wrong in one view (a limb taken for the
    other): with "outliers" that joint takes the projection of the robust triangulation, the
    others keep the network's points; a detector crop (no track) is left alone."""
    from appliance.inference.body import BodyLandmarks
    from appliance.inference.crops import Crop
    from appliance.inference.frameset import FrameSetInference, InferenceSettings
    from tests._synthetic_scene import make_rig

    rig = make_rig(4)
    rng = np.random.default_rng(2)
    body = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.3, (25, 3))      # metres, a person-sized cloud

    def lm(v, tag):
        uv = rig[v].project(body) + rng.normal(0, 0.5, (25, 2))
        crop = Crop(uv.mean(axis=0), float(np.ptp(uv, axis=0).max()))
        if tag is not None:
            crop.tag = tag
        return BodyLandmarks(np.zeros((33, 2)), np.ones(33), 0.9, crop, np.concatenate([uv, np.full((25, 1), 0.8)], 1))

    per_view = [[lm(v, 7)] for v in range(4)]
    per_view[0].append(lm(0, None))
    per_view[2][0].body25[4, :2] += 0.2 * per_view[2][0].crop.size                      # the wrong wrist
    before = [[b.body25.copy() for b in lms] for lms in per_view]
    FrameSetInference({}, InferenceSettings(body_consensus="outliers"))._body_consensus(per_view, rig)
    truth = rig[2].project(body)
    assert np.linalg.norm(per_view[2][0].body25[4, :2] - truth[4]) < 0.01 * per_view[2][0].crop.size
    moved = [np.flatnonzero(np.any(b.body25 != o, axis=1)).tolist() for lms, olds in zip(per_view, before)
             for b, o in zip(lms, olds)]
    # (view 0's track and detector crops, views 1, 2, 3)
    assert moved == [[], [], [], [4], []], moved
    with pytest.raises(ValueError, match="body_consensus"):
        InferenceSettings(body_consensus="yes")
    with pytest.raises(ValueError, match="hand_consensus"):
        InferenceSettings(hand_consensus="every")


def test_set_option_of_the_inference_commands_types_and_checks_each_setting():
    """``--set NAME=VALUE``: the value takes its default's type; an unknown name, a value of the
    wrong type or a choice not offered is an error naming it."""
    from appliance.commands._common import inference_settings
    from appliance.errors import ApplianceError

    s = inference_settings(["hand_keypoint_views=0", "hand_recheck=false", "hand_crop_scale=1.8",
                            "hand_consensus=all"])
    assert (s.hand_keypoint_views, s.hand_recheck, s.hand_crop_scale, s.hand_consensus) == (0, False, 1.8, "all")
    assert inference_settings([]).hand_keypoint_views == 2
    for bad, word in (("hand_views=2", "hand_views"), ("hand_recheck=maybe", "bool"),
                      ("hand_keypoint_views=two", "int"), ("body_consensus=some", "body_consensus"),
                      ("hand_refine", "NAME=VALUE")):
        with pytest.raises(ApplianceError, match=word):
            inference_settings([bad])


def test_two_people_side_by_side_both_get_a_body_crop():
    """Person detections ~0.15 of a crop apart are two people (two people within 0.5 m were one
    with the old 0.25 rule); a second detection on the same place is the same person."""
    from appliance.inference.crops import Crop
    from appliance.inference.frameset import FrameSetInference, InferenceSettings, load_role_models
    from tests._synthetic_scene import make_rig

    _installed()
    models = load_role_models(EngineConfig(providers="auto"))
    rig = make_rig(1)
    image = np.zeros((rig[0].height, rig[0].width, 3), np.uint8)
    for rule, expected in ((0.08, 2), (0.25, 1)):
        infer = FrameSetInference(models, InferenceSettings(detect_same_person=rule))
        infer._detect = lambda images, views: {0: [Crop(np.array([300.0, 300.0]), 600.0),
                                                   Crop(np.array([390.0, 300.0]), 600.0),      # 0.15 apart
                                                   Crop(np.array([310.0, 305.0]), 600.0)]}     # the first again
        models["body"].spent.update(crops=0)
        infer.body([image], rig)
        assert models["body"].spent["crops"] == expected, rule


def test_distinct_people_keeps_one_answer_per_person_and_prefers_the_tracked_crop():
    from appliance.inference.body import BodyLandmarks
    from appliance.inference.crops import Crop
    from appliance.inference.frameset import _distinct_people

    rng = np.random.default_rng(4)
    joints = rng.uniform(200, 600, (25, 2))

    def lm(offset, tag, flag):
        crop = Crop(np.array([400.0, 400.0]), 500.0)
        crop.tag = tag
        return BodyLandmarks(np.zeros((33, 2)), np.ones(33), flag, crop,
                             np.concatenate([joints + offset, np.ones((25, 1))], axis=1))

    tracked, again, neighbour = lm(0.0, 3, 0.8), lm(4.0, None, 0.99), lm(90.0, None, 0.9)
    kept = _distinct_people([again, neighbour, tracked])
    assert [id(k) for k in kept] == [id(tracked), id(neighbour)]


def test_inference_service_settings_have_the_frame_set_defaults():
    """The service passes every InferenceSettings field it declares by name: the declared
    defaults are the frame set's (no second copy to drift)."""
    import dataclasses

    from appliance.inference.frameset import InferenceSettings
    from services.inference import InferenceService

    base = InferenceSettings()
    shared = [d for d in InferenceService.SETTINGS if d.name in {f.name for f in dataclasses.fields(base)}]
    assert len(shared) >= 15
    for d in shared:
        assert d.default == getattr(base, d.name), d.name
    assert dict((d.name, d.default) for d in InferenceService.SETTINGS)["max_skeleton_age_ms"] == \
        1e3 * base.max_skeleton_age_s


def test_the_torch_providers_run_every_installed_model_as_onnx_runtime_does():
    """``torch_cpu`` (the ``torch_cuda`` code on the CPU): each installed model's outputs on the
    same batch of 2 (the astronaut photo and its mirror image, at the model's input size) equal
    ONNX Runtime's within float rounding. (On random noise the activations grow and
    pose_landmark_full's points differ by up to 0.15 px; on the photo by 1e-3 px.)"""
    import cv2
    from skimage.data import astronaut

    m = _installed()
    cfg_torch, cfg_ort = EngineConfig(providers=["torch_cpu"]), EngineConfig(providers=["cpu"])
    for name, e in m.items():
        path = models_dir() / e["file"]
        a, b = Model(name, path, cfg=cfg_ort), Model(name, path, cfg=cfg_torch)
        assert b.provider == "torch_cpu"
        photo = cv2.resize(astronaut(), a.input_chw[:0:-1]).astype(np.float32).transpose(2, 0, 1) / 255.0
        x = np.stack([photo, photo[:, :, ::-1]])
        ra, rb = a.run(x), b.run(x)
        assert ra.keys() == rb.keys(), name
        for k in ra:
            scale = max(1.0, float(np.abs(ra[k]).max()))
            assert np.abs(ra[k] - rb[k]).max() < 1e-4 * scale, (name, k)


def test_the_torch_providers_refuse_an_operator_they_do_not_run(tmp_path):
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, 8, 8])
    y = helper.make_tensor_value_info("out", TensorProto.FLOAT, ["batch", 3, 8, 8])
    g = helper.make_graph([helper.make_node("Tanh", ["image"], ["out"])], "tanh", [x], [y])
    path = _save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), tmp_path / "tanh.onnx")
    with pytest.raises(ModelError, match=r"tanh\.onnx.*\['Tanh'\]"):
        Model("x", path, cfg=EngineConfig(providers=["torch_cpu"]))
    assert Model("x", path, cfg=EngineConfig(providers=["cpu"])).run(np.zeros((1, 3, 8, 8), np.float32))
    if "torch_cuda" not in available_providers():
        with pytest.raises(ProviderError, match="torch_cuda.*demanded.*PyTorch with CUDA"):
            Model("x", path, cfg=EngineConfig(providers=["torch_cuda"]))


def test_a_batch_padded_for_a_cuda_graph_answers_as_the_batch_alone():
    """What a CUDA graph captured for 4 answers for 3 crops (zero rows padded, then dropped) is
    what the 3 crops give alone, for every installed model: the graphs rely on the rows of a
    batch not mixing. Batches go up to the next captured size; larger ones run node by node."""
    from appliance.inference.torch_graph import GRAPH_BATCHES, TorchGraph, graph_batch

    assert [graph_batch(n) for n in (1, 2, 3, 5, 12, 24, 32, 33)] == [1, 2, 4, 8, 16, 32, 32, None]
    assert graph_batch(GRAPH_BATCHES[-1] + 1) is None
    rng = np.random.default_rng(3)
    for name, e in _installed().items():
        g = TorchGraph(models_dir() / e["file"], "cpu")
        x = rng.uniform(0.0, 1.0, (3, *g.input_chw)).astype(np.float32)
        alone, padded = g(x), g.padded(x, graph_batch(3))
        assert [a.shape for a in alone] == [p.shape for p in padded], name
        for a, p in zip(alone, padded):
            assert np.abs(a - p).max() <= 1e-4 * max(1.0, float(np.abs(a).max())), name


def test_a_failed_cuda_graph_capture_runs_the_model_node_by_node(monkeypatch, caplog):
    """A capture that raises (or a graph that disagrees) turns the graphs off for the model,
    names the failure, and the batch is answered node by node; on the CPU graphs never start."""
    from appliance.inference import torch_graph as T

    e = _installed()["face_landmark"]
    path = models_dir() / e["file"]
    assert not T.TorchGraph(path, "cpu", cuda_graphs=True).cuda_graphs
    model = Model("face", path, cfg=EngineConfig(providers=["torch_cpu"]))
    assert model.cuda_graphs() is None
    g = model.session.graph
    g.cuda_graphs = True                           # as on CUDA

    class Broken:
        def __init__(self, graph, batch):
            raise RuntimeError("operation not permitted when stream is capturing")

    monkeypatch.setattr(T, "_CapturedGraph", Broken)
    x = np.random.default_rng(0).uniform(0.0, 1.0, (2, *g.input_chw)).astype(np.float32)
    with caplog.at_level("WARNING", logger="appliance.inference"):
        out = model.run(x)
    assert "CUDA graph for batch 2 failed" in caplog.text and "not permitted" in caplog.text
    assert model.cuda_graphs() == {"on": False, "captured": [],
                                   "failures": ["batch 2: RuntimeError: operation not permitted when stream is capturing"]}
    g.cuda_graphs = False
    for k, v in model.run(x).items():
        assert np.array_equal(out[k], v), k

    class Wrong:                                   # captures, but answers something else
        def __init__(self, graph, batch):
            self.graph = graph

        def run(self, x):
            return [o + 1.0 for o in self.graph.padded(x, len(x))]

    g.cuda_graphs, g.graph_failures = True, []
    monkeypatch.setattr(T, "_CapturedGraph", Wrong)
    model.run(x[:1])
    assert not g.cuda_graphs and "differs from the node-by-node run" in g.graph_failures[0]


def test_crops_cut_on_the_torch_device_are_the_cpu_crops():
    """The torch providers cut crops where they run (each image sent there once): rotated,
    mirrored and partly outside the image, they equal ``extract_many``'s (OpenCV) to within its
    rounding to uint8 (half a level), and one image array is sent once for every crop of it."""
    from skimage.data import astronaut

    from appliance.inference.crops import extract_many
    from appliance.inference.torch_graph import DeviceImages, sample_crops

    img = np.ascontiguousarray(np.pad(astronaut(), ((0, 200), (0, 300), (0, 0))))    # 712 x 812, not square
    rng = np.random.default_rng(0)
    crops = [Crop(np.array([rng.uniform(0, 812), rng.uniform(0, 712)]), rng.uniform(40, 500), rng.uniform(-3, 3),
                  mirror=bool(k % 3 == 0)) for k in range(12)]
    want = extract_many([(img, c) for c in crops], 224, (0.0, 1.0)) * 255.0
    images = DeviceImages(keep=2)
    got = sample_crops(images.get(img, "cpu"), [c.inverse(224) for c in crops], 224).numpy()
    for c in crops:                                   # the inverse undoes the forward map
        M, Mi = c.matrix(224), c.inverse(224)
        np.testing.assert_allclose(Mi[:, :2] @ M[:, :2], np.eye(2), atol=1e-12)
        np.testing.assert_allclose(Mi[:, :2] @ M[:, 2] + Mi[:, 2], 0.0, atol=1e-9)
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 0.55 and np.abs(got - want).mean() < 0.1
    assert want[:, :, 0, 0].min() == 0.0 or want[:, :, -1, -1].min() == 0.0       # some crops leave the image
    assert images.get(img, "cpu") is images.get(img, "cpu")                       # sent once
    other = img.copy()
    assert images.get(other, "cpu") is not images.get(img, "cpu")
    images.get(img[::2], "cpu")                                                  # keep = 2: the first one goes
    assert len(images._items) == 2


def test_the_torch_providers_run_the_crops_they_cut_as_onnx_runtime_runs_them():
    """``Model.run_crops`` on ``torch_cpu`` (crops cut on the torch device) answers for every
    installed model what ONNX Runtime answers for the same input (the crops it cut); a frame
    set through it finds the astronaut's body and face where ONNX Runtime's frame set does
    (OpenCV's crops are rounded to uint8, which alone moves BlazePose's points by up to ~3 px
    on this photo and its face mesh by up to ~0.7 px)."""
    from skimage.data import astronaut

    from appliance.inference.crops import extract_many
    from appliance.inference.frameset import FrameSetInference, load_role_models
    from appliance.inference.torch_graph import DeviceImages

    img = astronaut()
    crops = [Crop(np.array([224.0, 130.0]), 150.0, 0.0), Crop(np.array([230.0, 250.0]), 480.0, 0.2),
             Crop(np.array([200.0, 200.0]), 300.0, -0.4, mirror=True)]
    for name, e in _installed().items():
        path = models_dir() / e["file"]
        a, b = Model(name, path, cfg=EngineConfig(providers=["cpu"])), Model(name, path, cfg=EngineConfig(providers=["torch_cpu"]))
        requests = [(img, c) for c in crops]
        got = b.run_crops(requests, (-1.0, 1.0))
        assert b.spent["crops"] == 3
        cut = b.session.graph.crops(requests, (-1.0, 1.0), DeviceImages()).numpy()
        assert np.abs(cut - extract_many(requests, a.input_chw[1], (-1.0, 1.0))).max() < 2 * 0.55 / 255, name
        want = a.run(cut)
        for k in want:
            assert np.abs(want[k] - got[k]).max() < 1e-4 * max(1.0, float(np.abs(want[k]).max())), (name, k)
    found = []
    for providers in (["cpu"], ["torch_cpu"]):
        infer = FrameSetInference(load_role_models(EngineConfig(providers=providers)))
        bodies = infer.body([img], [None])
        found.append((bodies[0].landmarks, infer.faces([img], bodies)[0]))
    (b0, f0), (b1, f1) = found
    assert len(b0) == len(b1) == 1 and len(f0) == len(f1) == 1
    seen = [body25.JOINT_INDEX[n] for n in ("nose", "neck", "r_shoulder", "l_shoulder", "r_eye", "l_eye")]
    assert np.abs(b0[0].body25[seen, :2] - b1[0].body25[seen, :2]).max() < 5.0
    assert np.abs(f0[0].landmarks[:, :2] - f1[0].landmarks[:, :2]).max() < 1.5


def test_crops_cut_by_torch_are_bound_to_onnx_runtime_by_pointer(monkeypatch, caplog):
    """Under tensorrt / cuda the crops are cut on the GPU with PyTorch and bound to the ONNX
    Runtime session in GPU memory (``gpu_crops``). The same code path on the CPU (a CPU torch
    device, ONNX Runtime's CPU binding): every installed model answers as it does for the same
    crops passed as an array; a binding that fails sends the model back to OpenCV's crops, with
    a warning naming it, and it goes on answering."""
    from skimage.data import astronaut

    from appliance.inference.crops import extract_many
    from appliance.inference.torch_graph import DeviceImages, cut_crops

    img = astronaut()
    requests = [(img, Crop(np.array([224.0, 130.0]), 150.0, 0.0)), (img, Crop(np.array([230.0, 250.0]), 480.0, 0.2)),
                (img, Crop(np.array([200.0, 200.0]), 300.0, -0.4, mirror=True))]
    for name, e in _installed().items():
        m = Model(name, models_dir() / e["file"], cfg=EngineConfig(providers=["cpu"]))
        assert m.crop_device is None and m.crops_cut_on == "opencv"     # no GPU here
        m.crop_device = "cpu"                                            # the GPU path, on the CPU
        assert m.crops_cut_on == "torch:cpu"
        got = m.run_crops(requests, (-1.0, 1.0))
        want = m.run(cut_crops(requests, m.input_chw, (-1.0, 1.0), "cpu", DeviceImages()).numpy())
        for k in want:
            assert np.array_equal(want[k], got[k]), (name, k)
    opencv = m.run(extract_many(requests, m.input_chw[1], (-1.0, 1.0)))

    def broken():
        raise RuntimeError("no CUDA binding in this build")

    monkeypatch.setattr(m.session, "io_binding", broken)
    with caplog.at_level("WARNING", logger="appliance.inference"):
        out = m.run_crops(requests, (-1.0, 1.0))
    assert "crops on cpu failed" in caplog.text and "no CUDA binding" in caplog.text
    assert m.crop_device is None and m.crops_cut_on == "opencv" and len(m.crop_failures) == 1
    for k in out:
        assert np.array_equal(out[k], opencv[k]), k
