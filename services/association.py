"""Association: multi-view BODY25 detections in, tracked 3D skeletons out.

Thin wrapper of the library Associator (appliance.association): per detection message it calls
``Associator.step`` and publishes every person's 3D skeleton (BODY25 order, metres, world
frame, per-joint confidence, track id). The Associator is (re)built when the calibration
changes; its tracks carry over (a recalibration does not renumber anyone).

Identity survives restarts: the tracker's state (tracks, next id) is saved after every frame
that changed the id counter and at most every ``state_every_s`` otherwise (``state_file``; by
default the supervisor's run folder); a restarted process resumes it, so no track id is ever
handed to another person, and a track whose person is still near its last position keeps its
id. Every skeletons message carries ``epoch``, the tracking session: it stays across resumed
restarts and changes only when the ids start again (a fresh start, or a state too old).

Inputs:
    mocap/<rig>/calibration           calibration (subscription; at start-up also queried)
    mocap/<rig>/detections/body       body_detections (pixels)
    mocap/<rig>/control/eos           end_of_stream of detections/body -> forwarded for skeletons
    mocap/<rig>/feedback/masks        feedback_masks (with feedback = "rendered"): soft masks of the
                                      fitted people (services/feedback_renderer.py)
Outputs:
    mocap/<rig>/skeletons             skeletons: per person id + (25, 4) x y z metres, confidence
                                      (+ per-candidate person ids, see publish_assignment)
    mocap/<rig>/control/eos           end_of_stream (stream = skeletons key)
Settings ([services.association]):
    associator = "appliance.association"  module providing Associator and AssociationConfig
                                          ("module:Class" picks another class of the module)
    association_config = ""               optional TOML file whose [association] table (or whole
                                          content) configures the Associator
    publish_assignment = true             add Associator.last_assignment (person id of every 2D
                                          candidate) to the skeletons message
    state_file = ""                       tracker state for restarts ("": the supervisor's run
                                          folder in live mode, none otherwise; "none": never)
    state_every_s = 0.2                   save the state at least this often while tracking (s) [>=
                                          0.0]
    state_max_age_s = 30.0                a saved state older than this is not resumed (a new epoch
                                          starts) [>= 0.0]
    feedback = "off"                      "rendered": reweight the temporal edges with the feedback
                                          renderer's masks (paper Eqn. 4) [one of "off", "rendered"]
    feedback_max_age = 2                  use masks rendered from at most this many frames before
                                          the current one (frames) [>= 1]
    feedback_fallback = "capsule"         tracks not fitted yet: their skeleton's capsule proxy, or
                                          "none" [one of "capsule", "none"]
    feedback_replay_wait = 4              replay mode: detections held for the previous frame's
                                          masks, at most this many frames (then solved without) [>=
                                          0]
    feedback_replay_grace_s = 2.0         replay mode, after the detections ended: held frames are
                                          solved without masks once none has come for this long (s)
                                          [>= 0.0]
    stats_out = ""                        at exit write JSON figures here: frames, step_ms_mean,
                                          feedback (used / late / missing / fallback frames)
  and the top-level ``[association]`` table of the config (overrides the file's values).
A detection message whose views do not match the calibration is rejected (counted).
Feedback never blocks live association: a frame without fresh masks is solved without them
and counted (heartbeat ``feedback``: used / late / missing / fallback); malformed masks are
rejected (counted). Replay mode solves frame t once the masks of the previous frame have come
(the order is then the same every run), or after ``feedback_replay_wait`` newer frames.
"""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

import numpy as np

from appliance.bus import keys
from appliance.bus.convert import cameras_from_body, detections_from_body, skeletons_body
from appliance.bus.schemas import MessageError
from appliance.errors import ConfigError
from appliance.service.base import Service, main
from appliance.service.config import Setting, load_config
from appliance.service.state_file import resume_state, save_state, state_path


REPO = Path(__file__).resolve().parents[1]


