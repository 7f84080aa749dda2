"""VMC bridge: packets received by an OSC server on loopback, applied to the T-pose skeleton
they describe, put every joint within 1 cm of the fitted (posed) joints; the bridge service
follows one person and switches when they leave; bad messages do not stop it."""

from __future__ import annotations

import json
import signal
import threading
import time

import numpy as np
import pytest

from _stream_people import smplx_message, stream_people
from appliance.client.vmc import (UNITY_BONES, PersonSelector, PersonToVmc, VmcPose, VmcSender,
                                  unity_forward_kinematics, unity_to_appliance)
from appliance.fitting.stream import ANNY_EXPRESSIONS
from appliance.skeletons.smplx_layout import JOINT_INDEX

JAW = JOINT_INDEX["jaw"]


class OscReceiver:
    """A python-osc UDP server on 127.0.0.1 (free port) collecting VMC frames: one frame per
    /VMC/Ext/T, bones and blendshapes by name."""

    def __init__(self):
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import BlockingOSCUDPServer

        self.frames: list[dict] = []
        self.cur: dict = {}
        self.lock = threading.Lock()
        d = Dispatcher()
        d.map("/VMC/Ext/*", self._on)
        self.server = BlockingOSCUDPServer(("127.0.0.1", 0), d)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def _on(self, address, *args):
        with self.lock:
            if address == "/VMC/Ext/OK":
                self.cur = {"ok": args[0], "bones": {}, "blend": {}}
            elif address == "/VMC/Ext/T":
                self.cur["t"] = args[0]
                if not self.cur["ok"]:
                    self.frames.append(self.cur)
            elif address == "/VMC/Ext/Root/Pos":
                self.cur["root"] = np.array(args[1:8])
            elif address == "/VMC/Ext/Bone/Pos":
                self.cur["bones"][args[0]] = np.array(args[1:8])
            elif address == "/VMC/Ext/Blend/Val":
                self.cur["blend"][args[0]] = args[1]
            elif address == "/VMC/Ext/Blend/Apply":
                self.frames.append(self.cur)

    def wait(self, n: int, timeout: float = 30.0) -> list[dict]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.frames) >= n:
                    return list(self.frames)
            time.sleep(0.02)
        raise AssertionError(f"{len(self.frames)} of {n} VMC frames arrived")

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


def received_joints(frame: dict) -> np.ndarray:
    """(55, 3) appliance-world joints of a received frame: the receiver's FK on its bones."""
    bones = np.stack([frame["bones"][n] for n in UNITY_BONES])
    pose = VmcPose(bones[:, :3], bones[:, 3:], frame["root"][:3], frame["root"][3:])
    return unity_to_appliance(unity_forward_kinematics(pose))


@pytest.fixture(scope="module")
def poser():
    from appliance.fitting.posing import Poser

    return Poser()


def test_received_bones_reproduce_the_fitted_joints_within_1cm(poser):
    people = stream_people(poser.layout, frames=3)
    conv = PersonToVmc(poser)
    with OscReceiver() as rx:
        sender = VmcSender("127.0.0.1", rx.port)
        for i, person in enumerate(people):
            blend = list(zip(ANNY_EXPRESSIONS, np.asarray(person["expression"], float).tolist()))
            sender.send(conv.pose(person), blend, 0.1 * i)
        frames = rx.wait(len(people))
    for person, frame in zip(people, frames):
        assert set(frame["bones"]) == set(UNITY_BONES) and len(UNITY_BONES) == 55
        assert {"LeftThumbDistal", "RightLittleProximal", "LeftIndexIntermediate", "Hips"} <= set(frame["bones"])
        assert frame["blend"]["jawOpen"] == pytest.approx(float(person["expression"][24]), abs=1e-3)
        assert len(frame["blend"]) == 52
        fitted = poser.joints(person)
        err = np.linalg.norm(received_joints(frame) - fitted, axis=1)
        err[JAW] = 0.0  # anny's jaw point moves with the jawOpen blendshape, not with a bone
        assert err.max() < 0.01, f"joint {int(err.argmax())}: {err.max() * 1000:.1f} mm"
    # Unity axes: y up, the person stands (head above the hips)
    b = frames[0]["bones"]
    assert b["Hips"][1] == pytest.approx(float(people[0]["transl"][2]), abs=1e-5)


