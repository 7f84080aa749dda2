"""State-changing messages are guarded: a calibration that does not fit the running rig, has
unusable values or comes from another source than the configured one is rejected and counted
and never replaces the rig's calibration."""

from __future__ import annotations

from types import SimpleNamespace

import msgpack
import numpy as np

from _synthetic_scene import make_rig
from appliance.bus import codec
from appliance.bus.convert import calibration_body
from appliance.service.base import Service


class _Payload(bytes):
    def to_bytes(self) -> bytes:
        return bytes(self)


def raw(type_name: str, body: dict) -> bytes:
    """Packed without validation (what a faulty publisher could send)."""
    return msgpack.packb({"type": type_name, "v": 1, "body": body}, default=codec._default, use_bin_type=True)


def service(bus: dict | None = None) -> Service:
    svc = Service({"bus": dict({"rig": "g"}, **(bus or {})), "services": {"svc": {}}}, "svc")
    svc.session = SimpleNamespace(declare_subscriber=lambda key, cb: SimpleNamespace(undeclare=lambda: None))
    return svc


def feed(svc: Service, sub, data: bytes) -> None:
    svc._on_sample(sub, SimpleNamespace(payload=_Payload(data), key_expr=sub.key))
    while (item := svc._pop()) is not None:
        svc._handle(*item)


def test_a_calibration_that_does_not_fit_the_running_rig_is_rejected():
    svc = service()
    got = []
    sub = svc.subscribe_calibration(lambda body, key: got.append(body))
    rig = calibration_body(make_rig(3))
    feed(svc, sub, codec.encode("calibration", rig))
    assert len(got) == 1
    smaller = {"cameras": rig["cameras"][:2]}
    feed(svc, sub, codec.encode("calibration", smaller))              # another rig
    resized = {"cameras": [dict(c, width=c["width"] // 2) for c in rig["cameras"]]}
    feed(svc, sub, codec.encode("calibration", resized))              # other image sizes
    nan = {"cameras": [dict(rig["cameras"][0], K=np.full((3, 3), np.nan))] + rig["cameras"][1:]}
    feed(svc, sub, raw("calibration", nan))                           # non-finite
    singular = {"cameras": [dict(rig["cameras"][0], K=np.zeros((3, 3)))] + rig["cameras"][1:]}
    feed(svc, sub, raw("calibration", singular))                      # singular K
    shear = {"cameras": [dict(rig["cameras"][0], R=np.diag([1.0, 2.0, 0.5]))] + rig["cameras"][1:]}
    feed(svc, sub, raw("calibration", shear))                         # not a rotation
    assert len(got) == 1 and svc.rejected == 5 and svc.errors == 0
    moved = {"cameras": [dict(c, t=np.asarray(c["t"]) + 0.01) for c in rig["cameras"]]}
    feed(svc, sub, codec.encode("calibration", moved))                # a recalibration of the same rig
    assert len(got) == 2


def test_the_rig_takes_calibration_only_from_its_configured_source():
    svc = service({"calibration_from": "replay_source"})
    got = []
    sub = svc.subscribe_calibration(lambda body, key: got.append(body))
    rig = calibration_body(make_rig(3))
    feed(svc, sub, codec.encode("calibration", rig))                               # no source
    feed(svc, sub, codec.encode("calibration", dict(rig, source="intruder")))
    assert not got and svc.rejected == 2
    assert "only from 'replay_source'" in svc.last_error
    feed(svc, sub, codec.encode("calibration", dict(rig, source="replay_source")))
    assert len(got) == 1


def test_the_live_studio_configs_name_their_calibration_source():
    """A service that starts (or restarts) takes the first calibration it sees unless the rig
    names its source: the soak caught a restarted bootstrap taking a stray one-camera rig. The
    live studio configs name the service that publishes theirs, and it stamps its messages."""
    import inspect
    from pathlib import Path

    from appliance.service.config import load_config

    root = Path(__file__).resolve().parents[1]
    for name, source in (("studio.toml", "sim_detector"), ("studio_onnx.toml", "inference")):
        cfg = load_config(root / "configs" / name)
        assert cfg["bus"]["calibration_from"] == source, name
        assert source in cfg["services"], name
    import services.inference as inference
    import services.sim_detector as sim_detector

    for mod in (inference, sim_detector):
        src = inspect.getsource(mod)
        assert src.count("calibration_body(") == src.count("source=self.section"), mod.__name__
