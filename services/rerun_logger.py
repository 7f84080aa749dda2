"""Rerun logger: the rig, camera frames, each view's 2D detections and the 3D skeletons, on a
``frame`` timeline (the trigger numbers) and a ``capture_time`` timeline (the messages' capture
times: wall clock, for scrubbing a long recording), in a recording that opens with a readable layout.

Uses appliance.viz.rerun_log (entity layout and layout documented there): a large 3D view
above a strip of camera views; cameras as posed pinholes showing their frames; BODY25
candidates as points (coloured per person once associated); each tracked skeleton in 3D and
reprojected into every view, labelled "person N"; joint names on hover; the fitted bodies
(smplx stream) as meshes.

Inputs:
    mocap/<rig>/calibration           calibration (logged once, static; sends the layout)
    mocap/<rig>/cam/*/frame           camera_frame (if log_images): every image_every-th frame
                                      set, JPEG, on the frame timeline at its trigger ``seq``
                                      (the detections' ``frame``); blank (uniform) frames are
                                      skipped. Read on a second bus session into a bounded
                                      queue (image_queue, image_wait_s): frames the encoder
                                      cannot take are dropped and counted, nothing else waits.
    mocap/<rig>/detections/body       body_detections (if log_detections)
    mocap/<rig>/skeletons             skeletons (with ``assignment``: 2D candidates coloured per person)
    mocap/<rig>/hands, .../faces      hand_associations, face_associations (if log_parts): boxes
                                      and keypoints per view, coloured per track
    mocap/<rig>/smplx                 smplx (if log_meshes): every mesh_every-th frame, each
                                      person posed with its parameters (appliance.fitting.posing)
                                      and logged as a mesh, decimated (mesh_decimate_m); anny is
                                      built at start-up when the config runs a fitting service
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
    log_images = true                   log the camera frames (JPEG; blank, uniform frames are
                                        skipped)
    image_every = 1                     log the frames of every N-th frame set [>= 1]
    image_quality = 75                  JPEG quality of the logged frames [1..100]
    image_idle_s = 3.0                  at the end of a finite run (eos_from), wait for the camera
                                        frames still arriving until each camera's end_of_stream
                                        count is reached or none came for this long [>= 0.0]
    image_queue = 12                    camera frames waiting for the JPEG encoder, at most [>= 1]
    image_wait_s = 0.1                  how long a camera frame may wait for room in that queue
                                        before it is dropped (counted) [>= 0.0]
    log_meshes = true                   log the fitted bodies of the smplx stream as meshes
    mesh_every = 2                      log the meshes of every N-th smplx frame (they stay shown in
                                        between) [>= 1]
    mesh_decimate_m = 0.02              vertex-clustering cell of the logged meshes, metres (0: full
                                        meshes; 0.02 keeps about 3400 of anny's 13718 vertices) [>=
                                        0.0]
    smplx_path = ""                     the SMPLX_*.npz to pose smplx-backend streams with ("":
                                        their meshes are not logged)
    blueprint = true                    send the layout (a 3D view over a strip of camera views)
                                        with the recording
    fps = 30.0                          playback rate the layout sets for the frame timeline [>=
                                        1.0]
    on_start = "replace"                what a start does with an existing file: "replace" it and
                                        its segments (a restart of this service within the same
                                        `appliance up` run continues it), or "append" to it always
                                        [one of "replace", "append"]
    segment_mb = 0.0                    close the file as a numbered segment <stem>.<NNNNNN><suffix>
                                        once it passes this size and start a new one under the same
                                        name (0: one file) [>= 0.0]
    keep_mb = 0.0                       delete the oldest segments while the file and its segments
                                        pass this size (0: keep all) [>= 0.0]
    min_free_mb = 500.0                 write nothing while the disk holding the file has less free
                                        space than this (counted as dropped_disk; goes on once there
                                        is room) [>= 0.0]
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from pathlib import Path

from appliance.bus import frame_ring, keys
from appliance.bus.codec import MessageError, decode
from appliance.bus.convert import cameras_from_body, detections_from_body
from appliance.errors import ConfigError
from appliance.service.base import Service, main
from appliance.service.config import Setting
from appliance.service.output_files import OUTPUT_SETTINGS, GrowingFile, run_marker
from appliance.viz.rerun_log import face_parts, hand_parts


class RerunLogger(Service):
    """Log calibration, detections and skeletons to rerun (file or viewer)."""

    WARM_UP_KERNELS = ("appliance.geometry.camera",)  # projects through the lens model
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
        Setting("log_images", True, "log the camera frames (JPEG; blank, uniform frames are skipped)"),
        Setting("image_every", 1, "log the frames of every N-th frame set", min=1),
        Setting("image_quality", 75, "JPEG quality of the logged frames", min=1, max=100),
        Setting("image_idle_s", 3.0, "at the end of a finite run (eos_from), wait for the camera frames "
                "still arriving until each camera's end_of_stream count is reached or none came for this long",
                min=0.0),
        Setting("image_queue", 12, "camera frames waiting for the JPEG encoder, at most", min=1),
        Setting("image_wait_s", 0.1, "how long a camera frame may wait for room in that queue before it is "
                "dropped (counted)", min=0.0),
        Setting("log_meshes", True, "log the fitted bodies of the smplx stream as meshes"),
        Setting("mesh_every", 2, "log the meshes of every N-th smplx frame (they stay shown in between)", min=1),
        Setting("mesh_decimate_m", 0.02, "vertex-clustering cell of the logged meshes, metres (0: full meshes; "
                "0.02 keeps about 3400 of anny's 13718 vertices)", min=0.0),
        Setting("smplx_path", "", "the SMPLX_*.npz to pose smplx-backend streams with (\"\": their meshes "
                "are not logged)"),
        Setting("blueprint", True, "send the layout (a 3D view over a strip of camera views) with the recording"),
        Setting("fps", 30.0, "playback rate the layout sets for the frame timeline", min=1.0),
        *OUTPUT_SETTINGS,
    )

    @classmethod
    def check_settings(cls, table, where):
        if not (table["rrd"] or table["spawn"] or table["connect"]):
            raise ConfigError(f"[{where}]: set rrd, connect or spawn = true")

    def configure(self, s):
        self.rrd = s.get("rrd", "", str)
        self.spawn = s.get("spawn", False, bool)
        # the rrd file's restarts, segments and disk bounds (None: no file)
        self.output = GrowingFile(self.section, self.rrd, s, self.log) if self.rrd else None
        self.connect = s.get("connect", "", str)
        self.log_detections = s.get("log_detections", True, bool)
        self.log_parts = s.get("log_parts", True, bool)
        self.application_id = s.get("application_id", "mocap_appliance", str)
        self.log_images = s.get("log_images")
        self.image_every = s.get("image_every")
        self.image_quality = s.get("image_quality")
        self.blueprint = s.get("blueprint")
        self.log_meshes = s.get("log_meshes")
        self.mesh_every = s.get("mesh_every")
        self.mesh_decimate_m = s.get("mesh_decimate_m")
        self.smplx_path = s.get("smplx_path")
        self._posers: dict = {}
        self.meshes_logged = 0
        self.fps = s.get("fps")
        self.images_logged = 0
        self.images_blank = 0
        self._image_sub = None
        self._image_thread = None
        self._image_queue = None
        self.images_dropped = 0
        self.image_queue = s.get("image_queue")
        self.image_wait_s = s.get("image_wait_s")
        self.image_idle_s = s.get("image_idle_s")
        self._image_arrived: dict[str, int] = {}   # camera frame key -> frames arrived
        self._image_expected: dict[str, int] = {}  # camera frame key -> frames its end_of_stream announced
        self._image_last_t = 0.0
        self._drain_since = None
        if not (self.rrd or self.spawn or self.connect):
            raise ConfigError(f"[services.{self.section}]: set rrd, connect or spawn = true")
        self.viz = None
        self._rig_logged = None
        self._recent: dict[int, tuple] = {}  # frame -> ([(camera, ViewDetections)], t_ns) awaiting skeletons
        self._expect_assignment = False  # set once skeletons carry an assignment
        self.max_pending_frames = s.get("max_pending_frames", 30, int)

    def prepare(self):
        """With meshes on and a fitting service in the config that fits anny (the default body
        model), build the body model now: on the first smplx message it stalls the logger's
        stream for seconds (torch, anny)."""
        if not self.log_meshes:
            return
        services = self.config.get("services", {}) or {}
        fits = any((sec or {}).get("module", name) == "fitting" for name, sec in services.items())
        if fits and (self.config.get("fitting", {}) or {}).get("body_model", "anny") == "anny":
            self._poser("anny")

    def setup(self):
        from appliance.viz.rerun_log import RerunLog

        rrd, recording_id = None, None
        if self.rrd:
            Path(self.rrd).parent.mkdir(parents=True, exist_ok=True)
            rrd, recording_id = self._rrd_file(Path(self.rrd))
        self.viz = RerunLog(self.application_id, rrd_path=rrd, spawn=self.spawn,
                            connect_url=self.connect or None, blueprint=self.blueprint, fps=self.fps,
                            recording_id=recording_id)
        rig = self.rig
        self.subscribe(keys.calibration(rig), "calibration", self.on_calibration, lossless=True)
        if self.log_images:
            # Not through the service queue: a raw frame is megabytes. The frames come on a bus
            # session of their own into a small queue that one thread encodes (JPEG) and logs;
            # when it is full the bus thread waits up to image_wait_s, then drops the frame
            # (counted). So a slow encoder slows the grabbers a little in replay, and never
            # holds back the skeletons or grows memory.
            from appliance.bus.session import open_session

            self._image_queue = queue.Queue(maxsize=self.image_queue)
            self._image_thread = threading.Thread(target=self._image_worker, name="images", daemon=True)
            self._image_thread.start()
            self._image_session = open_session(self.bus, self.session_mode)
            self._image_sub = self._image_session.declare_subscriber(keys.camera_frames(rig), self._on_image_sample)
        if self.log_detections:
            self.subscribe(keys.body_detections(rig), "body_detections", self.on_detections)
        self.subscribe(keys.skeletons(rig), "skeletons", self.on_skeletons)
        if self.log_parts:
            self.subscribe(keys.hand_associations(rig), "hand_associations", self.on_hands)
            self.subscribe(keys.face_associations(rig), "face_associations", self.on_faces)
        if self.log_meshes:
            self.subscribe(keys.smplx(rig), "smplx", self.on_smplx)

    def _rrd_file(self, path):
        """``(file, recording id)`` this process writes: always ``path``. At a fresh start with a
        new recording id; when it continues the run's recording (a restart: an .rrd cannot be
        reopened), the earlier process's file is closed as a segment first and the recording's
        id is kept, so `rerun <stem>*.rrd` opens the segments as one recording."""
        marker = run_marker(self.section, path)
        id_file = marker.with_name(marker.name + ".recording_id") if marker is not None else None
        if not self.output.start():
            return str(path), self._keep_id(id_file)
        seg = self.output.rotate()
        rid = id_file.read_text().strip() if id_file is not None and id_file.exists() else None
        self.log.info("continuing the recording of %s (the earlier file is %s)", path, seg.name if seg else "gone")
        return str(path), rid or self._keep_id(id_file)

    @staticmethod
    def _keep_id(id_file) -> str:
        """A new recording id, kept in ``id_file`` (the run folder) for a restarted logger."""
        import uuid

        rid = str(uuid.uuid4())
        if id_file is not None:
            try:
                id_file.write_text(rid)
            except OSError:
                pass
        return rid

    def on_calibration(self, body, key):
        names = [c["name"] for c in body["cameras"]]
        if names == self._rig_logged:
            return
        self.viz.log_rig(cameras_from_body(body))
        self._rig_logged = names

    # -- camera frames (their own session and thread) ----------------------------------------
    def _on_image_sample(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            # a live frame waits in its ring only a few frames: copy it out now
            data = frame_ring.resolve(sample.payload.to_bytes())
        except frame_ring.StaleFrame:
            self.images_dropped += 1
            self._image_seen(key)
            return
        except MessageError as exc:
            self.rejected += 1
            self.last_error = f"rejected on {key}: {exc}"
            if self.rejected <= 10:
                self.log.warning("rejected camera frame on %s: %s", key, exc)
            return
        try:
            self._image_queue.put((key, data), timeout=self.image_wait_s)
        except queue.Full:
            self.images_dropped += 1
            self._image_seen(key)
            if self.images_dropped in (1, 10, 100) or self.images_dropped % 1000 == 0:
                self.log.warning("%d camera frame(s) not logged: the JPEG encoder is behind", self.images_dropped)

    def _image_seen(self, key: str) -> None:
        self._image_arrived[key] = self._image_arrived.get(key, 0) + 1
        self._image_last_t = time.monotonic()

    def _image_worker(self) -> None:
        while True:
            item = self._image_queue.get()
            if item is None:
                return
            key, data = item
            try:
                body = decode(data, "camera_frame")
            except MessageError as exc:
                self.rejected += 1
                self.last_error = f"rejected on {key}: {exc}"
                if self.rejected <= 10:
                    self.log.warning("rejected camera frame on %s: %s", key, exc)
            else:
                try:
                    self.on_image(body, key)
                except Exception as exc:  # noqa: BLE001 - a service never dies from one message
                    self.record_error(f"camera frame on {key}", exc)
            self._image_seen(key)

    def on_image(self, body, key):
        """Log one camera frame (JPEG) at its trigger ``seq`` (every image_every-th)."""
        from appliance.capture.transport import jpeg_encode

        seq = int(body["seq"])
        if seq % self.image_every or not self._room():
            return
        image = body["image"]
        if body["encoding"] == "jpeg":
            data = image
        elif image.size and image.min() == image.max():  # a placeholder frame (no images)
            self.images_blank += 1
            return
        else:
            data = jpeg_encode(image, body["encoding"], self.image_quality)
        self.viz.set_frame(seq, body["t_trigger_ns"])
        self.viz.log_image(body["camera"], data)
        self.images_logged += 1

    def on_end_of_stream(self, body):
        stream = body["stream"]
        if self.log_images and "/cam/" in stream and stream.endswith("/frame"):
            self._image_expected[stream] = int(body["frames"])

    def on_streams_ended(self):
        """The other streams ended: wait for the camera frames still on their way (the slow
        part: encoding) -- every announced frame arrived, or none for image_idle_s."""
        self._drain_since = time.monotonic()

    def tick(self) -> bool:
        if self._drain_since is None:
            return False
        done = all(self._image_arrived.get(k, 0) >= n for k, n in self._image_expected.items())
        idle = (time.monotonic() - max(self._image_last_t, self._drain_since) > self.image_idle_s
                and self._image_queue is not None and self._image_queue.empty())
        if not self._image_arrived or (done and self._image_expected) or idle:
            self.stop(0)
        return False

    # -- detections, skeletons, hands and faces -----------------------------------------------
    def _room(self) -> bool:
        """False while the rrd's disk is short of min_free_mb (nothing is logged; counted)."""
        return self.output is None or self.output.writable()

    def _next_segment(self) -> None:
        """Close the rrd as a segment once it passes segment_mb; go on in a new file."""
        try:
            size = Path(self.rrd).stat().st_size
        except OSError:
            return
        if self.output.due(size):
            self.viz.flush()
            self.output.rotate()
            self.viz.new_file(self.rrd)

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        if self.output is not None:
            body["output"] = self.output.status()
        return body

    def on_detections(self, body, key):
        if not self._room():
            return
        views = [(view["camera"], det) for view, det in zip(body["views"], detections_from_body(body))]
        if not self._expect_assignment:
            self._log_views(body["frame"], (views, body["timestamp_ns"]), None)
            return
        # wait for the frame's skeletons (their assignment colours the candidates per person)
        self._recent[body["frame"]] = (views, body["timestamp_ns"])
        while len(self._recent) > self.max_pending_frames:
            old = next(iter(self._recent))
            self._log_views(old, self._recent.pop(old), None)

    def _log_views(self, frame, views_at, assignment) -> None:
        """Log a frame's detections (``views_at``: (views, capture time ns))."""
        views, t_ns = views_at
        self.viz.set_frame(frame, t_ns)
        if assignment is not None and len(assignment) != len(views):
            self.log.warning("frame %s: assignment for %d views, detections have %d", frame, len(assignment), len(views))
            assignment = None
        for i, (camera, det) in enumerate(views):
            self.viz.log_detections(camera, det, None if assignment is None else assignment[i])

    def on_skeletons(self, body, key):
        if not self._room():
            return
        if self.output is not None:
            self._next_segment()
        frame = body["frame"]
        if "assignment" in body and self.log_detections:
            self._expect_assignment = True
        views = self._recent.pop(frame, None)
        if views is not None:
            # the same capture time: the same frame (a number reused after the trigger
            # numbering started over is another frame, whose assignment is not these candidates')
            same = views[1] == body["timestamp_ns"]
            self._log_views(frame, views, body.get("assignment") if same else None)
        self.viz.set_frame(frame, body["timestamp_ns"])
        self.viz.log_skeletons([(p["id"], p["joints"]) for p in body["people"]])
        self._count_out()

    def on_hands(self, body, key):
        if not self._room():
            return
        self._log_parts("hands", body, hand_parts(body))

    def on_faces(self, body, key):
        if not self._room():
            return
        self._log_parts("faces", body, face_parts(body))

    def on_smplx(self, body, key):
        """Every mesh_every-th frame: each person posed with the stream's parameters
        (appliance.fitting.posing.Poser, what a client does), logged as a mesh."""
        frame = int(body["frame"])
        if frame % self.mesh_every or not self._room():
            return
        poser = self._poser(body["backend"])
        if poser is None:
            return
        self.viz.set_frame(frame, body["timestamp_ns"])
        self.meshes_logged += self.viz.log_posed_people(poser, body["people"], self.mesh_decimate_m)

    def _poser(self, backend: str):
        """The Poser of a stream backend (built once); None (warned once) when it cannot be."""
        if backend in self._posers:
            return self._posers[backend]
        from appliance.fitting.posing import Poser

        poser = None
        if backend == "anny":
            poser = Poser()
        elif backend == "smplx" and self.smplx_path:
            from appliance.bodymodels.smplx_model import load_body_model

            poser = Poser(load_body_model({"body_model": "smplx", "smplx_path": self.smplx_path},
                                          where=f"services.{self.section}"))
        else:
            self.log.warning("smplx stream of backend %r: no meshes logged (%s)", backend,
                             "set smplx_path" if backend == "smplx" else "unknown backend")
        self._posers[backend] = poser
        return poser

    def _log_parts(self, kind: str, body: dict, parts: list) -> None:
        cameras = self._rig_logged or sorted({p[1] for p in parts})
        self.viz.set_frame(body["frame"], body["timestamp_ns"])
        self.viz.log_parts(kind, cameras, parts)

    def teardown(self):
        if self._image_sub is not None:
            self._image_sub.undeclare()
            self._image_session.close()
        if self._image_thread is not None:
            self._image_queue.put(None)  # after the frames still queued
            self._image_thread.join(timeout=30.0)
            self.log.info("camera frames: %d arrived, %d logged, %d blank ones skipped, %d dropped, %d announced",
                          sum(self._image_arrived.values()), self.images_logged, self.images_blank,
                          self.images_dropped, sum(self._image_expected.values()))
        if self.viz is not None:
            for frame in list(self._recent):
                self._log_views(frame, self._recent.pop(frame), None)
            self.viz.close()


if __name__ == "__main__":
    sys.exit(main(RerunLogger))
