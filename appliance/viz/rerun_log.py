"""Rerun logging of the rig, 2D detections and tracked 3D skeletons (rerun-sdk 0.41).

Entity layout (world frame: metres, right-handed, z up; the ``frame`` sequence timeline):

    world                              ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/cams/<camera>                Transform3D camera-from-world (x_cam = R X + t) +
                                       Pinhole (K, image size, RDF = OpenCV axes) (static)
    world/cams/<camera>/detections     Points2D: every BODY25 candidate of the view, pixels,
                                       keypoint ids = joint index (labels from the annotation)
    world/cams/<camera>/people         Points2D: candidates the association gave to a person,
                                       coloured per track id
    world/cams/<camera>/bones          LineStrips2D: those people's 2D bones, per track colour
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

    def log_detections(self, camera_name: str, view) -> None:
        """One view's BODY25 candidates (ViewDetections, pixels) in image space."""
        pts, kp = [], []
        for j, cand in enumerate(view.joints):
            if len(cand):
                pts.append(np.asarray(cand)[:, :2])
                kp.append(np.full(len(cand), j))
        positions = np.concatenate(pts) if pts else np.zeros((0, 2))
        ids = np.concatenate(kp) if kp else np.zeros(0, dtype=int)
        self.rec.log(
            f"world/cams/{camera_name}/detections",
            self.rr.Points2D(positions, class_ids=np.zeros(len(ids), dtype=int), keypoint_ids=ids, radii=3.0),
        )

    def log_assigned_detections(self, camera_name: str, view, person_ids) -> None:
        """One view's candidates coloured by the person the association gave them to.

        ``person_ids``: per joint, (n_j,) ints (-1: unassigned), aligned with ``view.joints``.
        """
        rr = self.rr
        pts, cols, labels = [], [], []
        per_person: dict[int, dict[int, np.ndarray]] = {}
        for j, (cand, ids) in enumerate(zip(view.joints, person_ids)):
            cand = np.asarray(cand)
            ids = np.asarray(ids).reshape(-1)
            if len(ids) != len(cand):
                raise ValueError(f"camera {camera_name} joint {j}: {len(ids)} ids for {len(cand)} candidates")
            for i in np.flatnonzero(ids >= 0):
                pid = int(ids[i])
                pts.append(cand[i, :2])
                cols.append(track_color(pid))
                labels.append(str(pid))
                per_person.setdefault(pid, {}).setdefault(j, cand[i, :2])
        strips, strip_cols = [], []
        for pid, joints in per_person.items():
            for a, b in BONES:
                if a in joints and b in joints:
                    strips.append(np.stack([joints[a], joints[b]]))
                    strip_cols.append(track_color(pid))
        self.rec.log(
            f"world/cams/{camera_name}/people",
            rr.Points2D(np.array(pts).reshape(-1, 2), colors=cols or None, radii=4.0),
        )
        self.rec.log(f"world/cams/{camera_name}/bones", rr.LineStrips2D(strips, colors=strip_cols or None, radii=1.5))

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
        self.rec.log("world/skeletons/bones", rr.LineStrips3D(strips, colors=strip_cols or None, radii=0.01))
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
