"""Fitting: tracked skeletons + associated hands and faces in, SMPL-X-layout parameters out.

Thin wrapper of the library's two-stage fitter (appliance.fitting.TotalFitter): for every
frame it gathers the frame's ``skeletons``, ``hand_associations`` and ``face_associations``,
fits every tracked person (stage 1 from the 3D skeleton and the hand pose regression, stage 2
with the 2D hand keypoints and face landmarks of every view) and publishes one ``smplx``
message with every person (docs/smplx_stream.md).

Inputs:
    mocap/<rig>/calibration           calibration (subscription; at start-up also queried)
    mocap/<rig>/skeletons             skeletons (BODY25, metres, track ids)
    mocap/<rig>/hands                 hand_associations (with hands = true)
    mocap/<rig>/faces                 face_associations (with faces = true)
    mocap/<rig>/control/eos           end_of_stream of the inputs -> forwarded for smplx
Outputs:
    mocap/<rig>/smplx                 smplx: per person transl, global_orient, body_pose,
                                      jaw/eye poses, hand poses, shape, expression, confidence;
                                      the skeletons' tracking ``epoch``
    mocap/<rig>/control/eos           end_of_stream (stream = smplx key)
Settings ([services.fitting]):
    hands = true            wait for the frame's hand_associations (false: body and face only; hands
                            are then not fitted)
    faces = true            wait for the frame's face_associations
    part_timeout_s = 0.2    live mode: fit a frame without the parts that have not come this long
                            after its skeletons [0.0..10.0]
    max_pending = 8         live mode: frames waiting for their parts; older ones are dropped
                            (counted) [>= 1]
    publish_joints = false  add the 55 fitted joints to each person (+660 bytes)
    stats_out = ""          at exit write JSON figures here: frames, person_frames,
                            ms_per_person_frame
    state_file = ""         the tracks (shape, offsets, last pose) for restarts ("": the
                            supervisor's run folder in live mode, none otherwise; "none": never)
    state_every_s = 1.0     save the tracks at least this often while fitting, and whenever a track
                            is new or its shape is held (s) [>= 0.0]
    state_max_age_s = 30.0  saved tracks older than this are not resumed [>= 0.0]
  and the top-level ``[fitting]`` table (appliance.fitting.FittingConfig, configs/fitting.toml).
Live mode fits only the newest complete frame: frames overtaken by a newer complete one are
dropped and counted, so latency stays bounded. Replay mode fits every frame, in order.
When the skeletons' ``epoch`` changes (the association started its ids again) the fitter
forgets every track, so a reused id is fitted as the new person it is; when the frame numbering
starts over (a trigger box restarted: a lower frame triggered later, or one more than 300
frames back, appliance.capture.trigger.TriggerOrder) the tracks go on in the new numbering.
The heartbeat adds ``epochs`` and ``frame_restarts`` (how often each happened).
A restarted process (the supervisor's restart after a crash, a warm standby taking over) goes
on with the tracks its predecessor saved (``state_file``; appliance.fitting.persistence): each
person keeps the shape estimated over its first frames, its detector offsets and its last pose,
instead of new proportions estimated from other frames (heartbeat ``resumed_tracks``).
"""

from __future__ import annotations

import sys
import time
from collections import OrderedDict
from pathlib import Path

from appliance.bus import keys
from appliance.bus.convert import cameras_from_body, fitting_observations, smplx_body
from appliance.bus.schemas import MessageError
from appliance.capture.trigger import TriggerOrder
from appliance.errors import DataFormatError
from appliance.fitting import FittingConfig, TotalFitter
from appliance.fitting.persistence import restore_tracks, tracks_state
from appliance.fitting.stream import label_names, person_record
from appliance.service.base import Service, main
from appliance.service.config import Setting
from appliance.service.state_file import resume_state, save_state, state_path


