"""Sim detector: answers in place of the inference service, from a simulated dataset.

Reads a dataset written by ``appliance sim`` (calibration, detections, ground truth and the
depth-buffer visibility, see appliance.sim.export). For every complete set of camera frames
(one ``camera_frame`` per camera with the same trigger ``seq``) it publishes that frame's
simulated BODY25 detections and face landmarks -- the messages the inference service
publishes for real images. Hands are answered the way the paper's bootstrapping asks for
them: for every tracked skeleton (``skeletons``), coarse RoIs are projected around each
hand and the simulated hand detector answers them (several boxes per RoI when hands are
close; pose regressed for the RoI's chirality), so downstream cannot tell it from the real
service. The scene frame of trigger ``seq`` is the frames' ``frame_id`` (the sim grabbers
send the dataset frame they played, appliance.sim.playback), else ``seq mod frames``. Frame sets come from the
frame-set synchronizer (appliance.capture.sync; incomplete sets are dropped, counted in the
heartbeat's ``dropped`` and ``frame_sets`` {complete, partial, dropped, late, gaps}).

Inputs:
    mocap/<rig>/cam/<camera>/frame    camera_frame, every camera of the dataset (one queue each)
    mocap/<rig>/skeletons             skeletons (hand_rois = "skeletons")
    mocap/<rig>/control/eos           end_of_stream of the grabbers (and association)
Outputs:
    mocap/<rig>/calibration           calibration (at start, before the first detections, every
                                      2 s in live mode, and as a queryable)
    mocap/<rig>/detections/body       body_detections (frame = seq, timestamp_ns = t_trigger_ns)
    mocap/<rig>/detections/face       face_detections
    mocap/<rig>/detections/hands      hand_detections; each hand also carries
                                      ``roi`` {person, side, center (2,) px, radius px}: the RoI it
                                      answers (the pose regression ran for roi.side)
    mocap/<rig>/control/eos           end_of_stream for each output stream
Settings ([services.sim_detector]):
    dataset = ""                simulated dataset folder (``appliance sim --out``) [required]
    hand_rois = "skeletons"     "skeletons": answer RoIs of tracked skeletons; "ground_truth":
                                publish the dataset's answers to ground-truth RoIs with the body
                                [one of "skeletons", "ground_truth"]
    grabbers = []               grabber service sections: their end_of_stream ends the input
                                (eos_from defaults to grabbers, + "association" with skeletons)
    publish_calibration = true  publish the dataset's calibration (no other service does in sim)
    complete_timeout_s = 1.0    live: a frame set still incomplete after this is dropped (frame
                                sets: appliance.capture.sync, incomplete sets dropped)
                                [0.001..3600.0]
    seed = -1                   hand noise seed (-1: the dataset's seed, so answers to ground-truth
                                RoIs reproduce the dataset's hands files) [>= -1]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from appliance.bus import keys
from appliance.bus.convert import body_detections_body
from appliance.capture.sync import FrameSetSynchronizer
from appliance.errors import ConfigError, DataFormatError
from appliance.service.base import Service, main
from appliance.service.config import Setting
from appliance.sim.detections import STREAM_HAND, view_rng
from appliance.sim.export import load_sim_dataset
from appliance.sim.hand_detections import hand_rois_for_view, simulate_hand_view


def _f(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def hands_view_body(camera: str, results) -> dict:
    """One view of a ``hand_detections`` body from HandRoiResults (pixels)."""
    hands = []
    for res in results:
        roi = {"person": int(res.roi.person), "side": "left" if res.roi.side == 0 else "right",
               "center": _f(res.roi.center), "radius": float(res.roi.radius)}
        for d in res.detections:
            hands.append({"box": _f(d.box), "score": float(d.score), "keypoints": _f(d.keypoints),
                          "chirality": "unknown", "chirality_score": 0.0,
                          "pose": {"params": _f(d.pose), "joints_2d": _f(d.joints2d)}, "roi": roi})
    return {"camera": camera, "hands": hands}


def hands_view_body_from_record(camera: str, record: dict) -> dict:
    """One view of a ``hand_detections`` body from a dataset's hands/<cam>.jsonl record."""
    hands = []
    for r in record["rois"]:
        roi = {"person": int(r["person"]), "side": r["side"], "center": _f(r["center"]), "radius": float(r["radius"])}
        for h in r["hands"]:
            hands.append({"box": _f(h["box"]), "score": float(h["score"]), "keypoints": _f(h["keypoints"]).reshape(21, 3),
                          "chirality": "unknown", "chirality_score": 0.0,
                          "pose": {"params": _f(h["pose"]), "joints_2d": _f(h["joints_2d"]).reshape(21, 2)},
                          "roi": roi})
    return {"camera": camera, "hands": hands}


def faces_view_body(camera: str, record: dict) -> dict:
    return {"camera": camera, "faces": [{"box": _f(f["box"]), "score": float(f["score"]),
                                         "keypoints": _f(f["keypoints"]).reshape(-1, 3)} for f in record["faces"]]}


