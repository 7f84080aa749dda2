"""A fitting service killed -9 under ``appliance up`` comes back with its tracks: each person
keeps the shape estimated over its first frames (and its detector offsets and last pose)
instead of new proportions estimated from other frames (appliance.fitting.persistence, the
service's ``state_file`` in the supervisor's run folder). An unreadable state file is moved
aside and the service starts afresh."""

from __future__ import annotations

import logging
import os
import signal
import time

import numpy as np

from appliance.bus import keys
from appliance.bus.codec import decode, encode
from appliance.bus.convert import calibration_body
from appliance.bus.session import BusSettings, free_local_port
from appliance.service.state_file import resume_state
from appliance.service.testing import BusProbe
from test_always_on import finish, up, wait_ready
from test_frame_numbering import PERIOD_NS, _skeletons, people  # noqa: F401 - the fixture


def test_a_killed_fitting_service_comes_back_with_its_tracks_shapes(tmp_path, people):
    from appliance.fitting.posing import Poser

    rig, model, joints = people
    rng = np.random.default_rng(11)
    tall = joints["tall"].copy()
    tall[:, :, :3] += rng.normal(0, 0.01, tall[:, :, :3].shape)   # a tracker's noise: shapes differ by frames
    settings = BusSettings(rig="fr", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg = tmp_path / "up.toml"
    cfg.write_text(f'mode = "live"\n[bus]\nrig = "fr"\nendpoint = "{settings.endpoint}"\n'
                   '[supervisor]\nrestart_backoff_s = 0.1\n[services.fitting]\nhands = false\nfaces = false\n'
                   'publish_joints = true\nheartbeat_s = 0.2\n')
    smplx_key = keys.smplx(settings.rig)
    t0 = time.time_ns()
    proc = up(cfg)
    try:
        time.sleep(1.0)
        with BusProbe(settings, mode="client") as probe:
            probe.collect(smplx_key)

            def feed(frames):
                probe.put(keys.calibration(settings.rig), encode("calibration", calibration_body(rig)), block=True)
                time.sleep(0.5)
                for k in frames:
                    probe.put(keys.skeletons(settings.rig), _skeletons(k, t0 + k * PERIOD_NS, tall[k], 1), block=True)
                    probe.wait(lambda: any(decode(m, "smplx")["frame"] == k for m in list(probe.received[smplx_key])),
                               30, f"the smplx message of frame {k}")

            pid = wait_ready(probe, ["fitting"], timeout=120)["fitting"]
            feed(range(15))
            os.kill(pid, signal.SIGKILL)
            probe.wait_heartbeat("fitting", lambda hb: hb["pid"] != pid and hb["state"] in ("ready", "running"),
                                 timeout=120)
            feed(range(15, 30))
            hb = probe.wait_heartbeat("fitting", lambda hb: hb["pid"] != pid, timeout=30)
        out = {b["frame"]: b for b in (decode(m, "smplx") for m in probe.received[smplx_key])}
    finally:
        proc.send_signal(signal.SIGINT)
        finish(proc, 60)
    assert hb["resumed_tracks"] == 1
    assert np.array_equal(out[10]["people"][0]["shape"], out[14]["people"][0]["shape"])   # held from frame 10
    # the same shape after the restart: the avatar's proportions do not change
    for k in (15, 29):
        assert np.array_equal(out[k]["people"][0]["shape"], out[14]["people"][0]["shape"]), k
    poser = Poser(model, landmarks="fitting")

    def error_mm(frames):
        return np.mean([1e3 * np.linalg.norm(poser.joints(out[k]["people"][0])[:25] - joints["tall"][k][:, :3],
                                              axis=1).mean() for k in frames])

    # and the fit goes on as well as before it (the noisy skeletons' own error: ~30 mm)
    assert error_mm(range(15, 30)) < 1.2 * error_mm(range(5, 15))


def test_an_unreadable_state_file_is_moved_aside_and_the_service_starts_afresh(tmp_path, caplog):
    path = tmp_path / "fitting.state.npz"
    path.write_bytes(b"not a state file")
    with caplog.at_level(logging.ERROR):
        assert resume_state(path, 30.0, logging.getLogger("test")) is None
    assert not path.exists()
    kept = list(tmp_path.glob("fitting.state.npz.unreadable-*"))
    assert len(kept) == 1 and kept[0].read_bytes() == b"not a state file"
    assert str(path) in caplog.text and "unreadable state file" in caplog.text
    assert resume_state(None, 30.0, logging.getLogger("test")) is None
