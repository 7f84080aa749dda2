"""Rerun logging of the rig, 2D detections and tracked 3D skeletons (rerun-sdk 0.41).

Entity layout (world frame: metres, right-handed, z up; the ``frame`` sequence timeline):

    world                              ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/cams/<camera>                Transform3D camera-from-world (x_cam = R X + t) +
                                       Pinhole (K, image size, RDF = OpenCV axes) (static)
    world/cams/<camera>/detections     Points2D: every BODY25 candidate of the view, pixels,
                                       keypoint ids = joint index (labels from the annotation);
                                       with the association's assignment: coloured per track
                                       id (unassigned: small, grey)
    world/cams/<camera>/bones          LineStrips2D: each person's 2D bones, per track colour
    world/cams/<camera>/hands          Boxes2D: hand boxes kept by the bootstrapping, labelled
                                       "<id> L/R" (zeta + xi), per track colour
    world/cams/<camera>/hand_keypoints Points2D: their 21 keypoints
    world/cams/<camera>/faces          Boxes2D: face boxes given to people, labelled "<id>"
    world/cams/<camera>/face_landmarks Points2D: their 68 landmarks
    world/skeletons/joints             Points3D: joints of all people, coloured per track
    world/skeletons/bones              LineStrips3D: one strip per bone, coloured per track
    world/skeletons/ids                Points3D at each neck/root with the label "id N"

``RerunLog(rrd_path=...)`` writes a .rrd file; ``RerunLog(spawn=True)`` opens a viewer;
``RerunLog(connect_url=...)`` streams to a running viewer (rerun+http://127.0.0.1:9876/proxy).
"""

from __future__ import annotations

import colorsys

import numpy as np

from appliance.skeletons import body25

#: BODY25 bones (child, parent) from the joint tree
BONES: tuple[tuple[int, int], ...] = tuple((j, p) for j, p in enumerate(body25.PARENTS) if p >= 0)


def track_color(track_id: int) -> tuple[int, int, int]:
    """A stable, well-separated RGB colour (0-255) for a track id (golden-ratio hues)."""
    h = (0.61803398875 * (int(track_id) + 1)) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.75, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


