"""Recordings of the ``smplx`` stream -> per-person AMASS-style ``.npz`` and BVH files.

Input: a recording (appliance.bus.recording, written by services/stream_recorder.py): one file
or a writer's segments, optionally only the frames captured in a time window and only some
track ids. People are grouped by track id within a tracking epoch (``person_<id>``; when the
frames span epochs, ``epoch<k>_person_<id>``: the ids started again, so the same id is another
person); a person's file spans their first to last frame, and a frame where they were not
tracked repeats their previous pose (``present`` in the .npz says which).

AMASS-style .npz (``person_<id>.npz``, numpy, readable without the appliance):

==================  ============  ========================================================
``poses``           (T, 165) f8   axis-angle, SMPL-X order: root 3, body 63, jaw 3, left eye
                                  3, right eye 3, left hand 45, right hand 45 (radians)
``trans``           (T, 3)        metres, world (z up): the root joint (pelvis) position --
                                  unlike SMPL's ``trans``, the pelvis itself, not an offset
``betas``           (S,)          the backend's shape of the person's last frame (anny: the
                                  6 phenotype values; the fitter fixes it after its first frames)
``gender``          str           "neutral" (anny's gender is the shape value ``gender``)
``mocap_frame_rate``  float       frames per second (median capture interval)
``surface_model_type``  str       the backend: "anny" or "smplx"
``expression``      (T, E)        expression weights (anny: 52 ARKit names, ``expression_labels``)
``joints``          (T, 55, 3)    the posed SMPL-X-layout joints, metres, world
``frame``, ``timestamp_ns``, ``present``  (T,) per frame
==================  ============  ========================================================

BVH (``person_<id>.bvh``): the SMPL-X kinematic tree (55 joints, SMPL-X names), offsets from the
person's fitted shape in its rest pose (anny: the A-pose), centimetres, **Y up** (x right-handed
as the world's x, y = world z, z = -world y: what Blender, Maya and MotionBuilder expect).
Rotations: local (as in the stream), channel order ``Zrotation Xrotation Yrotation`` (degrees).
Every joint also has position channels by default, holding its exact offset from the parent
that frame (anny's joints move slightly against a rigid chain, up to ~1 cm at the finger tips);
with ``rigid=True`` only the root has them (a rigid skeleton, rest offsets).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from appliance.bus.recording import read_recordings
from appliance.errors import DataFormatError
from appliance.fitting.stream import LABELS
from appliance.skeletons.smplx_layout import JOINT_NAMES, PARENTS

#: world (z up) -> BVH (y up): v_bvh = B @ v
WORLD_TO_BVH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
BVH_UNITS_PER_METRE = 100.0  # centimetres


@dataclass
class PersonTrack:
    """One person's frames of a recording (see module doc): track ``id`` of tracking ``epoch``
    (None: the recording has none); ``name``: the stem of their files."""

    id: int
    epoch: int | None = None
    name: str = ""
    frames: list[int] = field(default_factory=list)
    timestamps: list[int] = field(default_factory=list)
    records: list[dict | None] = field(default_factory=list)


@dataclass
class RecordingPeople:
    tracks: dict[tuple, PersonTrack]     # (epoch, track id) -> the person
    frame_rate: float
    backend: str
    expression_labels: tuple[str, ...]


def people_of_recording(paths, since_ns: int | None = None, until_ns: int | None = None,
                        ids=None) -> RecordingPeople:
    """Every person's frames of a recording's ``smplx`` messages: one file or several (a
    writer's segments, in any order: appliance.bus.recording.read_recordings), only the
    frames captured in ``[since_ns, until_ns]`` (ns, host clock; None: open), only the track
    ``ids`` given (None: all). A person is a track id within one tracking ``epoch``: when the
    ids started again (a new epoch), the same id is another person. Files are named
    ``person_<id>``, or ``epoch<k>_person_<id>`` (k = 1, 2, ... in recording order) when the
    frames span several epochs."""
    frames, stamps, bodies = [], [], []
    backend, labels = None, ()
    want = None if ids is None else {int(i) for i in ids}
    for rec in read_recordings(paths, {"smplx"}, since_ns, until_ns):
        b = rec.body
        frames.append(int(b["frame"]))
        stamps.append(int(b["timestamp_ns"]))
        bodies.append(b)
        backend = backend or b["backend"]
        labels = labels or LABELS.get(b["expression_labels"], ())
    where = paths if isinstance(paths, (str, Path)) else ", ".join(map(str, paths))
    if not bodies:
        window = "" if since_ns is None and until_ns is None else " in the time window"
        raise DataFormatError(f"{where}: no smplx messages{window} in this recording")
    dt = np.diff(np.asarray(stamps, np.int64)) / 1e9
    dt = dt[dt > 0]
    rate = float(1.0 / np.median(dt)) if len(dt) else 30.0
    epochs = list(dict.fromkeys(b.get("epoch") for b in bodies))
    # (epoch, id) -> indices of the messages holding that person
    seen: dict[tuple, list[int]] = {}
    for i, b in enumerate(bodies):
        for p in b["people"]:
            if want is None or int(p["id"]) in want:
                seen.setdefault((b.get("epoch"), int(p["id"])), []).append(i)
    if not seen:
        who = "nobody tracked" if want is None else f"none of the track ids {sorted(want)}"
        raise DataFormatError(f"{where}: {who} in this recording"
                              + ("" if since_ns is None and until_ns is None else " (in the time window)"))
    tracks: dict[tuple, PersonTrack] = {}
    for (epoch, tid), idx in seen.items():
        name = f"person_{tid}" if len(epochs) == 1 else f"epoch{epochs.index(epoch) + 1}_person_{tid}"
        t = PersonTrack(tid, epoch, name)
        for i in range(idx[0], idx[-1] + 1):
            t.frames.append(frames[i])
            t.timestamps.append(stamps[i])
            same = bodies[i].get("epoch") == epoch
            t.records.append(next((p for p in bodies[i]["people"] if same and int(p["id"]) == tid), None))
        tracks[(epoch, tid)] = t
    return RecordingPeople(tracks, rate, backend, labels)


def _filled(records: list[dict | None]) -> tuple[list[dict], np.ndarray]:
    present = np.array([r is not None for r in records])
    out, last = [], None
    for r in records:
        last = r if r is not None else last
        out.append(last)
    return out, present


def smplx_poses(rec: dict) -> np.ndarray:
    """(165,) SMPL-X pose vector of one record (root, body, jaw, eyes, hands)."""
    return np.concatenate([np.asarray(rec[n], np.float64).reshape(-1) for n in (
        "global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose", "right_hand_pose")])


def rotvecs_from_poses(poses: np.ndarray) -> np.ndarray:
    """(T, 165) SMPL-X pose vectors -> (T, 55, 3) per-joint axis-angle in SMPL-X joint order."""
    return np.asarray(poses).reshape(len(poses), 55, 3)


def write_amass(track: PersonTrack, people: RecordingPeople, poser, path: Path) -> Path:
    recs, present = _filled(track.records)
    joints = np.stack([np.asarray(r["joints"], np.float64) if "joints" in r else poser.joints(r) for r in recs])
    np.savez(
        path,
        poses=np.stack([smplx_poses(r) for r in recs]),
        trans=np.stack([np.asarray(r["transl"], np.float64) for r in recs]),
        betas=np.asarray(recs[-1]["shape"], np.float64),
        gender=np.array("neutral"),
        mocap_frame_rate=np.array(people.frame_rate),
        surface_model_type=np.array(people.backend),
        expression=np.stack([np.asarray(r["expression"], np.float64) for r in recs]),
        expression_labels=np.array(people.expression_labels),
        joints=joints,
        frame=np.asarray(track.frames, np.int64),
        timestamp_ns=np.asarray(track.timestamps, np.int64),
        present=present,
    )
    return path


def _children(j: int) -> list[int]:
    return [c for c, p in enumerate(PARENTS) if p == j]


def bvh_text(rest_joints: np.ndarray, rotvecs: np.ndarray, joints: np.ndarray, frame_time: float,
             rigid: bool = False) -> str:
    """BVH of one person: ``rest_joints`` (55, 3) metres (rest pose, world axes, any origin),
    ``rotvecs`` (T, 55, 3) local axis-angle, ``joints`` (T, 55, 3) metres world (the posed
    joints: the root's position and, unless ``rigid``, every joint's per-frame offset)."""
    from scipy.spatial.transform import Rotation

    from appliance.fitting.kinematics import rotvec_to_matrix

    B, k = WORLD_TO_BVH, BVH_UNITS_PER_METRE
    rest = np.asarray(rest_joints, np.float64)
    T = len(rotvecs)
    R = rotvec_to_matrix(np.asarray(rotvecs, np.float64).reshape(-1, 3)).reshape(T, 55, 3, 3)
    Rb = B @ R @ B.T  # rotations in BVH axes
    W = np.zeros_like(Rb)  # world rotations (BVH axes)
    for j, p in enumerate(PARENTS):
        W[:, j] = Rb[:, j] if p < 0 else W[:, p] @ Rb[:, j]
    Xb = np.asarray(joints, np.float64) @ B.T * k
    lines = ["HIERARCHY"]
    order = []

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        p = PARENTS[j]
        off = np.zeros(3) if p < 0 else B @ (rest[j] - rest[p]) * k
        lines.append(f"{pad}{'ROOT' if p < 0 else 'JOINT'} {JOINT_NAMES[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        if p < 0 or not rigid:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation")
        order.append(j)
        kids = _children(j)
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            tip = 0.5 * off if np.linalg.norm(off) > 0 else np.array([0.0, 1.0, 0.0])
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {tip[0]:.6f} {tip[1]:.6f} {tip[2]:.6f}")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {frame_time:.8f}"]
    eul = Rotation.from_matrix(Rb.reshape(-1, 3, 3)).as_euler("ZXY", degrees=True).reshape(T, 55, 3)
    for t in range(T):
        vals = []
        for j in order:
            p = PARENTS[j]
            if p < 0:
                vals.extend(Xb[t, 0])
            elif not rigid:
                vals.extend(W[t, p].T @ (Xb[t, j] - Xb[t, p]))
            vals.extend(eul[t, j])
        lines.append(" ".join(f"{v:.6f}" for v in vals))
    return "\n".join(lines) + "\n"


def write_bvh(track: PersonTrack, people: RecordingPeople, poser, path: Path, rigid: bool = False) -> Path:
    from appliance.client.vmc import rest_person

    recs, _ = _filled(track.records)
    rest = poser.joints(rest_person(recs[-1]))
    rotvecs = rotvecs_from_poses(np.stack([smplx_poses(r) for r in recs]))
    joints = np.stack([np.asarray(r["joints"], np.float64) if "joints" in r else poser.joints(r) for r in recs])
    path.write_text(bvh_text(rest, rotvecs, joints, 1.0 / people.frame_rate, rigid))
    return path


def export_recording(paths, fmt: str, out_dir: str | Path, poser=None, rigid: bool = False,
                     since_ns: int | None = None, until_ns: int | None = None, ids=None,
                     smooth_hz: float | None = None) -> list[Path]:
    """Write one file per person of a recording (``fmt`` "amass" or "bvh") into ``out_dir``;
    ``paths``, the window and ``ids``: :func:`people_of_recording`; ``smooth_hz``: each person
    smoothed with no lag first (appliance.client.smoothing.smooth_take, that cutoff)."""
    if fmt not in ("amass", "bvh"):
        raise ValueError(f"format {fmt!r}: expected amass or bvh")
    people = people_of_recording(paths, since_ns, until_ns, ids)
    if smooth_hz is not None:
        from appliance.client.smoothing import smooth_take

        for track in people.tracks.values():
            track.records = smooth_take(track.records, track.timestamps, smooth_hz)
    if poser is None:
        from appliance.fitting.posing import Poser

        poser = Poser()
    if people.backend != poser.model.name:
        raise DataFormatError(f"{paths}: backend {people.backend!r}, the poser is {poser.model.name!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for track in sorted(people.tracks.values(), key=lambda t: t.name):
        if fmt == "amass":
            written.append(write_amass(track, people, poser, out / f"{track.name}.npz"))
        else:
            written.append(write_bvh(track, people, poser, out / f"{track.name}.bvh", rigid))
    return written
