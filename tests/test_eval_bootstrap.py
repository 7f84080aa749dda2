"""`appliance eval hands` / `eval faces` on a simulated close interaction: the double-check NMS
gives hand boxes to the right (person, side) far more often than the detector score does, and
faces go to their people."""

from __future__ import annotations

import pytest

from appliance.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def duo40(sim_dataset):
    """40 frames of duo_close (two people in close contact: handshake, high five), seed 0."""
    return sim_dataset("duo_close", 40)


def test_double_check_beats_detector_score_on_close_hands(duo40, last_json):
    assert main(["eval", "hands", "--data", str(duo40), "--json"]) == 0
    res = last_json()
    assert res["rois"] == sum(res["outcomes"]["double_check"].values())
    assert res["ambiguous_rois"] >= 50                    # the scene really has shared boxes
    acc, amb = res["accuracy"], res["accuracy_ambiguous"]
    assert acc["double_check"] >= 93.0
    assert acc["double_check"] >= acc["top_score"] + 5.0
    assert amb["double_check"] >= amb["top_score"] + 20.0
    assert amb["double_check"] > amb["zeta_only"]        # the cross-scale score matters
    assert res["outcomes"]["double_check"]["wrong_hand"] < res["outcomes"]["top_score"]["wrong_hand"] / 5
    # a looser IoU keeps overlapping hands of different people apart
    assert main(["eval", "hands", "--data", str(duo40), "--iou", "0.7", "--json"]) == 0
    assert last_json()["accuracy"]["double_check"] >= acc["double_check"]


def test_eval_hands_refuses_a_dataset_without_hands(tmp_path, capsys):
    assert main(["eval", "hands", "--data", str(tmp_path)]) == 2
    assert "no hands/ folder" in capsys.readouterr().err


def test_faces_go_to_their_people(duo40, last_json):
    assert main(["eval", "faces", "--data", str(duo40), "--json"]) == 0
    res = last_json()
    assert res["rois"] >= 40 * 2 and res["rois"] == sum(res["outcomes"]["cross_scale"].values())
    assert res["outcomes"]["cross_scale"]["wrong_face"] == 0
    assert res["accuracy"]["cross_scale"] >= 99.0
    assert res["accuracy"]["cross_scale"] >= res["accuracy"]["nearest_center"]