class RerunLog:
    """One rerun recording: call :meth:`log_rig` once, then per frame the other loggers."""

    def __init__(
        self,
        application_id: str = "mocap_appliance",
        rrd_path: str | None = None,
        spawn: bool = False,
        connect_url: str | None = None,
    ):
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream(application_id)
        if rrd_path:
            self.rec.save(str(rrd_path))
        elif connect_url:
            self.rec.connect_grpc(connect_url)
        elif spawn:
            self.rec.spawn()
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._log_annotation()

    def _log_annotation(self) -> None:
        rr = self.rr
        desc = rr.ClassDescription(
            info=rr.AnnotationInfo(id=0, label="BODY25"),
            keypoint_annotations=[rr.AnnotationInfo(id=i, label=n) for i, n in enumerate(body25.JOINT_NAMES)],
            keypoint_connections=list(BONES),
        )
        self.rec.log("world", rr.AnnotationContext([desc]), static=True)

    def set_frame(self, frame: int) -> None:
        self.rec.set_time("frame", sequence=int(frame))

    def log_rig(self, cameras) -> None:
        """Cameras (appliance.geometry.CameraGroup) as posed pinholes (static)."""
        rr = self.rr
        for cam in cameras:
            path = f"world/cams/{cam.name}"
            self.rec.log(
                path,
                rr.Transform3D(
                    translation=cam.t, mat3x3=cam.R, relation=rr.TransformRelation.ChildFromParent
                ),
                static=True,
            )
            self.rec.log(
                path,
                rr.Pinhole(
                    image_from_camera=cam.K,
                    resolution=[cam.width, cam.height],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.5,
                ),
                static=True,
            )

    def log_detections(self, camera_name: str, view, person_ids=None) -> None:
        """One view's BODY25 candidates (ViewDetections, pixels) in image space.

        With ``person_ids`` (per joint, (n_j,) ints aligned with ``view.joints``; -1 = none,
        e.g. the association's ``last_assignment``) candidates get their person's track colour
        (unassigned ones grey) and each person's 2D bones are drawn; otherwise the annotation
        context colours them per joint.
        """
        rr = self.rr
        joints = [np.asarray(c) for c in view.joints]
        counts = [len(c) for c in joints]
        n = sum(counts)
        positions = np.concatenate([c[:, :2] for c in joints if len(c)]) if n else np.zeros((0, 2))
        kp = np.repeat(np.arange(len(joints)), counts)
        path = f"world/cams/{camera_name}"
        if person_ids is None:
            self.rec.log(
                f"{path}/detections",
                rr.Points2D(positions, class_ids=np.zeros(n, dtype=np.int64), keypoint_ids=kp, radii=3.0),
            )
            return
        ids = [np.asarray(a).reshape(-1) for a in person_ids]
        if [len(a) for a in ids] != counts:
            raise ValueError(f"camera {camera_name}: person ids {[len(a) for a in ids]} do not match candidates {counts}")
        owner = np.concatenate(ids) if n else np.zeros(0, dtype=np.int64)
        colors = np.array([track_color(int(o)) if o >= 0 else (128, 128, 128) for o in owner], dtype=np.uint8).reshape(-1, 3)
        radii = np.where(owner >= 0, 4.0, 2.0).astype(np.float32)
        self.rec.log(
            f"{path}/detections",
            rr.Points2D(positions, colors=colors, radii=radii, class_ids=np.zeros(n, dtype=np.int64), keypoint_ids=kp),
        )
        # 2D bones: per person, the first candidate it owns of each joint
        first: dict[tuple[int, int], int] = {}
        for i in np.flatnonzero(owner >= 0):
            first.setdefault((int(owner[i]), int(kp[i])), int(i))
        strips, strip_cols = [], []
        for pid in sorted({p for p, _ in first}):
            for a, b in BONES:
                ia, ib = first.get((pid, a)), first.get((pid, b))
                if ia is not None and ib is not None:
                    strips.append(positions[[ia, ib]])
                    strip_cols.append(track_color(pid))
        # one (n, 2, 2) array: rerun converts a list of small arrays ~6x slower
        strips_arr = np.array(strips, dtype=np.float32).reshape(-1, 2, 2)
        self.rec.log(f"{path}/bones", rr.LineStrips2D(strips_arr, colors=strip_cols or None, radii=1.5))

    def log_parts(self, kind: str, cameras: list[str], parts: list[tuple[int, str, str, np.ndarray, np.ndarray]]
                  ) -> None:
        """Hand or face boxes of one frame in image space (pixels), every camera of the rig.

        ``kind``: "hands" or "faces" (entity names above); ``parts``: (track id, camera, label,
        box (4,) x0 y0 x1 y1, keypoints (K, >=2)). Cameras without parts are cleared.
        """
        rr = self.rr
        points = "hand_keypoints" if kind == "hands" else "face_landmarks"
        for cam in cameras:
            mine = [p for p in parts if p[1] == cam]
            boxes = np.array([p[3] for p in mine], dtype=np.float32).reshape(-1, 4)
            cols = [track_color(p[0]) for p in mine]
            self.rec.log(f"world/cams/{cam}/{kind}", rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY,
                                                               colors=cols or None, labels=[p[2] for p in mine] or None))
            kps = [np.asarray(p[4], dtype=np.float32)[:, :2] for p in mine]
            pts = np.concatenate(kps) if kps else np.zeros((0, 2), np.float32)
            kcols = [c for c, k in zip(cols, kps) for _ in range(len(k))]
            self.rec.log(f"world/cams/{cam}/{points}", rr.Points2D(pts, colors=kcols or None, radii=1.5))

    def log_skeletons(self, people) -> None:
        """People as (id, joints (25, 4) metres + confidence) pairs, coloured per track id."""
        rr = self.rr
        joint_pts, joint_cols, strips, strip_cols, id_pts, id_labels, id_cols = [], [], [], [], [], [], []
        for pid, joints in people:
            joints = np.asarray(joints, dtype=np.float64)
            ok = (joints[:, 3] > 0) & np.all(np.isfinite(joints[:, :3]), axis=1)
            col = track_color(pid)
            joint_pts.append(joints[ok, :3])
            joint_cols += [col] * int(ok.sum())
            for a, b in BONES:
                if ok[a] and ok[b]:
                    strips.append(joints[[a, b], :3])
                    strip_cols.append(col)
            anchor = next((j for j in (1, 8, 0) if ok[j]), None)
            if anchor is not None:
                id_pts.append(joints[anchor, :3] + np.array([0.0, 0.0, 0.25]))
                id_labels.append(f"id {pid}")
                id_cols.append(col)
        pts = np.concatenate(joint_pts) if joint_pts else np.zeros((0, 3))
        self.rec.log("world/skeletons/joints", rr.Points3D(pts, colors=joint_cols or None, radii=0.02))
        strips_arr = np.array(strips, dtype=np.float32).reshape(-1, 2, 3)
        self.rec.log("world/skeletons/bones", rr.LineStrips3D(strips_arr, colors=strip_cols or None, radii=0.01))
        self.rec.log(
            "world/skeletons/ids",
            rr.Points3D(np.array(id_pts).reshape(-1, 3), labels=id_labels or None, colors=id_cols or None, radii=0.001),
        )

    def flush(self) -> None:
        self.rec.flush()

    def close(self) -> None:
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