def test_rest_pose_becomes_a_t_pose_with_level_arms(poser):
    person = stream_people(poser.layout, frames=1)[0]
    conv = PersonToVmc(poser)
    sk = conv.skeleton(person)
    for side in ("left", "right"):
        arm = sk.joints[JOINT_INDEX[f"{side}_wrist"]] - sk.joints[JOINT_INDEX[f"{side}_shoulder"]]
        assert abs(arm[2]) / np.linalg.norm(arm) < 0.05, f"{side} arm not horizontal in the T-pose"
        assert np.sign(arm[0]) == (1 if side == "left" else -1)


def test_selector_follows_one_person_and_switches_when_they_leave():
    def p(i, x):
        return {"id": i, "transl": np.array([x, 0.0, 1.0])}

    sel = PersonSelector(-1, (0.0, 0.0))
    assert sel.pick([p(1, 2.0), p(2, 0.3)])["id"] == 2
    assert sel.pick([p(1, 0.1), p(2, 0.5)])["id"] == 2  # keeps its person while tracked
    assert sel.pick([p(1, 0.1)])["id"] == 1 and sel.switched == 1
    assert sel.pick([]) is None
    assert PersonSelector(5).pick([p(1, 0.0), p(5, 3.0)])["id"] == 5
    assert PersonSelector(5).pick([p(1, 0.0)]) is None


def test_selector_picks_anew_when_the_tracking_epoch_changes():
    def p(i, x):
        return {"id": i, "transl": np.array([x, 0.0, 1.0])}

    sel = PersonSelector(-1, (0.0, 0.0))
    assert sel.pick([p(0, 0.2), p(1, 1.0)], epoch=7)["id"] == 0
    assert sel.pick([p(0, 1.5), p(1, 0.1)], epoch=7)["id"] == 0      # same epoch: keeps track 0
    # the ids started again: track 0 is now someone else; the closest person is taken
    assert sel.pick([p(0, 1.5), p(1, 0.1)], epoch=8)["id"] == 1 and sel.switched == 1
    assert sel.pick([p(0, 0.0), p(1, 0.1)], epoch=8)["id"] == 1


def test_sender_refuses_a_non_loopback_receiver():
    with pytest.raises(ValueError, match="loopback"):
        VmcSender("192.0.2.1", 39539)


