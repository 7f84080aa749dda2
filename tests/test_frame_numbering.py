"""The trigger numbering can start over while the appliance runs (a trigger box power-cycled, a
camera's frame counter reset), and the association can start its track ids again (a new
tracking epoch). Neither may stop the stream or carry one person's fit over to another:
appliance.capture.trigger.TriggerOrder tells a late frame from a new numbering; the frame-set
synchronizer, the inference service and the fitting service go on in the new numbering (under
`appliance up`, a trigger box killed -9 and restarted too); the fitting service forgets its
tracks at a new epoch, and the smplx stream carries the epoch for clients."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from appliance.bus import keys
from appliance.bus.codec import decode, encode
from appliance.bus.convert import calibration_body
from appliance.bus.session import BusSettings, free_local_port
from appliance.capture.sync import FrameSetSynchronizer
from appliance.capture.trigger import TriggerOrder
from appliance.service.testing import BusProbe, start_service

PERIOD_NS = 66_666_667   # 15 Hz


def test_a_lower_number_is_late_unless_far_back_or_triggered_later():
    order = TriggerOrder(gap=300, margin_ns=500_000_000)
    assert order.classify(10, 1_000_000_000) == "new"
    order.handled(10, 1_000_000_000)
    assert order.classify(11, 1_066_000_000) == "new"
    # a late frame (older trigger), the same trigger from another camera (time jitter)
    assert order.classify(9, 933_000_000) == "late"
    assert order.classify(10, 1_003_000_000) == "late"
    # a lower number triggered 2 s later: a new numbering, however small the step back
    assert order.classify(0, 3_000_000_000) == "restart"
    # no times known (0): only the gap rule
    order.handled(1000, 0)
    assert order.classify(800, 0) == "late" and order.classify(600, 0) == "restart"
    assert order.restarts == 2
    order.reset()
    assert order.classify(0, 0) == "new"


def test_the_synchronizer_starts_over_at_once_when_a_lower_number_comes_later():
    sync = FrameSetSynchronizer(["a", "b"], deadline_s=0.0)
    out = []
    for k in range(5):        # triggers 100..104, then the box restarts: 0, 1 (within the gap)
        out += sync.add("a", k, seq=100 + k, t_ns=(k + 1) * PERIOD_NS, now=0.0)
        out += sync.add("b", k, seq=100 + k, t_ns=(k + 1) * PERIOD_NS, now=0.0)
    for k in range(2):
        t = 2_000_000_000 + k * PERIOD_NS
        out += sync.add("a", k, seq=k, t_ns=t, now=0.0)
        out += sync.add("b", k, seq=k, t_ns=t, now=0.0)
    assert [s.seq for s in out] == [100, 101, 102, 103, 104, 0, 1]
    assert sync.stats.restarts == 1 and sync.stats.late == 0


# -- the fitting service ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def people():
    """BODY25 joints (metres) of two people of different build in the same motion, 45 frames."""
    from test_fitting import _true_motion

    from appliance.bodymodels.anny_model import load_anny_model
    from appliance.fitting import FittingConfig, TotalFitter
    from appliance.fitting.fitter import BLOCK
    from appliance.fitting.kinematics import ShapeBatch
    from appliance.geometry import CameraGroup
    from appliance.sim.rig import make_rig

    model = load_anny_model()
    rig = CameraGroup(list(make_rig(6, seed=0)))
    fitter = TotalFitter(rig, FittingConfig(), model)
    xs = _true_motion(fitter.layout, 45, np.random.default_rng(0))
    out = {}
    for name, phenotype in (("tall", [0.3, 0.7, 0.6, 0.4, 0.9, 0.45]), ("short", [0.7, 0.3, 0.4, 0.5, 0.1, 0.6])):
        shape = fitter.kin.body_shape(model.rest(torch.tensor([phenotype], dtype=torch.float32)))
        pts = fitter.kin.points(ShapeBatch.stack([shape] * len(xs)), xs)
        out[name] = np.concatenate([pts[:, BLOCK["body25"]], np.ones((len(xs), 25, 1))], axis=2)
    return rig, model, out


def _skeletons(frame: int, t_ns: int, joints: np.ndarray, epoch: int) -> bytes:
    return encode("skeletons", {"frame": frame, "timestamp_ns": t_ns, "epoch": epoch,
                                "people": [{"id": 0, "joints": joints}]})


def test_the_fitting_service_goes_on_when_the_numbering_restarts_and_forgets_tracks_at_a_new_epoch(tmp_path, people):
    from appliance.fitting.posing import Poser

    rig, model, joints = people
    settings = BusSettings(rig="fn", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg = tmp_path / "fit.toml"
    cfg.write_text(f'mode = "live"\n[bus]\nrig = "{settings.rig}"\nendpoint = "{settings.endpoint}"\n'
                   '[services.fitting]\nhands = false\nfaces = false\npublish_joints = true\nheartbeat_s = 0.2\n')
    smplx_key = keys.smplx(settings.rig)
    t0 = time.time_ns()
    # epoch 1: the tall person as track 0, frames 5000..5014; the box restarts: frames 0..14,
    # the same person and epoch; then epoch 2, whose track 0 is the short person, frames 15..44
    plan = ([(5000 + k, 1, "tall", k) for k in range(15)] + [(k, 1, "tall", 15 + k) for k in range(15)]
            + [(15 + k, 2, "short", k) for k in range(30)])
    with BusProbe(settings) as probe:
        probe.collect(smplx_key)
        proc = start_service("fitting", cfg)
        try:
            probe.wait_heartbeat("fitting", lambda hb: hb["state"] in ("ready", "running"), timeout=120)
            probe.put(keys.calibration(settings.rig), encode("calibration", calibration_body(rig)), block=True)
            time.sleep(0.5)
            for n, (frame, epoch, who, k) in enumerate(plan):
                t = t0 + n * PERIOD_NS + (2_000_000_000 if n >= 15 else 0)   # the restart took 2 s
                probe.put(keys.skeletons(settings.rig), _skeletons(frame, t, joints[who][k], epoch), block=True)
                probe.wait_messages(smplx_key, n + 1, timeout=30)
            hb = probe.wait_heartbeat("fitting", lambda hb: hb["epochs"] >= 1, timeout=30)
        finally:
            proc.terminate()
            proc.communicate(timeout=30)
        out = [decode(m, "smplx") for m in probe.received[smplx_key]]
    assert [b["frame"] for b in out] == [f for f, *_ in plan]      # nothing dropped at the restart
    assert [b["epoch"] for b in out] == [e for _, e, *_ in plan]
    assert hb["frame_restarts"] == 1 and hb["epochs"] == 1 and hb["dropped"] == 0
    poser = Poser(model, landmarks="fitting")

    def error_mm(body, who, k):
        return 1e3 * np.linalg.norm(poser.joints(body["people"][0])[:25] - joints[who][k][:, :3], axis=1).mean()

    # the tall person's track went on through the restart with its shape
    assert np.array_equal(out[29]["people"][0]["shape"], out[14]["people"][0]["shape"])
    assert error_mm(out[29], "tall", 29) < 15
    # the new epoch's track 0 is fitted as the short person it is, not with the tall one's shape
    assert not np.allclose(out[59]["people"][0]["shape"], out[29]["people"][0]["shape"], atol=0.05)
    assert error_mm(out[59], "short", 29) < 15


def test_the_inference_service_answers_the_frame_sets_of_a_restarted_numbering(tmp_path):
    """Before: every frame set after the restart was taken as late and dropped (``seq`` at or
    below the last one run) until the new numbers passed the old ones."""
    from appliance.geometry import Camera, CameraGroup

    K = np.array([[150.0, 0, 64], [0, 150, 64], [0, 0, 1]])
    rig = CameraGroup([Camera(str(i), K, np.eye(3), np.array([0.3 * i, 0.0, 3.0]), 128, 128) for i in range(2)])
    rig.save(tmp_path / "calibration.json")
    settings = BusSettings(rig="fi", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg = tmp_path / "inf.toml"
    cfg.write_text(f'mode = "live"\n[bus]\nrig = "{settings.rig}"\nendpoint = "{settings.endpoint}"\n'
                   f'[services.inference]\ncalibration = "{tmp_path / "calibration.json"}"\nheartbeat_s = 0.2\n')
    body_key = keys.body_detections(settings.rig)
    image = np.full((128, 128, 3), 90, np.uint8)
    t0 = time.time_ns()
    seqs = [5000, 5001, 5002, 0, 1, 2]           # the trigger box restarted after 5002
    with BusProbe(settings) as probe:
        probe.collect(body_key)
        proc = start_service("inference", cfg)
        try:
            probe.wait_heartbeat("inference", lambda hb: hb["state"] in ("ready", "running"), timeout=120)
            for n, seq in enumerate(seqs):
                t = t0 + n * PERIOD_NS + (2_000_000_000 if n >= 3 else 0)
                for cam in rig.names:
                    probe.put(keys.camera_frame(settings.rig, cam), encode("camera_frame", {
                        "camera": cam, "seq": seq, "t_trigger_ns": t, "t_host_ns": t, "encoding": "rgb8",
                        "image": image}), block=True)
                probe.wait_messages(body_key, n + 1, timeout=60)
            hb = probe.wait_heartbeat("inference", lambda hb: hb["frame_sets"] >= len(seqs), timeout=30)
        finally:
            proc.terminate()
            proc.communicate(timeout=30)
        frames = [decode(m, "body_detections")["frame"] for m in probe.received[body_key]]
    assert frames == seqs
    assert hb["trigger_restarts"] == 1 and hb["dropped"] == 0


def test_a_killed_trigger_box_counts_from_0_again_and_the_frame_sets_go_on(tmp_path):
    """Under ``appliance up``: two synthetic cameras on an emulated trigger box, the inference
    service on their frames. The box service is killed -9; the supervisor restarts it, and the
    new box counts from 0. Before: its first message (count 0: no pulse yet) made the grabbers
    tag frames ~1.8e10, and the inference service took every later frame as late -- nothing
    more came out."""
    import os
    import signal
    import subprocess
    import sys

    from appliance.geometry import Camera, CameraGroup

    K = np.array([[150.0, 0, 64], [0, 150, 64], [0, 0, 1]])
    rig = CameraGroup([Camera(f"cam{i}", K, np.eye(3), np.array([0.3 * i, 0.0, 3.0]), 128, 128) for i in range(2)])
    rig.save(tmp_path / "calibration.json")
    settings = BusSettings(rig="box", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg = tmp_path / "up.toml"
    cfg.write_text(f'mode = "live"\n[bus]\nrig = "box"\nendpoint = "{settings.endpoint}"\n'
                   '[supervisor]\nrestart_backoff_s = 0.1\n'
                   '[services.trigger_box]\nfake = true\nrate_hz = 10.0\nheartbeat_s = 0.2\n'
                   f'[services.inference]\ncalibration = "{tmp_path / "calibration.json"}"\nheartbeat_s = 0.2\n'
                   '[rig]\ngrabber = { source = "fake", width = 128, height = 128, pixel_format = "rgb8", '
                   'fps = 10.0, trigger_box = true, heartbeat_s = 0.2 }\n[[rig.cameras]]\nid = "cam0"\n'
                   '[[rig.cameras]]\nid = "cam1"\n')
    body_key = keys.body_detections("box")
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "up", "--config", str(cfg)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.0)
        with BusProbe(settings, mode="client") as probe:
            box = probe.wait_heartbeat("trigger_box", lambda hb: hb["state"] in ("ready", "running"), timeout=120)
            probe.wait_heartbeat("inference", lambda hb: hb["state"] in ("ready", "running"), timeout=120)
            probe.collect(body_key)
            probe.wait_messages(body_key, 20, timeout=60)
            before = len(probe.received[body_key])
            os.kill(box["pid"], signal.SIGKILL)

            def frames():
                return [decode(m, "body_detections")["frame"] for m in list(probe.received[body_key])]

            last_old = max(frames()[:before])
            probe.wait(lambda: sum(f < last_old for f in frames()[before:]) >= 20, 60,
                       "20 frame sets of the restarted box's numbering")
            hb = probe.wait_heartbeat("inference", lambda hb: hb["trigger_restarts"] >= 1, timeout=30)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    got = frames()
    assert max(got) < 10_000, f"a frame tagged from no pulse: {max(got)}"
    restarted = got[next(i for i in range(before, len(got)) if got[i] < last_old):]
    assert all(b > a for a, b in zip(restarted, restarted[1:]))          # in order in the new numbering
    assert hb["trigger_restarts"] == 1
