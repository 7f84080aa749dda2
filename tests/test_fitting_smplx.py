"""The optional SMPL-X backend fits: a synthetic SMPLX_NEUTRAL.npz (right keys and shapes,
made-up numbers) loads, drives the same fitter, and the stream carries its parameters."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.bodymodels.smplx_model import load_smplx_model
from appliance.fitting import FittingConfig, PersonObservation, TotalFitter
from appliance.fitting.fitter import BLOCK
from appliance.fitting.kinematics import ShapeBatch
from appliance.fitting.observations import FaceView, HandObservation, HandView
from appliance.fitting.posing import Poser
from appliance.fitting.stream import label_names, person_record
from appliance.geometry import CameraGroup
from appliance.sim.rig import make_rig
from tests._smplx_synthetic import write_synthetic_smplx


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("smplx_fit") / "SMPLX_NEUTRAL.npz"
    write_synthetic_smplx(path)
    return load_smplx_model(path)


def _observe(fitter, shape, x, rig):
    pts = fitter.kin.points(ShapeBatch.stack([shape]), x[None])[0]
    joints = np.ones((25, 4))
    joints[:, :3] = pts[BLOCK["body25"]]
    obs = PersonObservation(5, joints)
    for side in ("left", "right"):
        views = [HandView(v, np.concatenate([c.project(pts[BLOCK[f"{side}_hand"]]), np.ones((21, 1))], 1))
                 for v, c in enumerate(rig)]
        obs.hands[side] = HandObservation(side, views, x[fitter.layout.slice(f"{side}_hand_pose")])
    obs.face = [FaceView(v, np.concatenate([c.project(pts[BLOCK["face68"]]), np.ones((68, 1))], 1))
                for v, c in enumerate(rig)]
    return obs, pts


def test_the_synthetic_smplx_file_loads_and_fits(model):
    rig = CameraGroup(list(make_rig(6, seed=0)))
    fitter = TotalFitter(rig, FittingConfig(), model)
    assert fitter.layout.has_jaw and fitter.layout.size == 3 + 3 + 63 + 6 + 90 + 10 + 3
    shape = fitter.kin.body_shape(fitter.shapes.default_rest())
    rng = np.random.default_rng(0)
    x = np.zeros(fitter.layout.size)
    # standing upright in a z-up world: SMPL-X's y-up canonical frame turned about x
    x[3:6] = [np.pi / 2, 0.0, 0.4]
    x[0:3] = [0.3, -0.2, 0.95]
    body = fitter.layout.slice("body_pose")
    x[body] = rng.normal(0, 0.15, 63)
    x[body.start + 27: body.start + 33] = 0.0  # feet (not estimated)
    x[fitter.layout.slice("left_hand_pose")] = np.abs(rng.normal(0, 0.3, 45))
    for t in range(6):
        obs, pts = _observe(fitter, shape, x, rig)
        res = fitter.fit(t, [obs])[0]
    got = np.concatenate([res.body25, res.hands[0], res.hands[1], res.face68])
    err = np.linalg.norm(got - pts, axis=1)
    assert err[BLOCK["body25"]].mean() < 0.005 and err.max() < 0.02, err.max()
    rec = person_record(res, model.expression_labels)
    assert rec["shape"].shape == (len(model.phenotype_labels),) and rec["expression"].shape == (10,)
    assert label_names(model) == ("smplx_betas10", "smplx_expression10")
    joints = Poser(model).joints(rec)
    assert np.linalg.norm(joints - res.joints55, axis=1).max() < 0.002
