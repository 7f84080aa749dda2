"""Bus codec: round trips of every message type and rejection of malformed messages."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from appliance.bus import keys
from appliance.bus.codec import decode, decode_any, encode
from appliance.bus.schemas import REGISTRY, MessageError
from appliance.bus.session import BusSettings
from appliance.errors import ConfigError
from appliance.skeletons import body25

RNG = np.random.default_rng(0)


def body_detections_msg(n_views: int = 2, n_cand: int = 2, dtype=np.float64) -> dict:
    views = []
    for v in range(n_views):
        joints = [RNG.random((n_cand, 3)).astype(dtype) for _ in range(25)]
        pafs = [RNG.random((n_cand, n_cand)).astype(dtype) for _ in range(26)]
        views.append({"camera": str(v), "joints": joints, "pafs": pafs})
    return {"frame": 7, "seq": 7, "timestamp_ns": 123, "views": views}


def skeletons_msg() -> dict:
    j = RNG.random((25, 4))
    j[3] = [np.nan, np.nan, np.nan, 0.0]
    assignment = [[np.array([4, -1, 5], np.int32)[: v + 1] for _ in range(25)] for v in range(2)]
    return {
        "frame": 3,
        "timestamp_ns": 9,
        "people": [{"id": 4, "joints": j}, {"id": 5, "joints": j.astype(np.float32)}],
        "assignment": assignment,
    }


SAMPLES = {
    "calibration": {
        "cameras": [
            {"name": "0", "K": np.eye(3), "R": np.eye(3), "t": np.zeros(3), "width": 640, "height": 480, "dist": np.zeros(5)}
        ]
    },
    "camera_frame": {
        "camera": "cam0",
        "seq": 11,
        "t_trigger_ns": 1,
        "t_host_ns": 2,
        "encoding": "rgb8",
        "image": RNG.integers(0, 255, (48, 64, 3), dtype=np.uint8),
    },
    "body_detections": body_detections_msg(),
    "hand_detections": {
        "frame": 1,
        "seq": 1,
        "timestamp_ns": 5,
        "views": [
            {
                "camera": "0",
                "hands": [
                    {
                        "box": np.array([1.0, 2.0, 30.0, 40.0]),
                        "score": 0.9,
                        "keypoints": RNG.random((21, 3)),
                        "chirality": "left",
                        "chirality_score": 0.8,
                        "pose": {"params": RNG.random(48).astype(np.float32), "joints_2d": RNG.random((21, 2))},
                        "roi": {"person": 3, "side": "left", "center": np.array([15.0, 20.0]), "radius": 25.0},
                    },
                    {
                        "box": np.array([1.0, 2.0, 30.0, 40.0]),
                        "score": 0.5,
                        "keypoints": RNG.random((21, 3)),
                        "chirality": "unknown",
                        "chirality_score": 0.5,
                    },
                ],
            }
        ],
    },
    "hand_associations": {
        "frame": 1,
        "timestamp_ns": 5,
        "hands": [
            {"id": 3, "side": "left", "pose": RNG.random(45), "views": [
                {"camera": "0", "box": np.array([1.0, 2.0, 30.0, 40.0]), "keypoints": RNG.random((21, 3)),
                 "joints_2d": RNG.random((21, 2)), "zeta": 0.8, "xi": 0.9}]},
            {"id": 3, "side": "right", "views": []},
        ],
    },
    "face_associations": {
        "frame": 1,
        "timestamp_ns": 5,
        "faces": [{"id": 2, "views": [{"camera": "0", "box": np.array([0.0, 0, 9, 9]), "keypoints": RNG.random((68, 3)),
                                       "xi": 0.7}]}],
    },
    "face_detections": {
        "frame": 1,
        "seq": 1,
        "timestamp_ns": 5,
        "views": [{"camera": "0", "faces": [{"box": np.array([0.0, 0, 9, 9]), "score": 0.7, "keypoints": RNG.random((68, 3))}]}],
    },
    "skeletons": skeletons_msg(),
    "feedback_masks": {
        "frame": 3,
        "timestamp_ns": 5,
        "scale": 0.125,
        "falloff_px": 40.0,
        "views": [{"camera": "0", "height": 60, "width": 80,
                   "people": [{"id": 2, "y0": 4, "x0": 10, "tau": RNG.integers(0, 256, (20, 12)).astype(np.uint8)}]},
                  {"camera": "1", "height": 60, "width": 80, "people": []}],
    },
    "smplx": {
        "frame": 2,
        "timestamp_ns": 3,
        "publish_ns": 4,
        "rig": "studio",
        "backend": "anny",
        "shape_labels": "anny_phenotype",
        "expression_labels": "arkit52",
        "people": [
            {
                "id": 1,
                "transl": np.array([1, 2, 3], np.float32),
                "global_orient": np.zeros(3, np.float32),
                "body_pose": np.zeros((21, 3), np.float32),
                "jaw_pose": np.zeros(3, np.float16),
                "leye_pose": np.zeros(3, np.float16),
                "reye_pose": np.zeros(3, np.float16),
                "left_hand_pose": np.zeros((15, 3), np.float16),
                "right_hand_pose": np.zeros((15, 3), np.float16),
                "shape": np.full(6, 0.5, np.float32),
                "expression": np.zeros(52, np.float16),
                "confidence": np.ones(4, np.float16),
            }
        ],
    },
    "heartbeat": {
        "service": "association",
        "pid": 1,
        "state": "running",
        "mode": "live",
        "uptime_s": 1.5,
        "msgs_in": 3,
        "msgs_out": 2,
        "dropped": 0,
        "rejected": 1,
        "errors": 0,
        "latency_ms": 2.5,
        "latency_ms_max": 4.0,
        "fps": 29.9,
        "last_error": "",
    },
    "end_of_stream": {"source": "replay_source", "stream": "mocap/x/detections/body", "frames": 301},
    "trigger": {"count": 1234, "t_pulse_ns": 1_700_000_000_000_000_000, "period_ns": 33_333_333, "running": True},
    "frame_ref": {"ring": "127.0.0.1_7447_mocap_x_cam_0_frame", "slot": 3, "gen": 42, "nbytes": 3_145_850},
}


def assert_same(a, b):
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert a == b


def test_every_registered_type_has_a_sample():
    assert set(SAMPLES) == set(REGISTRY)


@pytest.mark.parametrize("type_name", sorted(SAMPLES))
def test_round_trip(type_name):
    data = encode(type_name, SAMPLES[type_name])
    assert isinstance(data, bytes)
    assert_same(SAMPLES[type_name], decode(data, type_name))
    name, body = decode_any(data)
    assert name == type_name


def test_array_wire_layout_is_dtype_shape_bytes():
    data = encode("skeletons", {"frame": 0, "timestamp_ns": 0, "people": [{"id": 1, "joints": np.ones((25, 4), np.float32)}]})
    env = msgpack.unpackb(data)
    nd = env["body"]["people"][0]["joints"]["__nd__"]
    assert nd[0] == "<f4" and nd[1] == [25, 4] and len(nd[2]) == 25 * 4 * 4
    assert env["type"] == "skeletons" and env["v"] == 1


def test_truncated_bytes_rejected():
    data = encode("body_detections", SAMPLES["body_detections"])
    for cut in (1, len(data) // 2, len(data) - 1):
        with pytest.raises(MessageError, match="body_detections"):
            decode(data[:cut], "body_detections")


def test_garbage_and_empty_rejected():
    for junk in (b"", b"\xff\x00garbage", msgpack.packb([1, 2, 3]), msgpack.packb({"type": "skeletons"})):
        with pytest.raises(MessageError):
            decode(junk, "skeletons")


def test_wrong_version_rejected():
    data = encode("skeletons", SAMPLES["skeletons"])
    env = msgpack.unpackb(data, raw=False)
    env["v"] = 2
    with pytest.raises(MessageError, match=r"skeletons\.v: schema version 2"):
        decode(msgpack.packb(env, use_bin_type=True), "skeletons")


def test_wrong_type_rejected():
    data = encode("heartbeat", SAMPLES["heartbeat"])
    with pytest.raises(MessageError, match="got a 'heartbeat' message"):
        decode(data, "skeletons")
    with pytest.raises(MessageError, match="unknown message type"):
        decode(data, "no_such_type")


def test_bad_hand_roi_and_association_rejected():
    import copy

    body = copy.deepcopy(SAMPLES["hand_detections"])
    body["views"][0]["hands"][0]["roi"]["side"] = "up"
    with pytest.raises(MessageError, match=r"roi\.side"):
        encode("hand_detections", body)
    assoc = copy.deepcopy(SAMPLES["hand_associations"])
    assoc["hands"][0]["views"][0]["keypoints"] = np.zeros((20, 3))
    with pytest.raises(MessageError, match=r"hands\[0\]\.views\[0\]\.keypoints"):
        encode("hand_associations", assoc)


def _raw_skeleton(joints_nd, drop=None):
    body = {"frame": 1, "timestamp_ns": 1, "people": [{"id": 1, "joints": {"__nd__": joints_nd}}]}
    if drop:
        del body[drop]
    return msgpack.packb({"type": "skeletons", "v": 1, "body": body}, use_bin_type=True)


def test_wrong_dtype_rejected():
    a = np.zeros((25, 4), np.int32)
    with pytest.raises(MessageError, match=r"people\[0\]\.joints: dtype int32 not allowed"):
        decode(_raw_skeleton(["<i4", [25, 4], a.tobytes()]), "skeletons")
    with pytest.raises(MessageError, match="dtype"):
        decode(_raw_skeleton(["|O", [25, 4], a.tobytes()]), "skeletons")
    with pytest.raises(MessageError, match="dtype"):
        encode("skeletons", {"frame": 1, "timestamp_ns": 1, "people": [{"id": 1, "joints": a}]})


def test_wrong_shape_rejected():
    a = np.zeros((24, 4))
    with pytest.raises(MessageError, match=r"joints: shape \(24, 4\) does not match \(25, 4\)"):
        decode(_raw_skeleton(["<f8", [24, 4], a.tobytes()]), "skeletons")


def test_byte_count_mismatch_rejected():
    a = np.zeros((25, 4))
    with pytest.raises(MessageError, match="needs 800 bytes, got 792"):
        decode(_raw_skeleton(["<f8", [25, 4], a.tobytes()[:-8]]), "skeletons")


def test_missing_field_rejected():
    a = np.zeros((25, 4))
    with pytest.raises(MessageError, match=r"skeletons\.frame: missing required field"):
        decode(_raw_skeleton(["<f8", [25, 4], a.tobytes()], drop="frame"), "skeletons")


def test_body_detections_cross_checks():
    msg = body_detections_msg()
    msg["views"][1]["joints"] = msg["views"][1]["joints"][:24]
    with pytest.raises(MessageError, match=r"views\[1\]\.joints: expected 25 items"):
        encode("body_detections", msg)
    msg = body_detections_msg()
    a, b = body25.PAF_PAIRS[3]
    msg["views"][0]["pafs"][3] = np.zeros((2, 3))
    with pytest.raises(MessageError, match=r"views\[0\]\.pafs\[3\]: shape \(2, 3\) does not match"):
        encode("body_detections", msg)


def test_body_detections_with_a_nan_name_the_array():
    # the finite check runs over every array of the message at once; a failure still names
    # the one array that holds the NaN or infinity
    for field, index, bad in (("pafs", 7, np.nan), ("joints", 12, np.inf)):
        msg = body_detections_msg()
        arr = np.array(msg["views"][1][field][index], dtype=np.float64)
        arr.flat[arr.size - 1] = bad
        msg["views"][1][field][index] = arr
        with pytest.raises(MessageError, match=rf"views\[1\]\.{field}\[{index}\]: has NaN or infinite"):
            encode("body_detections", msg)
    assert decode(encode("body_detections", body_detections_msg()), "body_detections")["views"]


def test_the_finite_check_reads_every_dtype_and_layout():
    # the check joins the arrays' bytes per dtype: float32 and float64 arrays, a Fortran-order
    # (not C-contiguous) one and empty ones are all read as numbers, wherever the NaN is
    from appliance.bus.schemas import _all_finite
    base = [np.zeros((0, 3), np.float32), np.ones((2, 3), np.float32), np.ones((3, 2), np.float64),
            np.asfortranarray(np.arange(12, dtype=np.float64).reshape(4, 3)), np.zeros((0, 0)),
            np.full(2, 1.5 * 2.0 ** 1017)]   # finite, though its high word read as float32 is a NaN
    assert _all_finite(base) and _all_finite([])
    for k in (1, 2, 3):
        for bad in (np.nan, np.inf, -np.inf):
            arrays = [a.copy(order="K") for a in base]
            arrays[k].flat[arrays[k].size - 1] = bad
            assert not _all_finite(arrays), (k, bad)
    msg = body_detections_msg(n_views=3, dtype=np.float32)
    arr = np.asfortranarray(np.array(msg["views"][2]["joints"][3], dtype=np.float64))
    arr[-1, 0] = np.nan
    msg["views"][2]["joints"][3] = arr
    with pytest.raises(MessageError, match=r"views\[2\]\.joints\[3\]: has NaN or infinite"):
        encode("body_detections", msg)


def test_big_endian_arrays_are_normalised():
    j = np.arange(100, dtype=">f8").reshape(25, 4)
    body = decode(encode("skeletons", {"frame": 0, "timestamp_ns": 0, "people": [{"id": 0, "joints": j}]}), "skeletons")
    assert body["people"][0]["joints"].dtype == np.dtype("<f8")
    np.testing.assert_array_equal(body["people"][0]["joints"], j)


def test_keys_are_functions_of_the_rig():
    assert keys.body_detections("studio") == "mocap/studio/detections/body"
    assert keys.camera_frame("studio", "cam3") == "mocap/studio/cam/cam3/frame"
    assert keys.heartbeat("studio", "association") == "mocap/studio/service/association/heartbeat"
    assert keys.end_of_stream("studio") == "mocap/studio/control/eos"
    assert keys.skeletons("a") != keys.skeletons("b")
    for bad in ("", "a/b", "*", "x y"):
        with pytest.raises(ConfigError):
            keys.skeletons(bad)


def test_bus_settings_loopback_only():
    assert BusSettings.from_dict({"endpoint": "tcp/127.0.0.1:9000"}).endpoint.endswith("9000")
    with pytest.raises(ConfigError, match="not a loopback"):
        BusSettings.from_dict({"endpoint": "tcp/0.0.0.0:7447"})
    with pytest.raises(ConfigError, match="unknown setting"):
        BusSettings.from_dict({"endpint": "tcp/127.0.0.1:1"})


def test_bench_codec_times_valid_studio_messages(capsys):
    # the benchmark's messages are valid ones that round-trip, and it prints every figure
    import json

    from appliance.cli import main
    from appliance.commands.bench_codec import sample_messages

    msgs = sample_messages(6, 2, np.random.default_rng(1))
    det = decode(encode("body_detections", msgs["body_detections"]), "body_detections")
    assert len(det["views"]) == 6 and all(len(v["pafs"]) == 26 for v in det["views"])
    assert [p["id"] for p in decode(encode("smplx", msgs["smplx"]), "smplx")["people"]] == [0, 1]
    assert main(["bench", "codec", "--repeats", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out["messages"]) == {"body_detections", "skeletons", "smplx"}
    for fig in out["messages"].values():
        assert fig["bytes"] > 0 and 0 < fig["decode_ms"] and 0 < fig["decode_ms_busy"] <= fig["decode_ms_busy_p90"]
