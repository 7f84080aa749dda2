"""Dataset readers: round trips and clear errors naming the file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.datasets.detections import read_detection_file, write_detection_file
from appliance.datasets.fourda import load_dataset
from appliance.datasets.groundtruth import read_skeleton_file, write_skeleton_file
from appliance.errors import DataFormatError


def _write_dataset(root, n_frames=3):
    cams = make_rig(3)
    cams.save(root / "calibration.json")
    (root / "detection").mkdir()
    rng = np.random.default_rng(0)
    frames = [render_detections(cams, [person_pose((0, 0), 0.1 * f)], rng)[0] for f in range(n_frames)]
    for v, cam in enumerate(cams):
        write_detection_file(root / "detection" / f"{cam.name}.txt", [fr[v] for fr in frames], cam.width, cam.height)
    return cams, frames


def test_detection_round_trip(tmp_path):
    cams, frames = _write_dataset(tmp_path)
    ds = load_dataset(tmp_path)
    assert ds.num_frames == 3 and len(ds.cameras) == 3
    for f in range(3):
        for v in range(3):
            for j in range(25):
                assert np.allclose(ds.frames[f][v].joints[j], frames[f][v].joints[j], atol=1e-3)


def test_truncated_detection_file_names_file_and_frame(tmp_path):
    _write_dataset(tmp_path)
    path = tmp_path / "detection" / "1.txt"
    tokens = path.read_text().split()
    path.write_text(" ".join(tokens[: len(tokens) - 40]))
    with pytest.raises(DataFormatError, match=r"1\.txt: truncated in frame 2"):
        load_dataset(tmp_path)


def test_non_numeric_and_wrong_type_detection_file(tmp_path):
    path = tmp_path / "0.txt"
    path.write_text("4 1 2 0.5 oops")
    with pytest.raises(DataFormatError, match=r"0\.txt: non-numeric token"):
        read_detection_file(path, 100, 100)
    path.write_text("0 1 0")
    with pytest.raises(DataFormatError, match=r"0\.txt: skeleton type 0 is not BODY25"):
        read_detection_file(path, 100, 100)


def test_missing_detection_file_and_corrupt_calibration(tmp_path):
    _write_dataset(tmp_path)
    (tmp_path / "detection" / "2.txt").unlink()
    with pytest.raises(DataFormatError, match=r"2\.txt: detection file for camera '2' is missing"):
        load_dataset(tmp_path)
    (tmp_path / "calibration.json").write_text("{not json")
    with pytest.raises(DataFormatError, match=r"calibration\.json: not valid JSON"):
        load_dataset(tmp_path)


def test_skeleton_file_round_trip_and_truncation(tmp_path):
    frames = [{0: np.arange(60, dtype=float).reshape(15, 4)}, {}, {3: np.ones((15, 4))}]
    path = tmp_path / "gt.txt"
    write_skeleton_file(path, 15, frames)
    J, back = read_skeleton_file(path)
    assert J == 15 and len(back) == 3 and np.allclose(back[0][0], frames[0][0]) and back[1] == {}
    path.write_text(" ".join(path.read_text().split()[:-5]))
    with pytest.raises(DataFormatError, match=r"gt\.txt: truncated"):
        read_skeleton_file(path)


def test_replay_reader_errors(tmp_path):
    from appliance.evaluation.shelf_pcp import read_replay_jsonl
    from appliance.skeletons import body25

    path = tmp_path / "out.jsonl"
    joints = [[0.1 * j, 0.0, 1.0, 0.9] for j in range(25)]
    joints[3] = None
    path.write_text(json.dumps({"joint_names": list(body25.JOINT_NAMES)}) + "\n"
                    + json.dumps({"frame": 1, "people": [{"id": 4, "joints": joints}]}) + "\n")
    frames = read_replay_jsonl(path)
    assert len(frames) == 2 and frames[0] == {} and np.isnan(frames[1][4][3, 0]) and frames[1][4][3, 3] == 0
    assert np.allclose(frames[1][4][5], [0.5, 0.0, 1.0, 0.9])
    path.write_text(json.dumps({"joint_names": list(body25.JOINT_NAMES)}) + "\n{\"frame\": 0, \"peo")
    with pytest.raises(DataFormatError, match=r"out\.jsonl:2: not valid JSON"):
        read_replay_jsonl(path)
    path.write_text('{"joint_names": ["nose"]}\n')
    with pytest.raises(DataFormatError, match=r"out\.jsonl:1: first line"):
        read_replay_jsonl(path)
