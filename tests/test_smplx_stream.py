"""The smplx stream: fitted people through the bus drive an avatar (posing reproduces the fitted
joints), the record stays compact, a malformed message is rejected with a clear error."""

from __future__ import annotations

import copy
import threading
import time

import numpy as np
import pytest

from appliance.bus.codec import decode, encode
from appliance.bus.convert import smplx_body
from appliance.bus.schemas import MessageError
from appliance.fitting import FittingConfig, TotalFitter
from appliance.fitting.posing import Poser
from appliance.fitting.stream import LABELS, label_names, person_record
from appliance.geometry import CameraGroup
from appliance.sim.rig import make_rig


@pytest.fixture(scope="module")
def fitted():
    """Two people fitted over a few frames from noiseless synthetic observations."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_fitting import _observe, _true_motion

    from appliance.bodymodels.anny_model import load_anny_model

    model = load_anny_model()
    rig = CameraGroup(list(make_rig(6, seed=0)))
    fitter = TotalFitter(rig, FittingConfig(), model)
    shape = fitter.kin.body_shape(fitter.shapes.default_rest())
    xs = _true_motion(fitter.layout, 3, np.random.default_rng(5))
    for t, x in enumerate(xs):
        a, _ = _observe(fitter, shape, x, rig, track_id=3)
        b, _ = _observe(fitter, shape, x + np.r_[-1.2, 0.4, 0, np.zeros(fitter.layout.size - 3)], rig, track_id=8)
        results = fitter.fit(t, [a, b])
    return model, results


def _message(model, results, with_joints=False):
    records = [person_record(r, model.expression_labels, with_joints) for r in results]
    return smplx_body(7, 123, "studio", model.name, label_names(model), records)


def test_record_is_compact_and_labelled(fitted):
    model, results = fitted
    one = len(encode("smplx", _message(model, results[:1])))
    none = len(encode("smplx", _message(model, [])))
    assert one - none <= 1024  # bytes per person
    body = _message(model, results)
    assert LABELS[body["shape_labels"]] == tuple(model.phenotype_labels)
    assert LABELS[body["expression_labels"]] == tuple(model.expression_labels)


def test_posing_a_received_message_reproduces_the_fitted_joints_through_the_bus(fitted):
    from appliance.bus import keys
    from appliance.bus.session import BusSettings, free_local_port, open_session

    model, results = fitted
    port = free_local_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    got, ready = [], threading.Event()
    with open_session(BusSettings(endpoint=endpoint, rig="studio"), mode="router") as router:
        with open_session(BusSettings(endpoint=endpoint, rig="studio"), mode="client") as sub_s, \
                open_session(BusSettings(endpoint=endpoint, rig="studio"), mode="client") as pub_s:
            key = keys.smplx("studio")

            def on_sample(sample):
                got.append(decode(sample.payload.to_bytes(), "smplx"))
                ready.set()

            sub = sub_s.declare_subscriber(key, on_sample)
            pub = pub_s.declare_publisher(key)
            deadline = time.monotonic() + 10
            while not ready.is_set() and time.monotonic() < deadline:
                pub.put(encode("smplx", _message(model, results)))
                ready.wait(0.2)
            sub.undeclare()
            pub.undeclare()
        del router
    assert got, "no smplx message came through the bus"
    poser = Poser(model)
    by_id = {r.track_id: r for r in results}
    for person in got[0]["people"]:
        joints = poser.joints(person)
        err = np.linalg.norm(joints - by_id[person["id"]].joints55, axis=1).max()
        assert err < 0.002, f"person {person['id']}: {err * 1000:.2f} mm"
    v, f = poser.mesh(got[0]["people"][0])
    assert v.shape == (model.num_vertices, 3) and np.isfinite(v).all() and f.shape[1] == 3
    some = np.random.default_rng(1).choice(model.num_vertices, 500, replace=False)  # e.g. a decimated mesh's
    part, f2 = poser.mesh(got[0]["people"][0], vertices=some)
    np.testing.assert_allclose(part, v[some], atol=2e-6)  # posing a subset poses exactly those vertices
    assert f2 is f


@pytest.mark.parametrize("breakage, field", [
    (lambda b: b["people"][0].__setitem__("body_pose", np.zeros((20, 3), np.float32)), "people[0].body_pose"),
    (lambda b: b["people"][0]["transl"].__setitem__(0, np.nan), "people[0].transl"),
    (lambda b: b["people"][0].pop("confidence"), "people[0]"),
    (lambda b: b.__setitem__("backend", 3), "backend"),
])
def test_malformed_smplx_message_is_rejected_with_the_field(fitted, breakage, field):
    model, results = fitted
    body = copy.deepcopy(_message(model, results))
    for p in body["people"]:
        for k, v in p.items():
            if isinstance(v, np.ndarray):
                p[k] = v.copy()
    breakage(body)
    import msgpack

    from appliance.bus.codec import _default as default  # encode() validates, so pack by hand

    data = msgpack.packb({"type": "smplx", "v": 2, "body": body}, default=default, use_bin_type=True)
    with pytest.raises(MessageError) as info:
        decode(data, "smplx")
    assert field in str(info.value)
    with pytest.raises(MessageError, match="smplx"):
        decode(encode("smplx", _message(model, results))[:-7], "smplx")
