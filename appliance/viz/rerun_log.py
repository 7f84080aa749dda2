"""Rerun logging of the rig, camera frames, 2D detections, 3D skeletons and fitted meshes
(rerun-sdk 0.41), with a saved layout so the recording opens readable.

Entity layout (world frame: metres, right-handed, z up; the ``frame`` sequence timeline):

    world                              ViewCoordinates RIGHT_HAND_Z_UP; AnnotationContext: the
                                       joint names of BODY25, hand 21 and face 68 (hover a point)
    world/cams/<camera>                Transform3D camera-from-world (x_cam = R X + t) +
                                       Pinhole (K, image size, RDF = OpenCV axes) (static)
    world/cams/<camera>/image          EncodedImage: the camera frame (JPEG)
    world/cams/<camera>/detections     Points2D: every BODY25 candidate of the view, pixels,
                                       points only (candidates of several people are never
                                       joined); with the association's assignment coloured per
                                       track (unassigned: small, grey)
    world/cams/<camera>/skeletons      LineStrips2D: each tracked 3D skeleton reprojected into
                                       the view (lens distortion included), per track colour
    world/cams/<camera>/people         Points2D at each reprojected neck, labelled "person N"
    world/cams/<camera>/hands          Boxes2D: hand boxes kept by the bootstrapping, labelled
                                       e.g. "person 3 left hand (zeta+xi 1.80)", per track colour
    world/cams/<camera>/hand_keypoints Points2D: their 21 keypoints (names on hover)
    world/cams/<camera>/faces          Boxes2D: face boxes given to people ("person 3 face")
    world/cams/<camera>/face_landmarks Points2D: their 68 landmarks (names on hover)
    world/skeletons/joints             Points3D: joints of all people, coloured per track,
                                       BODY25 names on hover
    world/skeletons/bones              LineStrips3D: one strip per bone of one person
    world/skeletons/people             Points3D above each neck, labelled "person N"
    world/fitted/person_<N>            Mesh3D: the fitted body of track N (triangles static,
                                       vertices per logged frame; cleared when N leaves)

The layout (a rerun blueprint sent with the recording once the rig is known, see
:func:`layout`): a large 3D view of ``world`` (camera frustums with their frames, skeletons,
meshes; the per-view 2D overlays left out) above a strip of one 2D view per camera (its frame
with the detections, reprojected skeletons, hand and face boxes).

``RerunLog(rrd_path=...)`` writes a .rrd file; ``RerunLog(spawn=True)`` opens a viewer;
``RerunLog(connect_url=...)`` streams to a running viewer (rerun+http://127.0.0.1:9876/proxy).
"""

from __future__ import annotations

import colorsys
import zlib

import numpy as np

from appliance.skeletons import body25, face68, hand21

#: BODY25 bones (child, parent) from the joint tree
BONES: tuple[tuple[int, int], ...] = tuple((j, p) for j, p in enumerate(body25.PARENTS) if p >= 0)

#: Annotation class ids (their keypoint names show on hover; no keypoint connections: lines
#: are drawn per person, so points of different people are never joined).
CLASS_BODY25, CLASS_HAND21, CLASS_FACE68 = 1, 2, 3

#: The 2D overlays of each camera, left out of the 3D view (they belong to the camera strip).
OVERLAYS_2D = ("detections", "skeletons", "people", "hands", "hand_keypoints", "faces", "face_landmarks")


def track_color(track_id: int) -> tuple[int, int, int]:
    """A stable, well-separated RGB colour (0-255) for a track id (golden-ratio hues)."""
    h = (0.61803398875 * (int(track_id) + 1)) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.75, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def person_label(track_id: int) -> str:
    """What a track id is called in the recording."""
    return f"person {int(track_id)}"