class FittingService(Service):
    """Two-stage total fitting of the tracked people; publishes the smplx stream."""

    WARM_UP_KERNELS = ("appliance.geometry.camera",)  # projects through the lens model
    SETTINGS = (
        Setting("hands", True, "wait for the frame's hand_associations (false: body and face only; hands are "
                "then not fitted)"),
        Setting("faces", True, "wait for the frame's face_associations"),
        Setting("part_timeout_s", 0.2, "live mode: fit a frame without the parts that have not come this long "
                "after its skeletons", min=0.0, max=10.0),
        Setting("max_pending", 8, "live mode: frames waiting for their parts; older ones are dropped (counted)",
                min=1),
        Setting("publish_joints", False, "add the 55 fitted joints to each person (+660 bytes)"),
        Setting("stats_out", "", "at exit write JSON figures here: frames, person_frames, ms_per_person_frame"),
        Setting("state_file", "", 'the tracks (shape, offsets, last pose) for restarts ("": the supervisor\'s run '
                'folder in live mode, none otherwise; "none": never)'),
        Setting("state_every_s", 1.0, "save the tracks at least this often while fitting, and whenever a "
                "track is new or its shape is held (s)", min=0.0),
        Setting("state_max_age_s", 30.0, "saved tracks older than this are not resumed", min=0.0),
    )

    def configure(self, s):
        self.want = {"hands": s.get("hands"), "faces": s.get("faces")}
        self.part_timeout_s = s.get("part_timeout_s")
        self.max_pending = s.get("max_pending")
        self.publish_joints = s.get("publish_joints")
        self.stats_out = s.get("stats_out")
        self.state_path = state_path(s.get("state_file"), self.section, self.mode)
        self.state_every_s = s.get("state_every_s")
        self.state_max_age_s = s.get("state_max_age_s")
        self._saved_at, self._saved_sig = 0.0, None
        self.resumed = 0                # tracks resumed from the state file at the start
        table = dict(self.config.get("fitting", {}))
        if not self.want["hands"]:
            table.setdefault("hands", False)
        if not self.want["faces"]:
            table.setdefault("face", False)
        self.fit_config = FittingConfig.from_table(table)
        self.fitter = None
        self.cameras = None
        self._pending: OrderedDict[int, dict] = OrderedDict()
        self._order = TriggerOrder()   # frames in order; a trigger numbering that starts over
        self._epoch = None              # the skeletons' tracking epoch of the last fit
        self.epochs = 0                 # epoch changes seen (the fitter forgot its tracks)
        self._published = 0
        self._ended: set[str] = set()
        self.fit_seconds = 0.0
        self.person_frames = 0

    def prepare(self):
        """The slow part of the start, before the bus (a warm standby does it ahead): the body
        model, the fitter's camera-independent set-up (regressors, kinematics, shapes) and a
        warm-up fit (the first fit's one-off costs)."""
        from appliance.bodymodels.smplx_model import load_body_model

        self.model = load_body_model(self.fit_config.body_model_table(), "fitting")
        self.labels = label_names(self.model)
        self.fitter = TotalFitter(None, self.fit_config, self.model)
        self.fitter.warm_up()

    def resume(self) -> None:
        """Take the tracks a killed predecessor saved (if young enough, and for this body model)
        as the process goes on the bus -- not at start-up: a warm standby prepares long before
        it takes over. Their tracking epoch and last frame come back too, so a new epoch or a
        trigger numbering that started over meanwhile is told as before."""
        saved = resume_state(self.state_path, self.state_max_age_s, self.log)
        if saved is None:
            return
        arrays, meta = saved
        try:
            self.resumed = restore_tracks(self.fitter, arrays)
        except DataFormatError as exc:
            self.log.warning("%s: %s; the tracks start afresh", self.state_path, exc)
            return
        self._epoch = meta.get("epoch")
        if meta.get("frame") is not None:
            self._order.handled(int(meta["frame"]), int(meta["timestamp_ns"]))
        self.log.info("resumed %d track(s) (shape, offsets, last pose) from %s", self.resumed, self.state_path)

    def _save_state(self, frame: int, timestamp_ns: int) -> None:
        """The tracks to the state file: whenever one is new, gone or has its shape or offsets held,
        else at most every ``state_every_s``."""
        if self.state_path is None:
            return
        sig = tuple((k, st.shape_final, st.offsets_final) for k, st in sorted(self.fitter.tracks.items()))
        now = time.monotonic()
        if sig == self._saved_sig and now - self._saved_at < self.state_every_s:
            return
        try:
            save_state(self.state_path, tracks_state(self.fitter),
                       {"epoch": self._epoch, "frame": int(frame), "timestamp_ns": int(timestamp_ns)})
        except OSError as exc:
            self.record_error(f"cannot write the fitting state {self.state_path}", exc)
            return
        self._saved_at, self._saved_sig = now, sig

    def setup(self):
        self.resume()
        rig = self.rig
        self.subscribe_calibration(self.on_calibration)
        self.subscribe(keys.skeletons(rig), "skeletons", lambda b, k: self._on_part(b, "skeletons"))
        if self.want["hands"]:
            self.subscribe(keys.hand_associations(rig), "hand_associations", lambda b, k: self._on_part(b, "hands"))
        if self.want["faces"]:
            self.subscribe(keys.face_associations(rig), "face_associations", lambda b, k: self._on_part(b, "faces"))
        self.pub = self.publisher(keys.smplx(rig), "smplx")
        self.pub_eos = self.publisher(keys.end_of_stream(rig), "end_of_stream", control=True)

    def on_calibration(self, body, key):
        self.cameras = cameras_from_body(body)
        self.fitter.set_cameras(self.cameras)
        self._fit_ready()

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        body["epochs"] = self.epochs
        body["frame_restarts"] = self._order.restarts
        body["resumed_tracks"] = self.resumed
        return body

    # -- gathering ----------------------------------------------------------------------
    def _needed(self) -> set[str]:
        return {"skeletons"} | {k for k, on in self.want.items() if on and k not in self._ended}

    def _on_part(self, body, kind: str):
        frame = int(body["frame"])
        verdict = self._order.classify(frame, int(body["timestamp_ns"]))
        if verdict == "late":
            if self.mode == "live":
                self.dropped += 1
                return
            raise MessageError(kind, "frame", f"frame {frame} came after frame {self._order.last_seq} was fitted")
        if verdict == "restart":
            self.log.warning("frame numbering started over (frame %d after %d): the tracks go on, %d waiting "
                             "frames of the old numbering dropped", frame, self._order.last_seq, len(self._pending))
            self.dropped += len(self._pending)
            self._pending.clear()
            self._order.reset()
            self.fitter.renumber(frame)
        entry = self._pending.setdefault(frame, {"t": time.monotonic()})
        entry[kind] = body
        while self.mode == "live" and len(self._pending) > self.max_pending:
            self._pending.popitem(last=False)
            self.dropped += 1
        self._fit_ready()

    def _ready(self, entry: dict, now: float) -> bool:
        if "skeletons" not in entry:
            return False
        if self._needed() <= entry.keys():
            return True
        return self.mode == "live" and now - entry["t"] >= self.part_timeout_s

    def _fit_ready(self) -> None:
        if self.cameras is None:
            return
        now = time.monotonic()
        if self.mode == "replay":
            while self._pending:
                frame, entry = next(iter(self._pending.items()))
                if not self._ready(entry, now):
                    break
                self._pending.popitem(last=False)
                self._fit(frame, entry)
            return
        ready = [f for f, e in self._pending.items() if self._ready(e, now)]
        if not ready:
            return
        newest = ready[-1]
        for f in list(self._pending):
            if f > newest:
                break
            entry = self._pending.pop(f)
            if f != newest:
                self.dropped += 1
            else:
                self._fit(f, entry)

    def tick(self) -> bool:
        if self.mode == "live" and self._pending:
            self._fit_ready()
        return False

    def _fit(self, frame: int, entry: dict) -> None:
        skel = entry["skeletons"]
        epoch = skel.get("epoch")
        if epoch is not None and self._epoch is not None and epoch != self._epoch:
            self.log.info("tracking epoch %d after %d: the track ids started again, every track forgotten",
                          epoch, self._epoch)
            self.fitter.reset()
            self.epochs += 1
        self._epoch = epoch if epoch is not None else self._epoch
        people = fitting_observations(skel, entry.get("hands"), entry.get("faces"), self.cameras.names)
        t0 = time.perf_counter()
        results = self.fitter.fit(frame, people)
        self.fit_seconds += time.perf_counter() - t0
        self.person_frames += len(people)
        records = [person_record(r, self.model.expression_labels, self.publish_joints) for r in results]
        self.pub.put(smplx_body(frame, skel["timestamp_ns"], self.rig, self.model.name, self.labels, records, epoch))
        self._order.handled(frame, int(skel["timestamp_ns"]))
        self._save_state(frame, skel["timestamp_ns"])
        self._published += 1

    # -- end of stream --------------------------------------------------------------------
    def on_end_of_stream(self, body):
        stream = body["stream"]
        kinds = {keys.skeletons(self.rig): "skeletons", keys.hand_associations(self.rig): "hands",
                 keys.face_associations(self.rig): "faces"}
        kind = kinds.get(stream)
        if kind is None:
            return
        self._ended.add(kind)
        self._fit_ready()
        if "skeletons" in self._ended and self._needed() == {"skeletons"}:
            for frame in list(self._pending):  # whatever is left: fit with what came
                entry = self._pending.pop(frame)
                if "skeletons" in entry:
                    self._fit(frame, entry)
            self.pub_eos.put({"source": self.section, "stream": self.pub.key, "frames": self._published})

    def teardown(self):
        ms = 1000 * self.fit_seconds / self.person_frames if self.person_frames else 0.0
        if self.person_frames:
            self.log.info("%d frames, %.1f ms per person-frame", self._published, ms)
        if self.stats_out:
            import json

            Path(self.stats_out).write_text(json.dumps({"frames": self._published, "person_frames": self.person_frames,
                                                        "ms_per_person_frame": ms}))


if __name__ == "__main__":
    sys.exit(main(FittingService))
