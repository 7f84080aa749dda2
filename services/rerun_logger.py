"""Rerun logger: the rig, each view's 2D detections and the 3D skeletons, on a ``frame`` timeline.

Uses appliance.viz.rerun_log (entity layout documented there): cameras as posed pinholes,
BODY25 candidates in image space per camera, skeletons coloured per track id.

Inputs:
    mocap/<rig>/calibration           calibration (logged once, static)
    mocap/<rig>/detections/body       body_detections (if log_detections)
    mocap/<rig>/skeletons             skeletons (with ``assignment``: 2D candidates coloured per person)
    mocap/<rig>/hands, .../faces      hand_associations, face_associations (if log_parts): boxes
                                      and keypoints per view, coloured per track
    mocap/<rig>/control/eos           with eos_from = [...]: flush and exit 0 at the end
Outputs: an .rrd file or a viewer (and the heartbeat).
Settings ([services.rerun_logger]):
    rrd = ""                            write this .rrd file ("" = no file)
    spawn = false                       open a local viewer (needs a display) when rrd and connect
                                        are empty
    connect = ""                        stream to a running viewer, e.g.
                                        "rerun+http://127.0.0.1:9876/proxy"
    log_detections = true               log the 2D detections (once skeletons carry the
                                        association's assignment, each frame's candidates are logged
                                        with its skeletons, coloured per person; frames without
                                        skeletons plainly)
    log_parts = true                    log the bootstrapping's hand and face boxes
    max_pending_frames = 30             detection frames kept waiting for their skeletons [>= 1]
    application_id = "mocap_appliance"  rerun application id
"""

from __future__ import annotations

import sys

from appliance.bus import keys
from appliance.bus.convert import cameras_from_body, detections_from_body
from appliance.errors import ConfigError
from appliance.service.base import Service, main
from appliance.service.config import Setting


class RerunLogger(Service):
    """Log calibration, detections and skeletons to rerun (file or viewer)."""

    SETTINGS = (
        Setting("rrd", "", 'write this .rrd file ("" = no file)'),
        Setting("spawn", False, "open a local viewer (needs a display) when rrd and connect are empty"),
        Setting("connect", "", 'stream to a running viewer, e.g. "rerun+http://127.0.0.1:9876/proxy"'),
        Setting("log_detections", True, "log the 2D detections (once skeletons carry the association's "
                "assignment, each frame's candidates are logged with its skeletons, coloured per person; "
                "frames without skeletons plainly)"),
        Setting("log_parts", True, "log the bootstrapping's hand and face boxes"),
        Setting("max_pending_frames", 30, "detection frames kept waiting for their skeletons", min=1),
        Setting("application_id", "mocap_appliance", "rerun application id"),
    )

    @classmethod
    def check_settings(cls, table, where):
        if not (table["rrd"] or table["spawn"] or table["connect"]):
            raise ConfigError(f"[{where}]: set rrd, connect or spawn = true")

    def configure(self, s):
        self.rrd = s.get("rrd", "", str)
        self.spawn = s.get("spawn", False, bool)
        self.connect = s.get("connect", "", str)
        self.log_detections = s.get("log_detections", True, bool)
        self.log_parts = s.get("log_parts", True, bool)
        self.application_id = s.get("application_id", "mocap_appliance", str)
        if not (self.rrd or self.spawn or self.connect):
            raise ConfigError(f"[services.{self.section}]: set rrd, connect or spawn = true")
        self.viz = None
        self._rig_logged = None
        self._recent: dict[int, list] = {}  # frame -> [(camera, ViewDetections)] awaiting skeletons
        self._expect_assignment = False  # set once skeletons carry an assignment
        self.max_pending_frames = s.get("max_pending_frames", 30, int)

    def setup(self):
        from pathlib import Path

        from appliance.viz.rerun_log import RerunLog

        if self.rrd:
            Path(self.rrd).parent.mkdir(parents=True, exist_ok=True)
        self.viz = RerunLog(self.application_id, rrd_path=self.rrd or None, spawn=self.spawn, connect_url=self.connect or None)
        rig = self.rig
        self.subscribe(keys.calibration(rig), "calibration", self.on_calibration, lossless=True)
        if self.log_detections:
            self.subscribe(keys.body_detections(rig), "body_detections", self.on_detections)
        self.subscribe(keys.skeletons(rig), "skeletons", self.on_skeletons)
        if self.log_parts:
            self.subscribe(keys.hand_associations(rig), "hand_associations", self.on_hands)
            self.subscribe(keys.face_associations(rig), "face_associations", self.on_faces)

    def on_calibration(self, body, key):
        names = [c["name"] for c in body["cameras"]]
        if names == self._rig_logged:
            return
        self.viz.log_rig(cameras_from_body(body))
        self._rig_logged = names

    def on_detections(self, body, key):
        views = [(view["camera"], det) for view, det in zip(body["views"], detections_from_body(body))]
        if not self._expect_assignment:
            self._log_views(body["frame"], views, None)
            return
        # wait for the frame's skeletons (their assignment colours the candidates per person)
        self._recent[body["frame"]] = views
        while len(self._recent) > self.max_pending_frames:
            old = next(iter(self._recent))
            self._log_views(old, self._recent.pop(old), None)

    def _log_views(self, frame, views, assignment) -> None:
        self.viz.set_frame(frame)
        if assignment is not None and len(assignment) != len(views):
            self.log.warning("frame %s: assignment for %d views, detections have %d", frame, len(assignment), len(views))
            assignment = None
        for i, (camera, det) in enumerate(views):
            self.viz.log_detections(camera, det, None if assignment is None else assignment[i])

    def on_skeletons(self, body, key):
        frame = body["frame"]
        if "assignment" in body and self.log_detections:
            self._expect_assignment = True
        views = self._recent.pop(frame, None)
        if views is not None:
            self._log_views(frame, views, body.get("assignment"))
        self.viz.set_frame(frame)
        self.viz.log_skeletons([(p["id"], p["joints"]) for p in body["people"]])
        self.msgs_out += 1

    def on_hands(self, body, key):
        parts = [(h["id"], v["camera"], f"{h['id']} {h['side'][0].upper()} {v['zeta'] + v['xi']:.2f}", v["box"],
                  v["keypoints"]) for h in body["hands"] for v in h["views"]]
        self._log_parts("hands", body, parts)

    def on_faces(self, body, key):
        parts = [(f["id"], v["camera"], str(f["id"]), v["box"], v["keypoints"]) for f in body["faces"] for v in f["views"]]
        self._log_parts("faces", body, parts)

    def _log_parts(self, kind: str, body: dict, parts: list) -> None:
        cameras = self._rig_logged or sorted({p[1] for p in parts})
        self.viz.set_frame(body["frame"])
        self.viz.log_parts(kind, cameras, parts)

    def teardown(self):
        if self.viz is not None:
            for frame in list(self._recent):
                self._log_views(frame, self._recent.pop(frame), None)
            self.viz.close()


if __name__ == "__main__":
    sys.exit(main(RerunLogger))