def layout(camera_names, fps: float = 30.0):
    """The recording's blueprint: a large 3D view above a strip of camera views."""
    import rerun.blueprint as rrb

    names = list(camera_names)
    hidden = [f"- /world/cams/{c}/{o}" for c in names for o in OVERLAYS_2D]
    view3d = rrb.Spatial3DView(origin="/world", name="3D", contents=["+ /world/**", *hidden])
    strip = rrb.Horizontal(*[rrb.Spatial2DView(origin=f"/world/cams/{c}", name=f"camera {c}") for c in names])
    return rrb.Blueprint(
        rrb.Vertical(view3d, strip, row_shares=[3, 1]) if names else view3d,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="frame", fps=float(fps)),
    )


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit area-weighted vertex normals of a triangle mesh."""
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).astype(np.float64)
    corner = f.T.reshape(-1)  # each face's normal goes to its three corners
    out = np.stack([np.bincount(corner, np.tile(n[:, d], 3), minlength=len(v)) for d in range(3)], 1)
    return (out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def hand_parts(body: dict) -> list[tuple]:
    """The :meth:`RerunLog.log_parts` tuples of a ``hand_associations`` message."""
    return [(h["id"], v["camera"], f"{person_label(h['id'])} {h['side']} hand (zeta+xi {v['zeta'] + v['xi']:.2f})",
             v["box"], v["keypoints"]) for h in body["hands"] for v in h["views"]]


def face_parts(body: dict) -> list[tuple]:
    """The :meth:`RerunLog.log_parts` tuples of a ``face_associations`` message."""
    return [(f["id"], v["camera"], f"{person_label(f['id'])} face (xi {v['xi']:.2f})", v["box"], v["keypoints"])
            for f in body["faces"] for v in f["views"]]


class RerunLog:
    """One rerun recording: call :meth:`log_rig` once, then per frame the other loggers."""

    def __init__(
        self,
        application_id: str = "mocap_appliance",
        rrd_path: str | None = None,
        spawn: bool = False,
        connect_url: str | None = None,
        blueprint: bool = True,
        fps: float = 30.0,
        recording_id: str | None = None,
    ):
        import rerun as rr

        self.rr = rr
        # recording_id: files written with the same id open as one recording (None: a new id)
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        if rrd_path:
            self.rec.save(str(rrd_path))
        elif connect_url:
            self.rec.connect_grpc(connect_url)
        elif spawn:
            self.rec.spawn()
        self.blueprint = bool(blueprint)
        self.fps = float(fps)
        self.cameras: dict = {}
        self._mesh_ids: set[int] = set()
        self._mesh_topology: dict = {}
        self._last_faces, self._last_faces_key = None, None
        self._log_statics()

    def _log_statics(self) -> None:
        """What every file of the recording starts with: the world's axes and the joint names."""
        self.rec.log("world", self.rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._log_annotation()

    def _log_annotation(self) -> None:
        rr = self.rr

        def cls(cid, label, names):
            return rr.ClassDescription(
                info=rr.AnnotationInfo(id=cid, label=label),
                keypoint_annotations=[rr.AnnotationInfo(id=i, label=n) for i, n in enumerate(names)],
            )

        self.rec.log("world", rr.AnnotationContext([
            cls(CLASS_BODY25, "BODY25", body25.JOINT_NAMES),
            cls(CLASS_HAND21, "hand", hand21.JOINT_NAMES),
            cls(CLASS_FACE68, "face", face68.JOINT_NAMES),
        ]), static=True)

    def set_frame(self, frame: int, t_ns: int | None = None) -> None:
        """Log what follows at trigger ``frame`` (timeline ``frame``) and, given its capture
        time ``t_ns`` (ns, host clock), at that time (timeline ``capture_time``: wall-clock
        time to scrub a long recording by, and one that keeps increasing when the trigger
        numbering starts over)."""
        self.rec.set_time("frame", sequence=int(frame))
        if t_ns is not None:
            self.rec.set_time("capture_time", timestamp=np.datetime64(int(t_ns), "ns"))

    def log_rig(self, cameras) -> None:
        """Cameras (appliance.geometry.CameraGroup) as posed pinholes (static), and the
        layout with one view per camera (when ``blueprint``)."""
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
            self.cameras[cam.name] = cam
        if self.blueprint:
            self.rec.send_blueprint(layout(list(self.cameras), self.fps))

    def log_image(self, camera_name: str, jpeg: bytes | np.ndarray) -> None:
        """One camera frame, as JPEG bytes (appliance.capture.transport.jpeg_encode)."""
        data = jpeg.tobytes() if isinstance(jpeg, np.ndarray) else bytes(jpeg)
        self.rec.log(f"world/cams/{camera_name}/image", self.rr.EncodedImage(contents=data, media_type="image/jpeg"))

    def log_detections(self, camera_name: str, view, person_ids=None) -> None:
        """One view's BODY25 candidates (ViewDetections, pixels) in image space, as points.

        With ``person_ids`` (per joint, (n_j,) ints aligned with ``view.joints``; -1 = none,
        e.g. the association's ``last_assignment``) candidates get their person's track colour
        (unassigned ones small and grey); otherwise they are grey.
        """
        rr = self.rr
        joints = [np.asarray(c) for c in view.joints]
        counts = [len(c) for c in joints]
        n = sum(counts)
        positions = np.concatenate([c[:, :2] for c in joints if len(c)]) if n else np.zeros((0, 2))
        kp = np.repeat(np.arange(len(joints)), counts)
        path = f"world/cams/{camera_name}/detections"
        class_ids = np.full(n, CLASS_BODY25, dtype=np.int64)
        if person_ids is None:
            self.rec.log(path, rr.Points2D(positions, colors=[(170, 170, 170)], radii=3.0, class_ids=class_ids,
                                           keypoint_ids=kp))
            return
        ids = [np.asarray(a).reshape(-1) for a in person_ids]
        if [len(a) for a in ids] != counts:
            raise ValueError(f"camera {camera_name}: person ids {[len(a) for a in ids]} do not match candidates {counts}")
        owner = np.concatenate(ids) if n else np.zeros(0, dtype=np.int64)
        colors = np.array([track_color(int(o)) if o >= 0 else (128, 128, 128) for o in owner], dtype=np.uint8).reshape(-1, 3)
        radii = np.where(owner >= 0, 4.0, 2.0).astype(np.float32)
        self.rec.log(path, rr.Points2D(positions, colors=colors, radii=radii, class_ids=class_ids, keypoint_ids=kp))

    def log_parts(self, kind: str, cameras: list[str], parts: list[tuple[int, str, str, np.ndarray, np.ndarray]]
                  ) -> None:
        """Hand or face boxes of one frame in image space (pixels), every camera of the rig.

        ``kind``: "hands" or "faces" (entity names above); ``parts``: (track id, camera, label,
        box (4,) x0 y0 x1 y1, keypoints (K, >=2)). Cameras without parts are cleared.
        """
        rr = self.rr
        points = "hand_keypoints" if kind == "hands" else "face_landmarks"
        cid = CLASS_HAND21 if kind == "hands" else CLASS_FACE68
        for cam in cameras:
            mine = [p for p in parts if p[1] == cam]
            boxes = np.array([p[3] for p in mine], dtype=np.float32).reshape(-1, 4)
            cols = np.array([track_color(p[0]) for p in mine], dtype=np.uint8).reshape(-1, 3)
            self.rec.log(f"world/cams/{cam}/{kind}", rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY,
                                                               colors=cols if len(mine) else None,
                                                               labels=[p[2] for p in mine] or None))
            kps = [np.asarray(p[4], dtype=np.float32)[:, :2] for p in mine]
            pts = np.concatenate(kps) if kps else np.zeros((0, 2), np.float32)
            counts = [len(k) for k in kps]
            kcols = np.repeat(cols, counts, axis=0)  # (N, 3) uint8: converted in one numpy call
            kid = np.concatenate([np.arange(n) for n in counts]) if kps else np.zeros(0, np.int64)
            self.rec.log(f"world/cams/{cam}/{points}", rr.Points2D(
                pts, colors=kcols if len(pts) else None, radii=1.5, class_ids=cid, keypoint_ids=kid))

    def log_skeletons(self, people) -> None:
        """People as (id, joints (25, 4) metres + confidence) pairs, coloured per track id; in
        3D, and reprojected into every camera of the rig (once :meth:`log_rig` ran)."""
        rr = self.rr
        joint_pts, joint_cols, joint_ids, strips, strip_cols, id_pts, id_labels, id_cols = [], [], [], [], [], [], [], []
        clean = []
        for pid, joints in people:
            joints = np.asarray(joints, dtype=np.float64)
            ok = (joints[:, 3] > 0) & np.all(np.isfinite(joints[:, :3]), axis=1)
            clean.append((int(pid), joints[:, :3], ok))
            col = track_color(pid)
            joint_pts.append(joints[ok, :3])
            joint_ids.append(np.flatnonzero(ok))
            joint_cols += [col] * int(ok.sum())
            for a, b in BONES:
                if ok[a] and ok[b]:
                    strips.append(joints[[a, b], :3])
                    strip_cols.append(col)
            anchor = next((j for j in (1, 8, 0) if ok[j]), None)
            if anchor is not None:
                id_pts.append(joints[anchor, :3] + np.array([0.0, 0.0, 0.25]))
                id_labels.append(person_label(pid))
                id_cols.append(col)
        pts = np.concatenate(joint_pts) if joint_pts else np.zeros((0, 3))
        kid = np.concatenate(joint_ids) if joint_ids else np.zeros(0, np.int64)
        self.rec.log("world/skeletons/joints", rr.Points3D(
            pts, colors=joint_cols or None, radii=0.02, class_ids=np.full(len(pts), CLASS_BODY25, dtype=np.int64),
            keypoint_ids=kid))
        strips_arr = np.array(strips, dtype=np.float32).reshape(-1, 2, 3)
        self.rec.log("world/skeletons/bones", rr.LineStrips3D(strips_arr, colors=strip_cols or None, radii=0.01))
        self.rec.log(
            "world/skeletons/people",
            rr.Points3D(np.array(id_pts).reshape(-1, 3), labels=id_labels or None, colors=id_cols or None, radii=0.001),
        )
        for name, cam in self.cameras.items():
            self._log_reprojected(name, cam, clean)

    def _log_reprojected(self, name: str, cam, people) -> None:
        """Each skeleton's bones projected into one camera (only joints in front of it)."""
        rr = self.rr
        strips, cols, anchors, labels, acols = [], [], [], [], []
        for pid, xyz, ok in people:
            if not ok.any():
                continue
            uv = np.full((len(xyz), 2), np.nan)
            uv_ok, depth = cam.project(xyz[ok], return_depth=True)
            uv[ok] = uv_ok
            seen = np.zeros(len(xyz), dtype=bool)
            seen[ok] = (depth > 0.05) & np.all(np.isfinite(uv_ok), axis=1)
            col = track_color(pid)
            for a, b in BONES:
                if seen[a] and seen[b]:
                    strips.append(uv[[a, b]])
                    cols.append(col)
            anchor = next((j for j in (1, 8, 0) if seen[j]), None)
            if anchor is not None:
                anchors.append(uv[anchor])
                labels.append(person_label(pid))
                acols.append(col)
        self.rec.log(f"world/cams/{name}/skeletons",
                     rr.LineStrips2D(np.array(strips, dtype=np.float32).reshape(-1, 2, 2), colors=cols or None, radii=2.0))
        self.rec.log(f"world/cams/{name}/people",
                     rr.Points2D(np.array(anchors, dtype=np.float32).reshape(-1, 2), labels=labels or None,
                                 colors=acols or None, radii=1.0))

    def log_meshes(self, people, faces: np.ndarray, decimate_m: float = 0.0, kept: bool = False) -> None:
        """Fitted bodies of one frame: (track id, vertices (V, 3) metres world) pairs sharing
        the triangles ``faces`` (F, 3). ``decimate_m`` > 0 keeps one vertex per cube of that
        size (vertex clustering, computed once per topology: :meth:`mesh_topology`) to keep the
        recording small; ``kept``: the vertices given are already only the kept ones, in
        order. Tracks logged before and missing now are cleared."""
        rr = self.rr
        seen = set()
        for pid, verts in people:
            pid = int(pid)
            verts = np.asarray(verts, dtype=np.float32)
            keep, tri = self.mesh_topology(faces, decimate_m, None if kept else verts)
            v = verts if keep is None or kept else verts[keep]
            path = f"world/fitted/person_{pid}"
            if self._mesh_topology.get(("logged", pid)) is not tri:
                col = track_color(pid)
                self.rec.log(path, rr.Mesh3D.from_fields(triangle_indices=tri, albedo_factor=(*col, 255)), static=True)
                self._mesh_topology[("logged", pid)] = tri
            self.rec.log(path, rr.Mesh3D.from_fields(vertex_positions=v, vertex_normals=vertex_normals(v, tri)))
            seen.add(pid)
        for pid in sorted(self._mesh_ids - seen):
            self.rec.log(f"world/fitted/person_{pid}", rr.Clear(recursive=False))
        self._mesh_ids = seen

    def log_posed_people(self, poser, people: list[dict], decimate_m: float = 0.0) -> int:
        """Meshes of ``smplx`` stream people posed by ``poser`` (appliance.fitting.posing.Poser),
        logged as :meth:`log_meshes`; only the vertices the decimated mesh keeps are posed once
        they are known (the first mesh of a topology is posed whole to find them). Returns the
        number of meshes logged."""
        faces, meshes = poser.faces, []
        for person in people:
            topology = self.mesh_topology(faces, decimate_m)
            if topology is None:
                verts, _ = poser.mesh(person)
                keep, _ = self.mesh_topology(faces, decimate_m, verts)
                verts = verts if keep is None else verts[keep]
            else:
                verts, _ = poser.mesh(person, topology[0])
            meshes.append((person["id"], verts))
        self.log_meshes(meshes, faces, decimate_m, kept=True)
        return len(meshes)

    def mesh_topology(self, faces: np.ndarray, decimate_m: float, verts: np.ndarray | None = None):
        """``(keep, triangles)`` of the logged meshes of ``faces``: the kept vertex indices
        (None: all) and the triangles over them. Computed once per topology from ``verts``
        (one posed mesh, for the clustering); None before that when no ``verts`` are given."""
        faces = np.asarray(faces)  # the same object for an array
        if faces is not self._last_faces:  # one checksum per faces array, not per mesh
            self._last_faces, self._last_faces_key = faces, (faces.shape, zlib.crc32(np.ascontiguousarray(faces).tobytes()))
        key = (*self._last_faces_key, float(decimate_m))
        hit = self._mesh_topology.get(key)
        if hit is None:
            if decimate_m > 0:
                if verts is None:
                    return None
                from appliance.sim.detections import cluster_decimation

                keep, tri = cluster_decimation(verts, faces, decimate_m)
            else:
                keep, tri = None, np.ascontiguousarray(faces, dtype=np.uint32)
            hit = self._mesh_topology[key] = (keep, np.ascontiguousarray(tri, dtype=np.uint32))
        return hit

    def flush(self) -> None:
        self.rec.flush()

    def new_file(self, rrd_path: str) -> None:
        """Go on in a new .rrd file (a segment, same recording id): the static data -- axes,
        joint names, the rig and the layout, the meshes' triangles -- is written again, so that
        the file opens on its own."""
        self.rec.flush()
        self.rec.save(str(rrd_path))
        self._log_statics()
        if self.cameras:
            self.log_rig(list(self.cameras.values()))
        for key in [k for k in self._mesh_topology if k[0] == "logged"]:
            del self._mesh_topology[key]

    def close(self) -> None:
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
