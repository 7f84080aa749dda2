"""Identity survives restarts: a restarted association resumes its tracks from the saved state
(same ids, same epoch) and never hands an id to another person; a fresh start is a new epoch."""

from __future__ import annotations

import time

import numpy as np

from _synthetic_scene import make_rig, person_pose, render_detections
from appliance.bus.convert import body_detections_body, calibration_body
from services.association import AssociationService


class _Pub:
    def __init__(self, key="k"):
        self.key, self.bodies = key, []

    def put(self, body):
        self.bodies.append(body)


def service(tmp_path, **settings):
    cfg = {"bus": {"rig": "id"}, "services": {"association": {"state_file": str(tmp_path / "assoc.npz"),
                                                              "state_every_s": 0.0, **settings}}}
    svc = AssociationService(cfg, "association")
    svc.pub_skel, svc.pub_eos = _Pub(), _Pub()
    svc._load_resume()  # what setup() does as the process goes on the bus
    return svc


def frames(cams, start, n, people=((-0.8, 0.0), (0.8, 0.3))):
    rng = np.random.default_rng(start)
    for f in range(start, start + n):
        views = render_detections(cams, [person_pose(xy, 0.02 * f) for xy in people], rng)[0]
        yield body_detections_body(f, views, cams.names, 1_000_000 + f)


def run(svc, cams, start, n, **kw):
    svc.on_calibration(calibration_body(cams), "calib")
    for body in frames(cams, start, n, **kw):
        svc.on_detections(body, "det")
    return svc.pub_skel.bodies


def ids(bodies):
    return [sorted(p["id"] for p in b["people"]) for b in bodies]


def test_a_restarted_association_resumes_its_tracks_and_epoch(tmp_path):
    cams = make_rig(4)
    first = run(service(tmp_path), cams, 0, 12)
    assert ids(first)[-1] and len(ids(first)[-1]) == 2
    second = run(service(tmp_path), cams, 12, 6)  # a new process: same state file
    assert ids(second)[0] == ids(first)[-1]        # the same people keep their ids
    assert {b["epoch"] for b in second} == {first[0]["epoch"]}


def test_a_warm_standby_resumes_the_state_saved_after_it_started(tmp_path):
    cams = make_rig(4)
    cfg = {"bus": {"rig": "id"}, "services": {"association": {"state_file": str(tmp_path / "assoc.npz"),
                                                              "state_every_s": 0.0}}}
    spare = AssociationService(cfg, "association")  # started (prepared) before any state exists
    spare.pub_skel, spare.pub_eos = _Pub(), _Pub()
    first = run(service(tmp_path), cams, 0, 12)
    spare._load_resume()  # promoted: it goes on the bus now
    second = run(spare, cams, 12, 6)
    assert ids(second)[0] == ids(first)[-1]
    assert {b["epoch"] for b in second} == {first[0]["epoch"]}


def test_ids_are_never_reused_after_a_restart_even_for_new_people(tmp_path):
    cams = make_rig(4)
    first = run(service(tmp_path), cams, 0, 10, people=((-0.8, 0.0),))
    used = {i for frame in ids(first) for i in frame}
    # the person left; someone else appears elsewhere after the restart
    second = run(service(tmp_path), cams, 10, 10, people=((1.2, -1.0),))
    new = {i for frame in ids(second) for i in frame}
    assert new and not (new & used)


def test_a_fresh_start_or_an_old_state_is_a_new_epoch(tmp_path):
    cams = make_rig(4)
    a = run(service(tmp_path), cams, 0, 5)
    b = run(service(tmp_path, state_max_age_s=0.0), cams, 5, 3)
    c = run(service(tmp_path, state_file="none"), cams, 8, 3)
    assert a[0]["epoch"] != b[0]["epoch"] and c[0]["epoch"] not in (a[0]["epoch"], b[0]["epoch"])


def test_a_recalibration_keeps_the_tracks(tmp_path):
    cams = make_rig(4)
    svc = service(tmp_path)
    before = run(svc, cams, 0, 10)
    moved = calibration_body(cams)
    for c in moved["cameras"]:
        c["t"] = np.asarray(c["t"]) + 1e-4
    svc.on_calibration(moved, "calib")
    for body in frames(cams, 10, 3):
        svc.on_detections(body, "det")
    assert ids(svc.pub_skel.bodies)[-1] == ids(before)[-1]


def test_an_unreadable_state_file_does_not_stop_the_association(tmp_path):
    """A state file that cannot be read (a disk fault, another program's file): the service
    logs it, keeps it aside and starts a new epoch. Before, it exited with a data error, which
    `appliance up` does not restart: the whole appliance stopped."""
    from appliance.bus.session import BusSettings, free_local_port
    from appliance.service.testing import BusProbe, start_service

    state = tmp_path / "assoc.npz"
    state.write_bytes(b"\x00" * 64)
    settings = BusSettings(rig="id", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    cfg = tmp_path / "assoc.toml"
    cfg.write_text(f'mode = "live"\n[bus]\nrig = "id"\nendpoint = "{settings.endpoint}"\n'
                   f'[services.association]\nstate_file = "{state}"\nheartbeat_s = 0.2\n')
    with BusProbe(settings) as probe:
        proc = start_service("association", cfg)
        try:
            probe.wait_heartbeat("association", lambda hb: hb["state"] in ("ready", "running"), timeout=60)
            assert proc.poll() is None
        finally:
            proc.terminate()
            _, err = proc.communicate(timeout=30)
    assert f"{state}: unreadable state file" in err and "starting afresh" in err
    assert [p.read_bytes() for p in tmp_path.glob("assoc.npz.unreadable-*")] == [b"\x00" * 64]