class SimDetector(Service):
    """Publish simulated body/face detections per frame set and answer hand RoIs of skeletons."""

    WARM_UP_KERNELS = ("appliance.geometry.camera",)  # projects through the lens model
    SETTINGS = (
        Setting("dataset", "", "simulated dataset folder (``appliance sim --out``)", required=True),
        Setting("hand_rois", "skeletons", '"skeletons": answer RoIs of tracked skeletons; "ground_truth": '
                "publish the dataset's answers to ground-truth RoIs with the body",
                choices=("skeletons", "ground_truth")),
        Setting("grabbers", [], "grabber service sections: their end_of_stream ends the input (eos_from "
                'defaults to grabbers, + "association" with skeletons)', items=str),
        Setting("publish_calibration", True, "publish the dataset's calibration (no other service does in sim)"),
        Setting("complete_timeout_s", 1.0, "live: a frame set still incomplete after this is dropped (frame "
                "sets: appliance.capture.sync, incomplete sets dropped)", min=0.001, max=3600.0),
        Setting("seed", -1, "hand noise seed (-1: the dataset's seed, so answers to ground-truth RoIs reproduce "
                "the dataset's hands files)", min=-1),
    )

    idle_wait_s = 0.005

    def configure(self, s):
        self.dataset_dir = s.get("dataset", "", str)
        if not self.dataset_dir:
            raise ConfigError(f"[services.{self.section}] dataset: required (a folder written by `appliance sim`)")
        self.hand_mode = s.get("hand_rois", "skeletons", str)
        if self.hand_mode not in ("skeletons", "ground_truth"):
            raise ConfigError(f"[services.{self.section}] hand_rois = {self.hand_mode!r}: expected skeletons or ground_truth")
        self.grabbers = list(s.get("grabbers", [], list))
        self.publish_calibration = s.get("publish_calibration", True, bool)
        self.complete_timeout_s = float(s.get("complete_timeout_s", 1.0, float))
        seed = s.get("seed", -1, int)
        if not self.eos_from and self.grabbers:
            self.eos_from = self.grabbers + (["association"] if self.hand_mode == "skeletons" else [])
        self.data = load_sim_dataset(self.dataset_dir)
        self.seed = int(self.data.info.get("seed", 0)) if seed < 0 else int(seed)
        self.names = self.data.cameras.names
        #: the calibration message, stamped with this service's name
        self.T = self.data.num_frames
        # complete frame sets only (the simulated detections cover every view); replay: never
        # expire a set (lossless) and hold as many open as the grabbers need -- one that starts
        # late (a cold start) finds the others hundreds of frames ahead; only the trigger time
        # of each frame is held -- live: give it up after complete_timeout_s
        live = self.mode == "live"
        self.sync = FrameSetSynchronizer(self.names, self.complete_timeout_s if live else 0.0, incomplete="drop",
                                         max_open=64 if live else 1 << 30)
        self._frames_of_seq: dict[int, tuple[int, int]] = {}   # frame field -> (scene frame, t_trigger)
        self._scene_of_seq: dict[int, int] = {}                # seq -> frame_id of its camera frames
        self._ended: set[str] = set()
        self._body_eos_sent = False
        self._sync_dropped = 0
        self.n_body = self.n_face = self.n_hand = 0
        self.log.info("%s: %d frames, %d cameras, hands from %s", self.dataset_dir, self.T, len(self.names), self.hand_mode)

    def setup(self):
        rig = self.rig
        self.pub_body = self.publisher(keys.body_detections(rig), "body_detections")
        self.pub_face = self.publisher(keys.face_detections(rig), "face_detections")
        self.pub_hand = self.publisher(keys.hand_detections(rig), "hand_detections")
        self.pub_eos = self.publisher(keys.end_of_stream(rig), "end_of_stream", control=True)
        self.calib_source = self.serve_calibration(self.data.cameras) if self.publish_calibration else None
        for name in self.names:
            # the simulated detections need no pixels: a frame in a ring is not copied out
            self.subscribe(keys.camera_frame(rig, name), "camera_frame", self._on_frame, header_only=True)
        if self.hand_mode == "skeletons":
            self.subscribe(keys.skeletons(rig), "skeletons", self._on_skeletons)

    # -- camera frames -> body + face (+ ground-truth hands) -----------------------------
    def _on_frame(self, body: dict, key: str) -> None:
        cam, seq = body["camera"], int(body["seq"])
        if cam not in self.names:
            raise ConfigError(f"camera_frame from unknown camera {cam!r} (rig has {self.names})")
        fid = body.get("frame_id")
        if fid is not None:
            if not 0 <= int(fid) < self.T:
                raise DataFormatError(f"camera_frame from {cam!r}: frame_id {fid} is not a frame of {self.dataset_dir} "
                                      f"(0..{self.T - 1}): the grabbers play another dataset")
            self._scene_of_seq[seq] = int(fid)
            if len(self._scene_of_seq) > 512:
                self._scene_of_seq.pop(next(iter(self._scene_of_seq)))
        self._emit(self.sync.add(cam, int(body["t_trigger_ns"]), seq, int(body["t_trigger_ns"])))

    def _emit(self, sets) -> None:
        for fs in sets:
            self._publish_frame(fs.seq, fs.frames)
        dropped = self.sync.stats.dropped + self.sync.stats.late
        self.dropped += dropped - self._sync_dropped
        self._sync_dropped = dropped

    def _publish_frame(self, seq: int, entry: dict) -> None:
        if self.calib_source is not None:
            self.calib_source.put_before_first()
        t_trigger = min(entry.values())
        k = self._scene_of_seq.pop(seq, seq % self.T)
        self._frames_of_seq[seq] = (k, t_trigger)
        if len(self._frames_of_seq) > 256:        # the oldest entry (not the lowest seq: numberings start over)
            self._frames_of_seq.pop(next(iter(self._frames_of_seq)))
        self.pub_body.put(body_detections_body(seq, self.data.body[k], self.names, t_trigger, seq=seq))
        self.n_body += 1
        self.pub_face.put({"frame": seq, "seq": seq, "timestamp_ns": t_trigger,
                           "views": [faces_view_body(n, self.data.faces[k][v]) for v, n in enumerate(self.names)]})
        self.n_face += 1
        if self.hand_mode == "ground_truth":
            self.pub_hand.put({"frame": seq, "seq": seq, "timestamp_ns": t_trigger,
                               "views": [hands_view_body_from_record(n, self.data.hands[k][v])
                                         for v, n in enumerate(self.names)]})
            self.n_hand += 1

    # -- skeletons -> hand RoIs -> hands ----------------------------------------------------
    def _on_skeletons(self, body: dict, key: str) -> None:
        frame = int(body["frame"])
        k, t_trigger = self._frames_of_seq.get(frame, (frame % self.T, int(body["timestamp_ns"])))
        people = body["people"]
        ids = np.array([int(p["id"]) for p in people], dtype=np.int64)
        joints = np.stack([np.asarray(p["joints"], dtype=np.float64)[:, :3] for p in people]) if people else np.zeros((0, 25, 3))
        if len(people):
            conf = np.stack([np.asarray(p["joints"], dtype=np.float64)[:, 3] for p in people])
            joints[conf <= 0] = np.nan
        gt = self.data.groundtruth
        present = np.asarray(gt["present"][k], dtype=bool)
        hands_world = gt["hands"][k][present]
        hand_pose = gt["hand_pose"][k][present]
        views = []
        for v, cam in enumerate(self.data.cameras):
            rois = hand_rois_for_view(cam, joints, ids, self.data.cfg.hand.roi_radius_m)
            vis = self.data.visibility["hands"][k, v][present]
            results = simulate_hand_view(hands_world, hand_pose, vis, cam, rois, self.data.cfg.hand,
                                         view_rng(self.seed, k, v, STREAM_HAND))
            views.append(hands_view_body(cam.name, results))
        self.pub_hand.put({"frame": frame, "seq": frame, "timestamp_ns": t_trigger, "views": views})
        self.n_hand += 1

    # -- end of stream ------------------------------------------------------------------------
    def on_end_of_stream(self, body: dict) -> None:
        if body["source"] in self.grabbers:
            self._ended.add(body["source"])

    def tick(self) -> bool:
        now = time.monotonic()
        if self.mode == "live" and self.calib_source is not None:
            self.calib_source.put_due()
        if self.mode == "live":
            self._emit(self.sync.poll(now))
        # on_end_of_stream comes once a grabber's announced frames were handled, or after the
        # grace period when some never came: then the sets still open can never complete
        if not self._body_eos_sent and self.grabbers and set(self.grabbers) <= self._ended:
            self._emit(self.sync.flush())
            self._body_eos_sent = True
            for pub, n in ((self.pub_body, self.n_body), (self.pub_face, self.n_face)):
                self.pub_eos.put({"source": self.section, "stream": pub.key, "frames": n})
            if self.hand_mode == "ground_truth":
                self.pub_eos.put({"source": self.section, "stream": self.pub_hand.key, "frames": self.n_hand})
            self.log.info("end of stream after %d frame sets", self.n_body)
            return True
        return False

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        st = self.sync.stats
        body["frame_sets"] = {"complete": st.complete, "partial": st.partial, "dropped": st.dropped,
                              "late": st.late, "gaps": st.gaps}
        return body

    def on_streams_ended(self) -> None:
        """Everything answered: announce the end of the hand stream and idle (like a source, the
        detector is stopped by the supervisor once the sinks are done)."""
        if self.hand_mode == "skeletons":
            self.pub_eos.put({"source": self.section, "stream": self.pub_hand.key, "frames": self.n_hand})
            self.log.info("end of the hand stream after %d answers", self.n_hand)


if __name__ == "__main__":
    sys.exit(main(SimDetector))
