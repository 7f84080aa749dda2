"""Inference: the real networks on camera frames, answering like the sim detector.

One process owns the accelerator and runs every network (appliance.inference): per complete
frame set (one ``camera_frame`` per camera with the same trigger ``seq``) it runs the body
role (crops from the latest tracked skeletons, the person detector where tracking has none)
and the face role, one batch per role across all views and crops, and publishes
``body_detections`` (BODY25 candidates + crop-grouping limb scores in place of PAFs) and
``face_detections`` (68 landmarks). For every ``skeletons`` message it answers the coarse
hand RoIs of the tracked skeletons on that frame's images (kept for ``keep_frames``) with
``hand_detections`` (box, 21 keypoints, chirality, pose regression, the RoI), as the paper's
bootstrapping asks. The models, their checks and the execution providers: appliance.inference
(engine, models, frameset); the heartbeat adds ``providers`` {role: provider really used},
``batches`` {role: {batch size: median ms}}, ``frame_sets`` (run so far),
``crops_per_frame_set`` {role: mean crops}, under ``torch_cuda`` ``cuda_graphs`` {role: {on,
captured batch sizes, failures}}, ``crops_cut_on`` {role: "opencv" or "torch:<device>"}, and
``trigger_restarts`` (times the trigger
numbering started over -- a trigger box restarted -- and the service went on with the new
one instead of taking its frames as late: appliance.capture.trigger.TriggerOrder). Live, a
system that fell behind does not crop where people were: skeletons older than
``max_skeleton_age_ms`` than the frame set place no body crops, the person detector finds the
people instead.

Inputs:
    mocap/<rig>/cam/<camera>/frame    camera_frame, every camera of the calibration (one queue each)
    mocap/<rig>/skeletons             skeletons: body crops of the next frame sets, hand RoIs
    mocap/<rig>/control/eos           end_of_stream of the grabbers (and association)
Outputs:
    mocap/<rig>/calibration           calibration (when ``publish_calibration``; also a queryable)
    mocap/<rig>/detections/body       body_detections (frame = seq, timestamp_ns = t_trigger_ns)
    mocap/<rig>/detections/face       face_detections
    mocap/<rig>/detections/hands      hand_detections, each hand with its ``roi``
    mocap/<rig>/control/eos           end_of_stream for each output stream
Settings ([services.inference]):
    calibration = ""                calibration.json of the rig (required: camera names and the
                                    projections of the skeletons)
    publish_calibration = false     publish it (true when no other service does, e.g. rendered
                                    frames)
    grabbers = []                   grabber sections: their end_of_stream ends the input
    providers = "auto"              "auto" (the first of tensorrt, cuda, torch_cuda this machine
                                    has, else cpu) or a list of tensorrt, cuda, torch_cuda, cpu,
                                    torch_cpu, demanded in order: start-up fails if one is missing
    threads = 0                     intra-op threads per model (0: one per core) [>= 0]
    max_batch = 32                  largest batch per run (TensorRT profile maximum) [>= 1]
    trt_cache = ".cache/trt"        TensorRT engine cache folder
    fp16 = true                     TensorRT fp16 (and torch_cuda's)
    cuda_graphs = true              torch_cuda: each batch size runs as a captured CUDA graph (a
                                    failed capture falls back to node by node, with a warning)
    gpu_crops = true                tensorrt / cuda with PyTorch seeing the GPU: crops cut on the
                                    GPU and bound to ONNX Runtime in GPU memory (a failure falls
                                    back to OpenCV on the CPU, with a warning)
    models_dir = ""                 installed models (default .cache/models, `appliance models
                                    install`)
    user_models = {}                per role {path = "x.onnx", sha256 = "..."} replacing a default
                                    (roles: person_detector, body, hand_locate, hand_keypoints,
                                    face_landmarks)
    body_kind = "blazepose"         "openpose": the body model is an OpenPose BODY_25-style bottom-
                                    up network (heatmaps + PAFs, appliance.inference.openpose) [one
                                    of "blazepose", "openpose"]
    window_ms = 50.0                live: a frame set still missing cameras this long after its
                                    first frame is run with the views that came (the others empty)
                                    [>= 0.0]
    keep_frames = 8                 frame sets whose images are kept for the hand RoIs [>= 1]
    await_skeletons_s = 30.0        replay mode: run the next frame set once the skeletons of the
                                    last one came (its body crops and its hand RoIs come from them),
                                    or after this many seconds (0: do not wait) [>= 0.0]
    detect_every = 30               run the person detector on every view every N frame sets (0:
                                    only on views where tracking gives no body crop) [>= 0]
    detect_same_person = 0.08       a person detection whose centre is closer than this fraction of
                                    the larger crop side to a crop already placed (a tracked
                                    skeleton's or another detection's) is that person (was 0.25: two
                                    people side by side were one) [>= 0.0]
    min_person_score = 0.2          person detector: the least score of a detection that places a
                                    body crop (the body network's pose flag then decides whether a
                                    person is in it; was 0.5: of two people 0.75 m apart the second
                                    scored 0.23-0.45 in the views that separate them and was never
                                    tracked) [>= 0.0]
    body_crop_scale = 1.0           side of a body crop / the projected skeleton's extent [>= 0.01]
    body_consensus = "outliers"     a tracked person's BODY25 joints in 3 or more views are
                                    triangulated per joint (robustly, over view pairs); outliers: a
                                    view's joint farther than body_consensus_residual from the
                                    projection takes it; all: every joint does; off: each view its
                                    own [one of "outliers", "all", "off"]
    body_consensus_residual = 0.02  that distance, as a fraction of the view's body crop side [>=
                                    0.0]
    max_skeleton_age_ms = 500.0     skeletons older than this (trigger times) place no body crops: a
                                    live system that fell behind runs the person detector instead
                                    [>= 0.0]
    hand_refine = 1                 re-crop passes of each hand on its own keypoints [>= 0]
    hand_crop_scale = 1.6           side of a hand re-crop / the side of its keypoints' box [>= 0.5]
    hand_multiview_views = 3        a hand seen in at least this many views is re-cropped on its
                                    keypoints triangulated over them and reprojected (0: each view
                                    on its own keypoints) [>= 0]
    hand_multiview_residual = 0.15  in those triangulations a keypoint farther than this fraction of
                                    the hand's side from a view's point is an outlier there (each
                                    keypoint from the pair of views that explains its views best,
                                    then from the views within this) [>= 0.0]
    hand_locate_views = 3           such a hand is located (hand_landmark_lite) in this many of its
                                    views, those that show it largest (BlazePose hand size x
                                    visibility) (0: all) [>= 0]
    hand_keypoint_views = 2         and run through hand_landmark_full in this many of those: the
                                    best located (presence x size), the next also far apart (0: in
                                    every view, located or not; the best 3D hands, ~2.5x the hand
                                    cost) [>= 0]
    hand_recheck = true             a hand with a view (run or only located) farther from that
                                    triangulation than hand_multiview_residual is run in its other
                                    located views too (a third view outvotes a wrong one; two runs
                                    alone always nearly agree)
    hand_consensus = "unrun"        the views such a hand's network did not run in answer with its
                                    final keypoints triangulated over the views and projected there;
                                    all: every view does; off: no answer in those views [one of
                                    "all", "unrun", "off"]
    hand_arm_gate = 1.0             in those triangulations and view choices a view whose result's
                                    wrist is farther than this many of the hand's sides from the
                                    person's skeleton wrist is left out (the network answered with
                                    another hand in its crop: handshakes); it then answers from the
                                    views (0: no gate) [>= 0.0]
    hand_lift_near = 0.5            a hand within this many metres of another person's skeleton
                                    (close interaction) that only one located view shows (presence
                                    >= 0.5) is re-cropped in its other views from that view at the
                                    depth of the skeleton wrist, not triangulated with the weak
                                    views (in a handshake they hold the other hand), and run in that
                                    view and the next best shown (0: off) [>= 0.0]
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from appliance.bootstrap.rois import hand_rois_for_view
from appliance.bus import keys
from appliance.capture.trigger import TriggerOrder
from appliance.errors import ConfigError
from appliance.geometry import CameraGroup
from appliance.inference.crops import rgb_of
from appliance.inference.engine import EngineConfig, where_models_run
from appliance.inference.frameset import FrameSetInference, InferenceSettings, load_role_models
from appliance.inference.messages import body_view_body, face_view_body, hand_view_body
from appliance.service.base import Service, main
from appliance.service.config import Setting


class InferenceService(Service):
    """Real networks per frame set; hand RoIs of the tracked skeletons."""

    WARM_UP_KERNELS = ("appliance.geometry.camera",)  # projects through the lens model
    SETTINGS = (
        Setting("calibration", "", "calibration.json of the rig (required: camera names and the projections of "
                "the skeletons)"),
        Setting("publish_calibration", False, "publish it (true when no other service does, e.g. rendered frames)"),
        Setting("grabbers", [], "grabber sections: their end_of_stream ends the input", items=str),
        Setting("providers", "auto", '"auto" (the first of tensorrt, cuda, torch_cuda this machine has, else cpu) '
                "or a list of tensorrt, cuda, torch_cuda, cpu, torch_cpu, demanded in order: start-up fails if one "
                "is missing", type=object),
        Setting("threads", 0, "intra-op threads per model (0: one per core)", min=0),
        Setting("max_batch", 32, "largest batch per run (TensorRT profile maximum)", min=1),
        Setting("trt_cache", ".cache/trt", "TensorRT engine cache folder"),
        Setting("fp16", True, "TensorRT fp16 (and torch_cuda's)"),
        Setting("cuda_graphs", True, "torch_cuda: each batch size runs as a captured CUDA graph (a failed capture "
                "falls back to node by node, with a warning)"),
        Setting("gpu_crops", True, "tensorrt / cuda with PyTorch seeing the GPU: crops cut on the GPU and bound to "
                "ONNX Runtime in GPU memory (a failure falls back to OpenCV on the CPU, with a warning)"),
        Setting("models_dir", "", "installed models (default .cache/models, `appliance models install`)"),
        Setting("user_models", {}, 'per role {path = "x.onnx", sha256 = "..."} replacing a default (roles: '
                "person_detector, body, hand_locate, hand_keypoints, face_landmarks)"),
        Setting("body_kind", "blazepose", '"openpose": the body model is an OpenPose BODY_25-style bottom-up '
                "network (heatmaps + PAFs, appliance.inference.openpose)", choices=("blazepose", "openpose")),
        Setting("window_ms", 50.0, "live: a frame set still missing cameras this long after its first frame is "
                "run with the views that came (the others empty)", min=0.0),
        Setting("keep_frames", 8, "frame sets whose images are kept for the hand RoIs", min=1),
        Setting("await_skeletons_s", 30.0, "replay mode: run the next frame set once the skeletons of the last one "
                "came (its body crops and its hand RoIs come from them), or after this many seconds (0: do not "
                "wait)", min=0.0),
        Setting("detect_every", 30, "run the person detector on every view every N frame sets (0: only on views "
                "where tracking gives no body crop)", min=0),
        Setting("detect_same_person", 0.08, "a person detection whose centre is closer than this fraction of the "
                "larger crop side to a crop already placed (a tracked skeleton's or another detection's) is that "
                "person (was 0.25: two people side by side were one)", min=0.0),
        Setting("min_person_score", 0.2, "person detector: the least score of a detection that places a body "
                "crop (the body network's pose flag then decides whether a person is in it; was 0.5: of two people "
                "0.75 m apart the second scored 0.23-0.45 in the views that separate them and was never tracked)",
                min=0.0),
        Setting("body_crop_scale", 1.0, "side of a body crop / the projected skeleton's extent", min=0.01),
        Setting("body_consensus", "outliers", "a tracked person's BODY25 joints in 3 or more views are triangulated "
                "per joint (robustly, over view pairs); outliers: a view's joint farther than "
                "body_consensus_residual from the projection takes it; all: every joint does; off: each view its "
                "own", choices=("outliers", "all", "off")),
        Setting("body_consensus_residual", 0.02, "that distance, as a fraction of the view's body crop side", min=0.0),
        Setting("max_skeleton_age_ms", 500.0, "skeletons older than this (trigger times) place no body crops: a "
                "live system that fell behind runs the person detector instead", min=0.0),
        Setting("hand_refine", 1, "re-crop passes of each hand on its own keypoints", min=0),
        Setting("hand_crop_scale", 1.6, "side of a hand re-crop / the side of its keypoints' box", min=0.5),
        Setting("hand_multiview_views", 3, "a hand seen in at least this many views is re-cropped on its keypoints "
                "triangulated over them and reprojected (0: each view on its own keypoints)", min=0),
        Setting("hand_multiview_residual", 0.15, "in those triangulations a keypoint farther than this fraction of "
                "the hand's side from a view's point is an outlier there (each keypoint from the pair of views "
                "that explains its views best, then from the views within this)", min=0.0),
        Setting("hand_locate_views", 3, "such a hand is located (hand_landmark_lite) in this many of its views, "
                "those that show it largest (BlazePose hand size x visibility) (0: all)", min=0),
        Setting("hand_keypoint_views", 2, "and run through hand_landmark_full in this many of those: the best "
                "located (presence x size), the next also far apart (0: in every view, located or not; the "
                "best 3D hands, ~2.5x the hand cost)", min=0),
        Setting("hand_recheck", True, "a hand with a view (run or only located) farther from that triangulation "
                "than hand_multiview_residual is run in its other located views too (a third view outvotes a "
                "wrong one; two runs alone always nearly agree)"),
        Setting("hand_consensus", "unrun", "the views such a hand's network did not run in answer with its final "
                "keypoints triangulated over the views and projected there; all: every view does; off: no "
                "answer in those views", choices=("all", "unrun", "off")),
        Setting("hand_arm_gate", 1.0, "in those triangulations and view choices a view whose result's wrist is "
                "farther than this many of the hand's sides from the person's skeleton wrist is left out (the "
                "network answered with another hand in its crop: handshakes); it then answers from the views "
                "(0: no gate)", min=0.0),
        Setting("hand_lift_near", 0.5, "a hand within this many metres of another person's skeleton (close "
                "interaction) that only one located view shows (presence >= 0.5) is re-cropped in its other "
                "views from that view at the depth of the skeleton wrist, not triangulated with the weak views "
                "(in a handshake they hold the other hand), and run in that view and the next best shown (0: off)",
                min=0.0),
    )

    idle_wait_s = 0.002

    def configure(self, s):
        calib = s.get("calibration", "", str)
        if not calib:
            raise ConfigError(f"[services.{self.section}] calibration: required (the rig's calibration.json)")
        self.cameras = CameraGroup.load(calib)
        #: the calibration message, stamped with this service's name
        self.names = self.cameras.names
        self.publish_calibration = s.get("publish_calibration", False, bool)
        self.grabbers = list(s.get("grabbers", [], list))
        if not self.eos_from and self.grabbers:
            self.eos_from = self.grabbers + ["association"]
        providers = s.get("providers", "auto", object)
        cfg = EngineConfig(providers=providers, threads=s.get("threads", 0, int), max_batch=s.get("max_batch", 32, int),
                           trt_cache=s.get("trt_cache", ".cache/trt", str), fp16=s.get("fp16", True, bool),
                           cuda_graphs=s.get("cuda_graphs", True, bool), gpu_crops=s.get("gpu_crops", True, bool))
        models_dir = s.get("models_dir", "", str)
        # the frame set settings: every InferenceSettings field declared here, by the same name
        declared = {d.name for d in self.SETTINGS}
        settings = InferenceSettings(
            **{f.name: s.get(f.name) for f in dataclasses.fields(InferenceSettings)
               if f.name in declared and f.name != "user_models"},
            max_skeleton_age_s=s.get("max_skeleton_age_ms") / 1e3)
        # a missing / corrupt model or a missing provider stops the start-up here, naming it
        self.models = load_role_models(cfg, s.get("user_models", {}, dict), Path(models_dir) if models_dir else None)
        self.infer = FrameSetInference(self.models, settings)
        self.window_s = s.get("window_ms", 50.0, float) / 1e3
        self.keep_frames = s.get("keep_frames", 8, int)
        self.await_s = s.get("await_skeletons_s", 30.0, float)
        self._ready: list[int] = []                   # replay: complete frame sets waiting their turn
        self._awaiting: tuple[int, float] | None = None   # replay: (seq, time run) whose skeletons are awaited
        self._pending: dict[int, dict] = {}          # seq -> {camera: (image, t_trigger)}
        self._first_seen: dict[int, float] = {}
        # seq -> (images, t_trigger, body results): the hand crops of a frame come from its own body landmarks
        self._images: OrderedDict[int, tuple[list, int, list]] = OrderedDict()
        self._order = TriggerOrder()                  # late frames, and a trigger numbering that starts over
        self._ended: set[str] = set()
        self._eos_sent = False
        self.n_body = self.n_face = self.n_hand = 0
        for role, m in self.models.items():
            self.log.info("role %s: %s on %s", role, m.path.name, m.provider)

    def setup(self):
        rig = self.rig
        self.pub_body = self.publisher(keys.body_detections(rig), "body_detections")
        self.pub_face = self.publisher(keys.face_detections(rig), "face_detections")
        self.pub_hand = self.publisher(keys.hand_detections(rig), "hand_detections")
        self.pub_eos = self.publisher(keys.end_of_stream(rig), "end_of_stream", control=True)
        self.calib_source = self.serve_calibration(self.cameras) if self.publish_calibration else None
        for name in self.names:
            self.subscribe(keys.camera_frame(rig, name), "camera_frame", self._on_frame)
        self.subscribe(keys.skeletons(rig), "skeletons", self._on_skeletons)

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        body["providers"] = {role: m.provider for role, m in self.models.items()}
        body["batches"] = self.infer.timings()
        n = max(1, self.n_body)
        body["frame_sets"] = self.n_body
        body["trigger_restarts"] = self._order.restarts
        body["crops_per_frame_set"] = {role: round(m.spent["crops"] / n, 2) for role, m in self.models.items()}
        body.update(where_models_run(self.models))
        return body

    # -- frames -> body + faces -----------------------------------------------------------------
    def _on_frame(self, body: dict, key: str) -> None:
        cam, seq = body["camera"], int(body["seq"])
        if cam not in self.names:
            raise ConfigError(f"camera_frame from unknown camera {cam!r} (rig has {self.names})")
        verdict = self._order.classify(seq, int(body["t_trigger_ns"]))
        if verdict == "late":
            self.dropped += 1            # late frame of a set already run
            return
        if verdict == "restart":
            self._numbering_restarted(seq)
        entry = self._pending.setdefault(seq, {})
        self._first_seen.setdefault(seq, time.monotonic())
        entry[cam] = (rgb_of(body["image"], body["encoding"]), int(body["t_trigger_ns"]))
        if len(entry) == len(self.names):
            if self.mode == "live":
                self._run_frame_set(seq)
            else:
                self._queue(seq)

    def _numbering_restarted(self, seq: int) -> None:
        """The trigger numbering started over (a trigger box restarted, appliance.capture.trigger.
        TriggerOrder): the old numbering's waiting sets and kept images are dropped, and frames
        are taken in the new one's order from ``seq`` on."""
        self.log.warning("trigger numbering started over (seq %d after %s): %d waiting frame sets of the "
                         "old numbering dropped", seq, self._order.last_seq, len(self._pending))
        self.dropped += len(self._pending)
        self._pending.clear()
        self._first_seen.clear()
        self._images.clear()
        self._ready.clear()
        self._awaiting = None
        self._order.reset()

    # -- replay: one frame set at a time, each after the skeletons of the one before ------------
    def _queue(self, seq: int) -> None:
        if seq not in self._ready:
            self._ready.append(seq)
            self._ready.sort()
        self._run_ready()

    def _run_ready(self) -> None:
        while self._ready:
            if self._awaiting is not None and self.await_s > 0 \
                    and time.monotonic() - self._awaiting[1] < self.await_s:
                return
            seq = self._ready.pop(0)
            if seq in self._pending:
                self._run_frame_set(seq)

    def _run_frame_set(self, seq: int) -> None:
        entry = self._pending.pop(seq)
        self._first_seen.pop(seq, None)
        for old in [s for s in self._pending if s < seq]:    # older sets can no longer complete
            self.dropped += 1
            self._pending.pop(old)
            self._first_seen.pop(old, None)
        self._order.handled(seq, min(t for _, t in entry.values()))
        self._ready = [r for r in self._ready if r > seq]
        if self.mode != "live":
            self._awaiting = (seq, time.monotonic())
        if self.calib_source is not None:
            self.calib_source.put_before_first()
        t_trigger = min(t for _, t in entry.values())
        blank = None
        images = []
        for cam in self.cameras:
            if cam.name in entry:
                images.append(entry[cam.name][0])
            else:                                              # missing view: nothing seen there
                blank = blank if blank is not None else np.zeros((cam.height, cam.width, 3), np.uint8)
                images.append(blank)
        bodies = self.infer.body(images, list(self.cameras), t_trigger)
        faces = self.infer.faces(images, bodies)
        self._images[seq] = (images, t_trigger, bodies)
        while len(self._images) > self.keep_frames:
            self._images.popitem(last=False)
        self.pub_body.put({"frame": seq, "seq": seq, "timestamp_ns": t_trigger,
                           "views": [body_view_body(n, b) for n, b in zip(self.names, bodies)]})
        self.pub_face.put({"frame": seq, "seq": seq, "timestamp_ns": t_trigger,
                           "views": [face_view_body(n, f) for n, f in zip(self.names, faces)]})
        self.n_body += 1
        self.n_face += 1

    # -- skeletons -> hand RoIs -> hands ----------------------------------------------------------
    def _on_skeletons(self, body: dict, key: str) -> None:
        frame = int(body["frame"])
        people = body["people"]
        ids = np.array([int(p["id"]) for p in people], dtype=np.int64)
        joints = np.stack([np.asarray(p["joints"], float) for p in people]) if people else np.zeros((0, 25, 4))
        j3 = joints[..., :3].copy()
        j3[joints[..., 3] <= 0] = np.nan
        self.infer.set_skeletons(j3, ids, int(body["timestamp_ns"]))
        if self._awaiting is not None and frame >= self._awaiting[0]:
            self._awaiting = None
        kept = self._images.get(frame)
        if kept is None:
            self.dropped += 1            # its images are gone (live mode fell behind): no answer
            return
        images, t_trigger, bodies = kept
        rois = [hand_rois_for_view(cam, j3, ids) for cam in self.cameras]
        answers = self.infer.hands(images, rois, bodies, self.cameras)
        self.pub_hand.put({"frame": frame, "seq": frame, "timestamp_ns": t_trigger,
                           "views": [hand_view_body(n, a) for n, a in zip(self.names, answers)]})
        self.n_hand += 1
        self._run_ready()

    # -- end of stream ------------------------------------------------------------------------------
    def on_end_of_stream(self, body: dict) -> None:
        if body["source"] in self.grabbers:
            self._ended.add(body["source"])

    def tick(self) -> bool:
        now = time.monotonic()
        if self.mode == "live":
            if self.calib_source is not None:
                self.calib_source.put_due()
            for seq in sorted(s for s, t0 in self._first_seen.items() if now - t0 > self.window_s):
                if seq in self._pending:
                    self._run_frame_set(seq)
        # on_end_of_stream comes once a grabber's announced frames were handled, or after the
        # base's grace period when some never came: run the frame sets still waiting, then end
        self._run_ready()
        if not self._eos_sent and self.grabbers and set(self.grabbers) <= self._ended:
            if self.mode == "live":
                for seq in sorted(self._pending):
                    self._run_frame_set(seq)
            else:                            # incomplete sets too, in turn (missing views empty)
                for seq in sorted(self._pending):
                    self._queue(seq)
                if self._ready:
                    return False
            self._eos_sent = True
            for pub, n in ((self.pub_body, self.n_body), (self.pub_face, self.n_face)):
                self.pub_eos.put({"source": self.section, "stream": pub.key, "frames": n})
            self.log.info("end of stream after %d frame sets", self.n_body)
            return True
        return False

    def on_streams_ended(self) -> None:
        self.pub_eos.put({"source": self.section, "stream": self.pub_hand.key, "frames": self.n_hand})
        self.log.info("end of the hand stream after %d answers", self.n_hand)


if __name__ == "__main__":
    sys.exit(main(InferenceService))
