"""Bootstrap: gives the hand boxes found in skeleton RoIs to (person, side) -- double-check NMS.

The hand half of the paper's bootstrapping (appliance.bootstrap): the association publishes
tracked skeletons; the hand detector (the inference service, or the sim detector) answers the
coarse RoIs around their hands with boxes, keypoints and a pose regression per RoI; this
service scores every (RoI, box) pair with the cross-modality (zeta) and cross-scale (xi)
consistency, keeps at most one box per RoI and one RoI per box, and publishes per person and
side the kept box of every view, plus the pose regression of the best view.

Inputs:
    mocap/<rig>/calibration           calibration (subscription; at start-up also queried)
    mocap/<rig>/detections/body       body_detections: the 2D wrist candidates (for xi)
    mocap/<rig>/skeletons             skeletons with ``assignment``: which wrist candidate is whose
    mocap/<rig>/detections/hands      hand_detections whose hands carry ``roi``
    mocap/<rig>/control/eos           end_of_stream of detections/hands -> forwarded for hands
Outputs:
    mocap/<rig>/hands                 hand_associations: per (track id, side) the kept box,
                                      keypoints (px), zeta, xi of each view; best pose regression
    mocap/<rig>/control/eos           end_of_stream (stream = hands key)
Settings ([services.bootstrap]):
    iou_threshold = 0.5               NMS IoU above which a box is the same hand (the paper's 0.5)
    min_score = 0.0                   zeta + xi below which a RoI keeps no box
    buffer_frames = 64                frames of skeletons / body detections kept while the hands
                                      of that frame are awaited (older ones are dropped)
A hand_detections message whose frame has no skeletons (yet) waits up to buffer_frames frames;
one whose cameras do not match the calibration is rejected (counted).
"""

from __future__ import annotations

import sys
from collections import OrderedDict

import numpy as np

from appliance.bootstrap.hand_association import body_wrists_2d, double_check_nms
from appliance.bootstrap.rois import wrist_index
from appliance.bus import keys
from appliance.bus.convert import cameras_from_body, hand_associations_body, hand_candidates_from_view
from appliance.bus.schemas import MessageError
from appliance.service.base import Service, main


class BootstrapService(Service):
    """Hand association (double-check NMS) of the hand detections of tracked skeletons."""

    def configure(self, s):
        self.iou_threshold = s.get("iou_threshold", 0.5, float)
        self.min_score = s.get("min_score", 0.0, float)
        self.buffer_frames = max(1, s.get("buffer_frames", 64, int))
        self.cameras = None
        self._skeletons: OrderedDict[int, dict] = OrderedDict()
        self._body: OrderedDict[int, dict] = OrderedDict()
        self._waiting: OrderedDict[int, dict] = OrderedDict()
        self._published = 0

    def setup(self):
        rig = self.rig
        self.subscribe_calibration(self.on_calibration)
        self.subscribe(keys.body_detections(rig), "body_detections", self.on_body)
        self.subscribe(keys.skeletons(rig), "skeletons", self.on_skeletons)
        self.subscribe(keys.hand_detections(rig), "hand_detections", self.on_hands)
        self.pub = self.publisher(keys.hand_associations(rig), "hand_associations")
        self.pub_eos = self.publisher(keys.end_of_stream(rig), "end_of_stream", control=True)

    def on_calibration(self, body, key):
        self.cameras = cameras_from_body(body)

    def _keep(self, store: OrderedDict, frame: int, body: dict) -> None:
        store[frame] = body
        while len(store) > self.buffer_frames:
            store.popitem(last=False)

    def on_body(self, body, key):
        self._keep(self._body, body["frame"], body)

    def on_skeletons(self, body, key):
        self._keep(self._skeletons, body["frame"], body)
        waiting = self._waiting.pop(body["frame"], None)
        if waiting is not None:
            self._process(waiting)

    def on_hands(self, body, key):
        if body["frame"] not in self._skeletons:
            self._keep(self._waiting, body["frame"], body)
            return
        self._process(body)

    def _process(self, hands):
        if self.cameras is None:
            raise MessageError("hand_detections", "", "no calibration received yet")
        names = [v["camera"] for v in hands["views"]]
        if names != self.cameras.names:
            raise MessageError("hand_detections", "views",
                               f"cameras {names} do not match the calibration {self.cameras.names}")
        frame = hands["frame"]
        skel = self._skeletons[frame]
        det = self._body.get(frame)
        ids = [p["id"] for p in skel["people"]]
        joints = np.array([p["joints"] for p in skel["people"]]).reshape(-1, 25, 4)
        assignment = skel.get("assignment")
        views = []
        for v, (cam, view) in enumerate(zip(self.cameras, hands["views"])):
            cand, owner = [np.zeros((0, 3))] * 2, [np.zeros(0, np.int64)] * 2
            if det is not None and assignment is not None and v < len(det["views"]) and v < len(assignment):
                cand = [np.asarray(det["views"][v]["joints"][wrist_index(s)]).reshape(-1, 3) for s in (0, 1)]
                owner = [np.asarray(assignment[v][wrist_index(s)]) for s in (0, 1)]
            wrists = body_wrists_2d(cam, ids, joints, cand, owner)
            c, used = hand_candidates_from_view(view, wrists)
            views.append((used, double_check_nms(c, self.iou_threshold, self.min_score)))
        self.pub.put(hand_associations_body(frame, hands["timestamp_ns"], self.cameras.names, views))
        self._published += 1

    def on_end_of_stream(self, body):
        if body["stream"] == keys.hand_detections(self.rig):
            for frame in list(self._waiting):
                self.log.warning("frame %d: hand detections without skeletons, not associated", frame)
            self._waiting.clear()
            self.pub_eos.put({"source": self.section, "stream": self.pub.key, "frames": self._published})


if __name__ == "__main__":
    sys.exit(main(BootstrapService))
