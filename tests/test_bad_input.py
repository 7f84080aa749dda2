"""Bad data everywhere gives a clear message naming the file or field: no traceback, no spin;
values on the bus are checked for finiteness and plausible ranges; --json is strict JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.bus.codec import decode, encode
from appliance.bus.convert import body_detections_body, calibration_body
from appliance.bus.schemas import MessageError
from appliance.commands._common import strict_json
from appliance.datasets.detections import write_detection_file
from appliance.datasets.fourda import load_dataset
from appliance.errors import DataFormatError

REPO = Path(__file__).resolve().parents[1]


def write_dataset(root: Path, n_frames: int = 3):
    cams = make_rig(3)
    cams.save(root / "calibration.json")
    (root / "detection").mkdir(parents=True)
    rng = np.random.default_rng(0)
    frames = [render_detections(cams, [person_pose((0, 0), 0.1 * f)], rng)[0] for f in range(n_frames)]
    for v, cam in enumerate(cams):
        write_detection_file(root / "detection" / f"{cam.name}.txt", [fr[v] for fr in frames], cam.width, cam.height)
    return cams, frames


def cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "appliance.cli", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def test_detection_files_with_zero_frames_fail_at_once(tmp_path):
    cams, _ = write_dataset(tmp_path)
    for cam in cams:
        (tmp_path / "detection" / f"{cam.name}.txt").write_text("4\t0\n")
    with pytest.raises(DataFormatError, match="no frames"):
        load_dataset(tmp_path)
    res = cli("replay", "--dataset", tmp_path, "--out", tmp_path / "o.jsonl", timeout=60)  # no spin
    assert res.returncode != 0 and "no frames" in res.stderr and "Traceback" not in res.stderr


def test_nan_candidate_count_names_file_and_frame(tmp_path):
    write_dataset(tmp_path)
    path = tmp_path / "detection" / "0.txt"
    lines = path.read_text().split("\n")
    lines[1] = "nan"  # line 0: skeleton type and frame count; line 1: the first candidate count
    path.write_text("\n".join(lines))
    with pytest.raises(DataFormatError, match=r"0\.txt: frame 0: bad candidate count of joint 0 nan"):
        load_dataset(tmp_path)


@pytest.mark.parametrize("field,value,why", [
    ("K", [0, 0, 0, 0, 0, 0, 0, 0, 1], "not a camera matrix"),
    ("K", [100, 0, 50, 0, 100, 50, 1, 0, 1], "not a camera matrix"),
    ("RT", [1, 0, 0, 0, 0, 2, 0, 0, 0, 0, 0.5, 0], "not orthonormal"),
])
def test_singular_K_and_non_rotation_R_in_calibration_files(tmp_path, field, value, why):
    write_dataset(tmp_path)
    calib = json.loads((tmp_path / "calibration.json").read_text())
    name = next(iter(calib))
    calib[name][field] = value
    calib[name].pop("R", None) if field == "RT" else None
    calib[name].pop("T", None) if field == "RT" else None
    (tmp_path / "calibration.json").write_text(json.dumps(calib))
    with pytest.raises(DataFormatError, match=why):
        load_dataset(tmp_path)


def test_binary_prediction_file_and_folder_output(tmp_path, shelf_dir):
    pred = tmp_path / "pred.jsonl"
    pred.write_bytes(bytes(range(256)) * 8)
    res = cli("eval", "shelf", "--data", shelf_dir, "--pred", pred)
    assert res.returncode != 0 and "not a text file" in res.stderr and "Traceback" not in res.stderr
    (tmp_path / "folder").mkdir()
    res = cli("replay", "--dataset", shelf_dir, "--max-frames", 2, "--out", tmp_path / "folder")
    assert res.returncode != 0 and "is a folder" in res.stderr and "Traceback" not in res.stderr


def test_recorder_output_that_is_a_folder_is_a_configuration_error(tmp_path):
    from appliance.errors import ConfigError
    from services.recorder import Recorder

    rec = Recorder({"bus": {"rig": "b"}, "services": {"recorder": {"out": str(tmp_path)}}}, "recorder")
    with pytest.raises(ConfigError, match="cannot write"):
        rec.setup()


def calib_body(**change):
    body = calibration_body(make_rig(3))
    body["cameras"][0].update(change)
    return body


@pytest.mark.parametrize("change,field", [
    ({"K": np.diag([0.0, 0.0, 1.0])}, "cameras[0].K"),
    ({"K": np.full((3, 3), np.nan)}, "cameras[0].K"),
    ({"R": np.diag([1.0, 2.0, 0.5])}, "cameras[0].R"),
    ({"R": np.diag([1.0, 1.0, -1.0])}, "cameras[0].R"),
    ({"t": np.array([np.inf, 0.0, 0.0])}, "cameras[0].t"),
    ({"width": 0}, "cameras[0].width"),
    ({"height": 10**7}, "cameras[0].height"),
])
def test_calibration_messages_with_unusable_values_are_rejected(change, field):
    good = calib_body()
    decode(encode("calibration", good), "calibration")
    bad = calib_body(**change)
    from appliance.bus.schemas import get

    with pytest.raises(MessageError, match=field.replace("[", r"\[").replace("]", r"\]")):
        get("calibration").validate(bad)


def test_detections_with_nan_pafs_or_absurd_timestamps_are_rejected():
    cams = make_rig(3)
    views = render_detections(cams, [person_pose((0, 0), 0.0)], np.random.default_rng(0))[0]
    body = body_detections_body(0, views, cams.names, 1_000)
    encode("body_detections", body)
    nan_paf = next(i for i, p in enumerate(body["views"][0]["pafs"]) if p.size)
    body["views"][0]["pafs"][nan_paf] = np.full_like(body["views"][0]["pafs"][nan_paf], np.nan)
    with pytest.raises(MessageError, match=rf"views\[0\].pafs\[{nan_paf}\]: has NaN"):
        encode("body_detections", body)
    body = body_detections_body(0, views, cams.names, -5)
    with pytest.raises(MessageError, match="timestamp_ns: -5 ns is not a plausible time"):
        encode("body_detections", body)


def test_camera_frames_with_absurd_sizes_are_rejected():
    frame = {"camera": "0", "seq": 1, "t_trigger_ns": 1, "t_host_ns": 2, "encoding": "rgb8",
             "image": np.zeros((4, 4, 3), np.uint8)}
    encode("camera_frame", frame)
    with pytest.raises(MessageError, match="image"):
        encode("camera_frame", dict(frame, image=np.zeros((0, 4, 3), np.uint8)))
    with pytest.raises(MessageError, match="does not fit encoding mono8"):
        encode("camera_frame", dict(frame, encoding="mono8"))
    with pytest.raises(MessageError, match="t_host_ns"):
        encode("camera_frame", dict(frame, t_host_ns=2**63 - 1))


def test_json_figures_are_strict():
    text = strict_json({"a": float("nan"), "b": [1.0, float("inf")], "c": np.float32("nan"), "d": 2})
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": None, "d": 2}
