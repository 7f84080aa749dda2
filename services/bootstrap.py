"""Bootstrap: gives hand boxes to (person, side) and face detections to people.

The paper's hand and face bootstrapping (appliance.bootstrap). Hands: the association publishes
tracked skeletons; the hand detector (the inference service, or the sim detector) answers the
coarse RoIs around their hands with boxes, keypoints and a pose regression per RoI; this
service scores every (RoI, box) pair with the cross-modality (zeta) and cross-scale (xi)
consistency, keeps at most one box per RoI and one RoI per box, and publishes per person and
side the kept box of every view, plus the pose regression of the best view. Faces: the face
detections of the frame (no identity) go to the skeletons whose face RoI holds them, by the
cross-scale consistency of the body's nose and eyes with the landmarks.

Inputs:
    mocap/<rig>/calibration           calibration (subscription; at start-up also queried)
    mocap/<rig>/detections/body       body_detections: the 2D wrist candidates (for xi)
    mocap/<rig>/skeletons             skeletons with ``assignment``: which wrist candidate is whose
    mocap/<rig>/detections/hands      hand_detections whose hands carry ``roi``
    mocap/<rig>/detections/face       face_detections
    mocap/<rig>/control/eos           end_of_stream of detections/hands, detections/face (and
                                      skeletons): forwarded for hands and faces, together, once
                                      both inputs ended and no frame waits for its skeletons
Outputs:
    mocap/<rig>/hands                 hand_associations: per (track id, side) the kept box,
                                      keypoints (px), zeta, xi of each view; best pose regression
    mocap/<rig>/faces                 face_associations: per track id the face box, 68 landmarks
                                      (px) and xi of each view
    mocap/<rig>/control/eos           end_of_stream (stream = hands key, faces key)
Settings ([services.bootstrap]):
    iou_threshold = 0.5   NMS IoU above which a box is the same hand (the paper's 0.5) [0.0..1.0]
    min_score = 0.0       zeta + xi below which a RoI keeps no box [>= 0.0]
    face_radius_m = 0.15  sphere radius (metres) of the face RoIs around the head [0.001..2.0]
    face_min_score = 0.0  xi below which a person takes no face (0: any xi > 0) [>= 0.0]
    buffer_frames = 64    live mode: frames of skeletons / body detections kept while their hands
                          and faces are awaited, and of hands / faces waiting for their skeletons
                          (older ones are dropped and counted); replay mode keeps every frame until
                          it is done [1..100000]
A hand or face message whose frame has no skeletons (yet) waits for them; one whose cameras do
not match the calibration is rejected (counted). A frame's skeletons and body detections are
released once its hands and faces have been associated. When the trigger numbering starts over
(a trigger box restarted: body detections with a lower frame number triggered later,
appliance.capture.trigger.TriggerOrder) what the old numbering left waiting is dropped, so a
reused frame number pairs nothing across the two.
"""

from __future__ import annotations

import sys
from collections import OrderedDict

import numpy as np

from appliance.bootstrap.body_points import body_points_2d
from appliance.bootstrap.face_association import BODY_FACE_JOINTS, associate_faces, face_candidates
from appliance.bootstrap.hand_association import body_wrists_2d, double_check_nms
from appliance.bootstrap.rois import face_rois_for_view, wrist_index
from appliance.bus import keys
from appliance.bus.convert import (
    cameras_from_body, face_associations_body, hand_associations_body, hand_candidates_from_view,
)
from appliance.bus.schemas import MessageError
from appliance.capture.trigger import TriggerOrder
from appliance.service.base import Service, main
from appliance.service.config import Setting