def test_bridge_service_drives_the_closest_person_and_switches(tmp_path, poser):
    from appliance.bus import keys
    from appliance.bus.codec import encode
    from appliance.bus.session import BusSettings, free_local_port
    from appliance.service.testing import BusProbe, start_service

    settings = BusSettings(rig="t", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    near = stream_people(poser.layout, frames=2, track_id=3)
    far = stream_people(poser.layout, frames=2, seed=9, track_id=8, offset=(2.0, 1.0))
    with OscReceiver() as rx:
        cfg = {"bus": {"rig": "t", "endpoint": settings.endpoint, "shm": False},
               "services": {"vmc_bridge": {"port": rx.port, "centre": [0.0, 0.0], "heartbeat_s": 0.2,
                                              "queue_size": 16}}}
        cfg_path = tmp_path / "cfg.json"
        cfg_path.write_text(json.dumps(cfg))
        with BusProbe(settings) as probe:
            proc = start_service("vmc_bridge", cfg_path)
            try:
                probe.wait_heartbeat("vmc_bridge", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
                # until the route is up (a loaded machine), empty frames; then the real ones
                k, deadline = 0, time.monotonic() + 30
                while not rx.frames and time.monotonic() < deadline:
                    probe.put(keys.smplx("t"), encode("smplx", smplx_message([], k)))
                    k += 1
                    time.sleep(0.2)
                with rx.lock:
                    rx.frames.clear()
                probe.put(keys.smplx("t"), encode("smplx", smplx_message([far[0], near[0]], k)))
                probe.put(keys.smplx("t"), b"\x01 not a message")
                probe.put(keys.smplx("t"), encode("smplx", smplx_message([far[1]], k + 1)))  # person 3 left
                probe.put(keys.smplx("t"), encode("smplx", smplx_message([], k + 2)))
                frames = rx.wait(3)
                probe.wait_heartbeat("vmc_bridge", lambda hb: hb["rejected"] >= 1, timeout=30)
            finally:
                proc.send_signal(signal.SIGINT)
                _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    for frame, person in ((frames[0], near[0]), (frames[1], far[1])):
        err = np.linalg.norm(received_joints(frame) - poser.joints(person), axis=1)
        err[JAW] = 0.0
        assert err.max() < 0.01
    assert frames[2]["ok"] == 0 and not frames[2]["bones"]


def test_bench_vmc_prints_one_json_object(capsys):
    from appliance.cli import main

    assert main(["bench", "vmc", "--frames", "20", "--people", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["frames"] == 20 and 0 < out["cpu_ms_per_frame_median"] <= out["ms_per_frame_p95"] * 10
    assert out["bundle_bytes"] > 55 * 40  # 55 bones of 7 floats each at least


def test_a_restarted_bridge_follows_the_person_it_followed(tmp_path, poser):
    """The bridge follows track 8 (alone at first, 2 m off the centre); track 3 then comes to the
    centre. Killed -9 and started again, it goes on with track 8, not the one closest to the
    centre (with ``state_file = "none"`` it takes track 3)."""
    import os

    from appliance.bus import keys
    from appliance.bus.codec import encode
    from appliance.bus.session import BusSettings, free_local_port
    from appliance.service.testing import BusProbe, start_service

    settings = BusSettings(rig="t", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    near = stream_people(poser.layout, frames=1, track_id=3)[0]
    far = stream_people(poser.layout, frames=1, seed=9, track_id=8, offset=(2.0, 1.0))[0]

    def followed(rx, probe, people, k) -> int:
        """Send frames of ``people`` until one arrives; which of near / far it drove."""
        with rx.lock:
            rx.frames.clear()
        deadline = time.monotonic() + 30
        while not rx.frames and time.monotonic() < deadline:
            probe.put(keys.smplx("t"), encode("smplx", dict(smplx_message(people, k), epoch=5)))
            k += 1
            time.sleep(0.2)
        got = received_joints(rx.wait(1)[-1])
        return min((3, 8), key=lambda i: np.abs(got - poser.joints(near if i == 3 else far)).max())

    results = {}
    for state in (str(tmp_path / "bridge.npz"), "none"):
        with OscReceiver() as rx:
            cfg = {"mode": "live", "bus": {"rig": "t", "endpoint": settings.endpoint, "shm": False},
                   "services": {"vmc_bridge": {"port": rx.port, "centre": [0.0, 0.0], "heartbeat_s": 0.2,
                                                  "state_file": state, "state_every_s": 0.0}}}
            cfg_path = tmp_path / "cfg.json"
            cfg_path.write_text(json.dumps(cfg))
            with BusProbe(settings) as probe:
                proc = start_service("vmc_bridge", cfg_path)
                try:
                    hb = probe.wait_heartbeat("vmc_bridge", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
                    assert followed(rx, probe, [far], 0) == 8
                    assert followed(rx, probe, [far, near], 100) == 8      # keeps its person
                    os.kill(hb["pid"], signal.SIGKILL)
                    proc.communicate(timeout=30)
                    proc = start_service("vmc_bridge", cfg_path)
                    probe.wait_heartbeat("vmc_bridge", lambda h: h["pid"] != hb["pid"], timeout=60)
                    results[state] = followed(rx, probe, [far, near], 200)
                finally:
                    proc.send_signal(signal.SIGINT)
                    proc.communicate(timeout=30)
    assert results == {str(tmp_path / "bridge.npz"): 8, "none": 3}


def test_bridge_smoothing_steadies_the_followed_person(poser):
    """``smoothing = true``: the person sent is the One Euro-filtered one (a jump of the root
    lags), off by default (sent as fitted)."""
    from appliance.client.vmc import PersonToVmc
    from services.vmc_bridge import VmcBridge

    class Sent:
        def __init__(self):
            self.poses = []

        def send(self, pose, blend, t_s):
            self.poses.append(pose)

    person = stream_people(poser.layout, frames=1, track_id=1)[0]
    jumped = dict(person, transl=(person["transl"] + np.float32(0.5)).astype(np.float32))
    roots = {}
    for smoothing in (False, True):
        svc = VmcBridge({"bus": {"rig": "t"}, "services": {"vmc_bridge": {"smoothing": smoothing}}}, "vmc_bridge")
        svc.sender, svc.converter = Sent(), PersonToVmc(poser)
        for k, p in enumerate((person, jumped)):
            svc._on_smplx(dict(smplx_message([p], k), timestamp_ns=k * 33_333_333), "smplx")
        roots[smoothing] = [np.asarray(pose.bone_pos[UNITY_BONES.index("Hips")]) for pose in svc.sender.poses]
    jump = np.linalg.norm(roots[False][1] - roots[False][0])
    assert 0.4 < jump < 1.0                                                  # as fitted
    assert np.linalg.norm(roots[True][1] - roots[True][0]) < 0.9 * jump        # smoothed: it lags
    assert np.allclose(roots[True][0], roots[False][0])                        # the first frame as is