class AssociationService(Service):
    """Run 4D association on multi-view BODY25 detections; publish tracked 3D skeletons."""

    WARM_UP_KERNELS = ("appliance.geometry.camera",)  # projects through the lens model
    SETTINGS = (
        Setting("associator", "appliance.association", 'module providing Associator and AssociationConfig '
                '("module:Class" picks another class of the module)'),
        Setting("association_config", "", "optional TOML file whose [association] table (or whole content) "
                "configures the Associator"),
        Setting("publish_assignment", True, "add Associator.last_assignment (person id of every 2D candidate) "
                "to the skeletons message"),
        Setting("state_file", "", 'tracker state for restarts ("": the supervisor\'s run folder in live mode, '
                'none otherwise; "none": never)'),
        Setting("state_every_s", 0.2, "save the state at least this often while tracking (s)", min=0.0),
        Setting("state_max_age_s", 30.0, "a saved state older than this is not resumed (a new epoch starts)",
                min=0.0),
        Setting("feedback", "off", '"rendered": reweight the temporal edges with the feedback renderer\'s masks '
                "(paper Eqn. 4)", choices=("off", "rendered")),
        Setting("feedback_max_age", 2, "use masks rendered from at most this many frames before the current one "
                "(frames)", min=1),
        Setting("feedback_fallback", "capsule", 'tracks not fitted yet: their skeleton\'s capsule proxy, or "none"',
                choices=("capsule", "none")),
        Setting("feedback_replay_wait", 4, "replay mode: detections held for the previous frame's masks, at most "
                "this many frames (then solved without)", min=0),
        Setting("feedback_replay_grace_s", 2.0, "replay mode, after the detections ended: held frames are solved "
                "without masks once none has come for this long (s)", min=0.0),
        Setting("stats_out", "", "at exit write JSON figures here: frames, step_ms_mean, feedback (used / late / "
                "missing / fallback frames)"),
    )

    def configure(self, s):
        spec = s.get("associator", "appliance.association", str)
        module_name, _, class_name = spec.partition(":")
        try:
            mod = importlib.import_module(module_name)
            self._associator_cls = getattr(mod, class_name or "Associator")
        except (ImportError, AttributeError) as exc:
            raise ConfigError(
                f"[services.{self.section}] associator = {spec!r}: cannot load the Associator ({exc})"
            ) from None
        self._config_cls = getattr(mod, "AssociationConfig", None)
        table: dict = {}
        path = s.get("association_config", "", str)
        if path:
            p = Path(path)
            if not p.is_absolute() and not p.exists() and (REPO / p).exists():
                p = REPO / p  # relative to the repo root when not found from the current folder
            file_cfg = load_config(p)
            table.update(file_cfg.get("association", file_cfg))
        table.update(self.config.get("association", {}))
        self.association_table = table
        self.assoc_config = self._config_cls.from_dict(table) if self._config_cls is not None else table
        self.associator = None
        self.cameras = None
        self._calib_sig = None
        self._published = 0
        self.publish_assignment = s.get("publish_assignment", True, bool)
        self.step_seconds = 0.0  # total time in Associator.step
        self._early: list[dict] = []  # replay: detections that overtook the calibration
        self.state_path = state_path(s.get("state_file"), self.section, self.mode)
        self.state_every_s = s.get("state_every_s")
        self._saved_at = 0.0
        self._saved_next_id = None
        self.state_max_age_s = s.get("state_max_age_s")
        self._resume = None
        self.epoch = time.time_ns() // 1000  # a new tracking session (microseconds); see _load_resume
        self.feedback = s.get("feedback") == "rendered"
        self.feedback_max_age = s.get("feedback_max_age")
        self.feedback_fallback = s.get("feedback_fallback")
        self.feedback_replay_wait = s.get("feedback_replay_wait")
        self.feedback_replay_grace_s = s.get("feedback_replay_grace_s")
        self.stats_out = s.get("stats_out")
        self.inbox = None
        self._held: list[dict] = []  # replay: detections waiting for the previous frame's masks
        self._last_frame = None
        self._eos_at = None
        self._streams_ended = False

    def prepare(self):
        """Warm-up before the bus (a warm standby does it before it takes over): an Associator
        on a two-camera stand-in rig, so the compiled kernels' cache (numba, ~0.4 s here) is
        loaded now and not when the real calibration arrives. A failing warm-up only costs
        that time later."""
        if self._config_cls is None:
            return
        try:
            import numpy as np

            from appliance.geometry import CameraGroup
            from appliance.geometry.camera import Camera

            K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
            cams = CameraGroup([Camera(str(i), K, np.eye(3), np.array([0.5 * i, 0.0, 3.0]), 640, 480)
                                for i in range(2)])
            self._associator_cls(cams, config=self.assoc_config)
        except Exception as exc:  # noqa: BLE001 - an optimisation only
            self.log.debug("association warm-up skipped: %s", exc)

    def _load_resume(self) -> None:
        """Read the saved tracker state (if any, and young enough) as the process goes on the
        bus -- not at start-up: a warm standby starts long before it takes over, and must
        resume the state its predecessor saved last."""
        self._resume = resume_state(self.state_path, self.state_max_age_s, self.log)
        if self._resume is not None:
            self.epoch = int(self._resume[1]["epoch"])
            self.log.info("resuming tracking epoch %d from %s", self.epoch, self.state_path)
        else:
            self.epoch = time.time_ns() // 1000  # a new tracking session (microseconds)

    def setup(self):
        self._load_resume()
        rig = self.rig
        self.subscribe_calibration(self.on_calibration)
        self.subscribe(keys.body_detections(rig), "body_detections", self.on_detections)
        self.pub_skel = self.publisher(keys.skeletons(rig), "skeletons")
        if self.feedback:
            self.subscribe(keys.feedback_masks(rig), "feedback_masks", self.on_feedback)
        self.pub_eos = self.publisher(keys.end_of_stream(rig), "end_of_stream", control=True)

    def on_calibration(self, body, key):
        sig = b"".join(np.asarray(c[k]).tobytes() for c in body["cameras"] for k in ("K", "R", "t", "dist"))
        sig += repr([(c["name"], c["width"], c["height"]) for c in body["cameras"]]).encode()
        if sig == self._calib_sig:
            return
        old = tracker_state(self.associator) if self.associator is not None else None
        self.cameras = cameras_from_body(body)
        self.associator = self._associator_cls(self.cameras, config=self.assoc_config)
        if old is not None:  # a recalibration: keep the tracks and their ids
            restore_tracker(self.associator, old)
        elif self._resume is not None:
            arrays, meta = self._resume
            self._resume = None
            if meta.get("cameras") == list(self.cameras.names):
                n = restore_tracker(self.associator, arrays)
                self.log.info("resumed %d track(s), next id %s", n, arrays.get("next_id"))
            else:
                self.log.warning("saved tracker state is for cameras %s, not %s: starting a new epoch",
                                 meta.get("cameras"), self.cameras.names)
                self.epoch = time.time_ns() // 1000
        self._calib_sig = sig
        if self.feedback:
            from appliance.feedback.inbox import FeedbackInbox

            self.inbox = FeedbackInbox(self.cameras.names, self.feedback_max_age, self.feedback_fallback)
        self.log.info("calibration: %d cameras %s", len(self.cameras), self.cameras.names)
        early, self._early = self._early, []
        for det in early:
            self.on_detections(det, None)

    def on_detections(self, body, key):
        if self.associator is None:
            if self.mode == "replay" and len(self._early) < 10000:
                self._early.append(body)  # Zenoh orders per key only; calibration comes soon
                return
            raise MessageError("body_detections", "", "no calibration received yet")
        if self.inbox is not None and self.mode == "replay":
            self._held.append(body)
            self._release()
            return
        self._process(body)

    def on_feedback(self, body, key):
        if self.inbox is None:
            raise MessageError("feedback_masks", "", "no calibration received yet")
        try:
            self.inbox.add(body)
        except ValueError as exc:
            raise MessageError("feedback_masks", "views", str(exc)) from None
        if self.mode == "replay":
            if self._eos_at is not None:
                self._eos_at = time.monotonic()  # the renderer is still answering: the grace starts again
            self._release()

    def _release(self) -> None:
        """Replay: solve held detections whose previous frame's masks are in (or that waited
        ``feedback_replay_wait`` frames, or when no track needs masks)."""
        while self._held:
            tracks = len(getattr(self.associator, "tracker", ()))
            ready = (self._last_frame is None or tracks == 0
                     or self.inbox.has(self._last_frame) or len(self._held) > self.feedback_replay_wait)
            if not ready:
                return
            self._process_held()
        self._finish()

    def _process_held(self) -> None:
        try:
            self._process(self._held.pop(0))
        except MessageError as exc:  # a bad held frame is counted; the others go on
            self.record_error("held detections", exc)

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        if getattr(self, "inbox", None) is not None:
            body["feedback"] = dict(self.inbox.counts)
        return body

    def _process(self, body):
        names = [v["camera"] for v in body["views"]]
        if names != self.cameras.names:
            raise MessageError(
                "body_detections", "views", f"cameras {names} do not match the calibration {self.cameras.names}"
            )
        frame = detections_from_body(body)
        t0 = time.perf_counter()
        visibility = None
        tracker = getattr(self.associator, "tracker", None)
        if self.inbox is not None and tracker is not None:
            joints, valid = tracker.previous()
            visibility = self.inbox.for_frame(int(body["frame"]), tracker.ids, self.cameras, joints, valid)
        self._last_frame = int(body["frame"])
        people = self.associator.step(frame, visibility) if visibility is not None else self.associator.step(frame)
        self.step_seconds += time.perf_counter() - t0
        assignment = getattr(self.associator, "last_assignment", None) if self.publish_assignment else None
        msg = skeletons_body(body["frame"], body["timestamp_ns"], people, assignment)
        msg["epoch"] = self.epoch
        self._save_state()  # before publishing: an id that went out is never handed out again
        self.pub_skel.put(msg)
        self._published += 1

    def _save_state(self) -> None:
        if self.state_path is None:
            return
        tracker = getattr(self.associator, "tracker", None)
        next_id = getattr(tracker, "next_id", None)
        now = time.monotonic()
        if next_id == self._saved_next_id and now - self._saved_at < self.state_every_s:
            return
        try:
            save_state(self.state_path, tracker_state(self.associator),
                       {"epoch": self.epoch, "cameras": list(self.cameras.names)})
        except OSError as exc:
            self.record_error(f"cannot write the tracker state {self.state_path}", exc)
            return
        self._saved_at, self._saved_next_id = now, next_id

    def teardown(self):
        if self._published:
            self.log.info(
                "%d frames, Associator.step %.1f ms/frame", self._published, 1000 * self.step_seconds / self._published
            )
        if self.stats_out:
            import json

            stats = {"frames": self._published,
                     "step_ms_mean": 1000 * self.step_seconds / self._published if self._published else 0.0,
                     "feedback": dict(self.inbox.counts) if self.inbox is not None else None}
            try:
                Path(self.stats_out).write_text(json.dumps(stats) + "\n")
            except OSError as exc:
                self.log.error("cannot write %s: %s", self.stats_out, exc.strerror)

    def on_end_of_stream(self, body):
        if body["stream"] == keys.body_detections(self.rig):
            self._eos_at = time.monotonic()  # replay: held frames still wait for their masks (see tick)
            self._finish()

    def _finish(self) -> None:
        if self._eos_at is None or self._held:
            return
        self._eos_at = None
        self.pub_eos.put({"source": self.section, "stream": self.pub_skel.key, "frames": self._published})
        if self._streams_ended:
            super().on_streams_ended()

    def on_streams_ended(self):
        self._streams_ended = True
        if not self._held:
            super().on_streams_ended()

    def tick(self) -> bool:
        """Replay after the detections ended: frames whose masks never came (no renderer
        running) are solved without them once no masks have come for
        ``feedback_replay_grace_s``."""
        if (self._held and self._eos_at is not None
                and time.monotonic() - self._eos_at > self.feedback_replay_grace_s):
            while self._held:
                self._process_held()
            self._finish()
        return False


