"""Calibration formats: 4D Association JSON, EasyMocap YAML, Anipose/Pose2Sim/FreeMoCap TOML."""

from __future__ import annotations

import json

import numpy as np
import pytest

from appliance.calibration.formats import load_calibration, rigs_equal, save_calibration
from appliance.errors import DataFormatError
from appliance.sim.rig import make_rig


@pytest.fixture
def rig():
    return make_rig(num_cameras=4, seed=3)


@pytest.mark.parametrize("name,fmt,units", [("c.json", "4da", "m"), ("easymocap", "easymocap", "m"),
                                            ("em/intri.yml", None, "m"), ("pose2sim.toml", "toml", "m"),
                                            ("freemocap.toml", "toml", "mm")])
def test_every_format_round_trips_to_1e9(tmp_path, rig, name, fmt, units):
    written = save_calibration(rig, tmp_path / name, fmt, units=units)
    assert all(p.exists() for p in written)
    back = load_calibration(tmp_path / name, fmt)
    assert back.names == rig.names
    assert rigs_equal(rig, back) < 1e-9
    again = tmp_path / ("again_" + name.replace("/", "_"))
    save_calibration(back, again, fmt or "easymocap", units=units)
    assert rigs_equal(rig, load_calibration(again, fmt or "easymocap")) < 1e-9


def test_freemocap_toml_is_in_millimetres_and_guessed(tmp_path, rig):
    save_calibration(rig, tmp_path / "f.toml", units="mm")
    import tomllib

    t_mm = tomllib.loads((tmp_path / "f.toml").read_text())["cam_0"]["translation"]
    np.testing.assert_allclose(t_mm, 1000 * rig[0].t, atol=1e-9)
    assert rigs_equal(load_calibration(tmp_path / "f.toml"), rig) < 1e-9          # units guessed: mm
    metres = load_calibration(tmp_path / "f.toml", units="m")                         # forced: 1000x too far
    assert abs(np.linalg.norm(metres[0].center) / np.linalg.norm(rig[0].center) - 1000) < 1e-6


def test_easymocap_reads_rvec_only_and_missing_image_size(tmp_path, rig):
    save_calibration(rig, tmp_path, "easymocap")
    intri = (tmp_path / "intri.yml").read_text()
    extri = (tmp_path / "extri.yml").read_text()
    # an older EasyMocap file: no H_/W_, no Rot_ (only the Rodrigues R_)
    intri = "\n".join(l for l in intri.splitlines() if not l.startswith(("H_", "W_"))) + "\n"
    lines, skip = [], 0
    for l in extri.splitlines():
        if l.startswith("Rot_"):
            skip = 5
        if skip:
            skip -= 1
            continue
        lines.append(l)
    (tmp_path / "intri.yml").write_text(intri)
    (tmp_path / "extri.yml").write_text("\n".join(lines) + "\n")
    back = load_calibration(tmp_path)
    for a, b in zip(rig, back):
        assert np.abs(a.R - b.R).max() < 1e-12 and abs(b.width - a.width) <= 12 and abs(b.height - a.height) <= 12


def _check(path, *needles):
    with pytest.raises(DataFormatError) as err:
        load_calibration(path)
    msg = str(err.value)
    assert str(path.name) in msg, msg
    for n in needles:
        assert n in msg, msg


def test_malformed_files_name_the_file_and_the_field(tmp_path, rig):
    save_calibration(rig, tmp_path / "c.json")
    data = json.loads((tmp_path / "c.json").read_text())
    del data["2"]["K"]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    _check(tmp_path / "bad.json", "'2'", "'K'")

    save_calibration(rig, tmp_path / "em", "easymocap")
    intri = (tmp_path / "em" / "intri.yml").read_text()
    (tmp_path / "em" / "intri.yml").write_text(intri.replace("K_1:", "Kx_1:"))
    _check(tmp_path / "em" / "intri.yml", "'K_1'")
    (tmp_path / "em" / "intri.yml").write_text("%YAML:1.0\n---\nnames: [ \"0\"\nK_0: {{{\n")
    _check(tmp_path / "em" / "intri.yml", "not OpenCV YAML")
    save_calibration(rig, tmp_path / "em2", "easymocap")
    extri = (tmp_path / "em2" / "extri.yml").read_text()
    (tmp_path / "em2" / "extri.yml").write_text(extri.replace("T_3:", "Tx_3:"))
    _check(tmp_path / "em2" / "extri.yml", "'T_3'")

    save_calibration(rig, tmp_path / "a.toml")
    text = (tmp_path / "a.toml").read_text()
    (tmp_path / "b.toml").write_text(text.replace("rotation = ", "rot = ", 1))
    _check(tmp_path / "b.toml", "[cam_0]", "'rotation'")
    (tmp_path / "c.toml").write_text(text.replace("matrix = [ [", "matrix = [ [ [", 1))
    _check(tmp_path / "c.toml", "not valid TOML")
    (tmp_path / "d.toml").write_text(text.replace("size = [ 1024, 1024 ]", "size = [ 1024 ]", 1))
    _check(tmp_path / "d.toml", "[cam_0]", "'size'")
    (tmp_path / "e.toml").write_text("[metadata]\nadjusted = false\n")
    _check(tmp_path / "e.toml", "no camera tables")
    _check(tmp_path / "missing.toml", "cannot read")


def test_eval_calibration_works_on_every_format(tmp_path, shelf_dir, last_json):
    from appliance.cli import main
    from appliance.geometry import CameraGroup

    shelf = CameraGroup.load(shelf_dir / "calibration.json")
    base = ["eval", "calibration", "--data", str(shelf_dir), "--max-frames", "12", "--json"]
    assert main(base) == 0
    ref = last_json()
    for name, units in (("s.json", "m"), ("easymocap", "m"), ("s.toml", "m"), ("f.toml", "mm")):
        save_calibration(shelf, tmp_path / name, "easymocap" if name == "easymocap" else None, units=units)
        assert main(base + ["--calibration", str(tmp_path / name)]) == 0
        res = last_json()
        for cam, c in ref["cameras"].items():
            assert res["cameras"][cam]["samples"] == c["samples"]
            assert abs(res["cameras"][cam]["median_px"] - c["median_px"]) < 1e-3  # Shelf R is orthonormal to ~1e-6 only
    save_calibration(CameraGroup(list(shelf)[:3]), tmp_path / "three.json")
    assert main(base + ["--calibration", str(tmp_path / "three.json")]) == 2