class BootstrapService(Service):
    """Hand (double-check NMS) and face association of the detections of tracked skeletons."""

    WARM_UP_KERNELS = ("appliance.geometry.camera",)  # projects through the lens model
    SETTINGS = (
        Setting("iou_threshold", 0.5, "NMS IoU above which a box is the same hand (the paper's 0.5)", min=0.0, max=1.0),
        Setting("min_score", 0.0, "zeta + xi below which a RoI keeps no box", min=0.0),
        Setting("face_radius_m", 0.15, "sphere radius (metres) of the face RoIs around the head", min=0.001, max=2.0),
        Setting("face_min_score", 0.0, "xi below which a person takes no face (0: any xi > 0)", min=0.0),
        Setting("buffer_frames", 64, "live mode: frames of skeletons / body detections kept while their hands "
                "and faces are awaited, and of hands / faces waiting for their skeletons (older ones are "
                "dropped and counted); replay mode keeps every frame until it is done", min=1, max=100000),
    )

    def configure(self, s):
        self.iou_threshold = s.get("iou_threshold", 0.5, float)
        self.min_score = s.get("min_score", 0.0, float)
        self.face_radius_m = s.get("face_radius_m", 0.15, float)
        self.face_min_score = s.get("face_min_score", 0.0, float)
        self.buffer_frames = max(1, s.get("buffer_frames", 64, int))
        self.cameras = None
        self._skeletons: OrderedDict[int, dict] = OrderedDict()
        self._body: OrderedDict[int, dict] = OrderedDict()
        self._waiting = {"hands": OrderedDict(), "faces": OrderedDict()}
        self._published = {"hands": 0, "faces": 0}
        self._frames_done: dict[int, set[str]] = {}
        self._order = TriggerOrder()      # a trigger numbering that starts over (body detections)
        self._ended: set[str] = set()
        self._skeletons_ended = False
        self._finished = False

    def setup(self):
        rig = self.rig
        self.subscribe_calibration(self.on_calibration)
        self.subscribe(keys.body_detections(rig), "body_detections", self.on_body)
        self.subscribe(keys.skeletons(rig), "skeletons", self.on_skeletons)
        self.subscribe(keys.hand_detections(rig), "hand_detections", self.on_hands)
        self.subscribe(keys.face_detections(rig), "face_detections", self.on_faces)
        self.pub = self.publisher(keys.hand_associations(rig), "hand_associations")
        self.pub_faces = self.publisher(keys.face_associations(rig), "face_associations")
        self.pub_eos = self.publisher(keys.end_of_stream(rig), "end_of_stream", control=True)

    def on_calibration(self, body, key):
        self.cameras = cameras_from_body(body)

    def _keep(self, store: OrderedDict, frame: int, body: dict) -> None:
        store[frame] = body
        while self.mode == "live" and len(store) > self.buffer_frames:
            store.popitem(last=False)
            self.dropped += 1

    def _done(self, frame: int, kind: str) -> None:
        """Release a frame's skeletons and body detections once its hands and faces are done."""
        done = self._frames_done.setdefault(frame, set())
        done.add(kind)
        if done >= {"hands", "faces"}:
            self._skeletons.pop(frame, None)
            self._body.pop(frame, None)
            del self._frames_done[frame]
        while len(self._frames_done) > 4 * self.buffer_frames and self.mode == "live":
            self._frames_done.pop(next(iter(self._frames_done)))

    def on_body(self, body, key):
        frame, t_ns = int(body["frame"]), int(body["timestamp_ns"])
        if self._order.classify(frame, t_ns) == "restart":
            self._numbering_restarted(frame, t_ns)
        self._order.handled(frame, t_ns)
        self._keep(self._body, body["frame"], body)

    def _numbering_restarted(self, frame: int, t_ns: int) -> None:
        """The trigger numbering started over (appliance.capture.trigger.TriggerOrder): what the
        old numbering left waiting -- messages captured before this frame by more than the
        order's margin -- goes, so that a frame number used again never pairs one frame's
        skeletons with another frame's hands or faces."""
        cut = t_ns - self._order.margin_ns
        gone = 0
        for store in (self._skeletons, self._body, *self._waiting.values()):
            for f in [f for f, b in store.items() if int(b["timestamp_ns"]) < cut]:
                del store[f]
                gone += 1
        kept = set(self._skeletons) | set(self._body)
        for f in [f for f in self._frames_done if f not in kept]:
            del self._frames_done[f]
        self.dropped += gone
        self.log.warning("trigger numbering started over (frame %d after %s): %d waiting messages of the old "
                         "numbering dropped", frame, self._order.last_seq, gone)
        self._order.reset()

    def on_skeletons(self, body, key):
        self._keep(self._skeletons, body["frame"], body)
        for kind, handler in (("faces", self._process_faces), ("hands", self._process_hands)):
            waiting = self._waiting[kind].pop(body["frame"], None)
            if waiting is not None:
                handler(waiting)
        self._maybe_finish()

    def on_hands(self, body, key):
        if body["frame"] not in self._skeletons:
            self._keep(self._waiting["hands"], body["frame"], body)
            return
        self._process_hands(body)

    def on_faces(self, body, key):
        if body["frame"] not in self._skeletons:
            self._keep(self._waiting["faces"], body["frame"], body)
            return
        self._process_faces(body)

    def _frame_people(self, msg: dict, type_name: str):
        """(skeletons, body detections or None, ids, (P, 25, 4) joints) of ``msg``'s frame."""
        if self.cameras is None:
            raise MessageError(type_name, "", "no calibration received yet")
        names = [v["camera"] for v in msg["views"]]
        if names != self.cameras.names:
            raise MessageError(type_name, "views", f"cameras {names} do not match the calibration {self.cameras.names}")
        skel = self._skeletons[msg["frame"]]
        ids = [p["id"] for p in skel["people"]]
        joints = np.array([p["joints"] for p in skel["people"]]).reshape(-1, 25, 4)
        return skel, self._body.get(msg["frame"]), ids, joints

    @staticmethod
    def _assigned(skel: dict, det: dict | None, v: int, joints: tuple[int, ...]):
        """Per joint, the view's 2D candidates (n, 3) and their person ids (n,) (empty if unknown)."""
        assignment = skel.get("assignment")
        if det is None or assignment is None or v >= len(det["views"]) or v >= len(assignment):
            return [np.zeros((0, 3))] * len(joints), [np.zeros(0, np.int64)] * len(joints)
        return ([np.asarray(det["views"][v]["joints"][j]).reshape(-1, 3) for j in joints],
                [np.asarray(assignment[v][j]) for j in joints])

    def _process_hands(self, hands):
        skel, det, ids, joints = self._frame_people(hands, "hand_detections")
        wrists = (wrist_index(0), wrist_index(1))
        views = []
        for v, (cam, view) in enumerate(zip(self.cameras, hands["views"])):
            cand, owner = self._assigned(skel, det, v, wrists)
            c, used = hand_candidates_from_view(view, body_wrists_2d(cam, ids, joints, cand, owner))
            views.append((used, double_check_nms(c, self.iou_threshold, self.min_score)))
        self.pub.put(hand_associations_body(hands["frame"], hands["timestamp_ns"], self.cameras.names, views))
        self._published["hands"] += 1
        self._done(hands["frame"], "hands")

    def _process_faces(self, faces):
        skel, det, ids, joints = self._frame_people(faces, "face_detections")
        views = []
        for v, (cam, view) in enumerate(zip(self.cameras, faces["views"])):
            cand, owner = self._assigned(skel, det, v, BODY_FACE_JOINTS)
            points = body_points_2d(cam, ids, joints, BODY_FACE_JOINTS, cand, owner)
            found = view["faces"]
            boxes = np.array([f["box"] for f in found], np.float64).reshape(-1, 4)
            lms = np.array([f["keypoints"] for f in found], np.float64).reshape(-1, 68, 3)
            rois = face_rois_for_view(cam, joints, ids, self.face_radius_m)
            views.append((found, associate_faces(face_candidates(rois, boxes, lms, points), self.face_min_score)))
        self.pub_faces.put(face_associations_body(faces["frame"], faces["timestamp_ns"], self.cameras.names, views))
        self._published["faces"] += 1
        self._done(faces["frame"], "faces")

    def on_end_of_stream(self, body):
        # Faces end with the body detections, before their skeletons (and the hands, which
        # answer the skeletons) have come: both end-of-streams go out together, once both
        # inputs ended and nothing waits for skeletons any more (or the skeletons ended too).
        stream = body["stream"]
        if stream == keys.hand_detections(self.rig):
            self._ended.add("hands")
        elif stream == keys.face_detections(self.rig):
            self._ended.add("faces")
        elif stream == keys.skeletons(self.rig):
            self._skeletons_ended = True
        self._maybe_finish()

    def _maybe_finish(self) -> None:
        if self._finished or self._ended != {"hands", "faces"}:
            return
        if any(self._waiting.values()) and not self._skeletons_ended:
            return
        for kind in ("faces", "hands"):
            for frame in list(self._waiting[kind]):
                self.log.warning("frame %d: %s detections without skeletons, not associated", frame, kind[:-1])
            self._waiting[kind].clear()
        self._finished = True
        for kind, pub in (("faces", self.pub_faces), ("hands", self.pub)):
            self.pub_eos.put({"source": self.section, "stream": pub.key, "frames": self._published[kind]})


if __name__ == "__main__":
    sys.exit(main(BootstrapService))