def tracker_state(associator) -> dict[str, np.ndarray]:
    """The tracker's arrays and counters (every numpy array / int attribute of
    ``associator.tracker``), as arrays; {} for an Associator without a tracker."""
    tracker = getattr(associator, "tracker", None)
    if tracker is None:
        return {}
    out = {}
    for name, value in vars(tracker).items():
        if isinstance(value, np.ndarray) and value.dtype != object:
            out[name] = value.copy()
        elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            out[name] = np.asarray(int(value))
    return out


def restore_tracker(associator, arrays: dict[str, np.ndarray]) -> int:
    """Put saved tracker state back (attributes whose kind and trailing shape still match);
    returns the number of tracks restored."""
    tracker = getattr(associator, "tracker", None)
    if tracker is None:
        return 0
    current = vars(tracker)
    fits = {}
    for name, saved in arrays.items():
        now = current.get(name)
        if isinstance(now, np.ndarray) and saved.ndim == now.ndim and saved.shape[1:] == now.shape[1:]:
            fits[name] = saved.astype(now.dtype, copy=True)
        elif isinstance(now, (int, np.integer)) and not isinstance(now, bool) and saved.ndim == 0:
            fits[name] = int(saved)
    ids = fits.get("ids")
    T = len(ids) if isinstance(ids, np.ndarray) and ids.ndim == 1 else -1
    n_now = len(current.get("ids", ()))
    per_track = [k for k, v in current.items() if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == n_now]
    if T < 0 or any(k not in fits or fits[k].shape[0] != T for k in per_track):
        # the saved tracks do not fit this tracker: keep only the counters (ids are still never reused)
        fits = {k: v for k, v in fits.items() if not isinstance(v, np.ndarray)}
        T = 0
    for name, value in fits.items():
        setattr(tracker, name, value)
    return T


if __name__ == "__main__":
    sys.exit(main(AssociationService))
