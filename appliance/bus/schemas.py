"""Registry of bus message types: name, schema version, fields with dtype/shape constraints.

A message body is a dict; its schema is a :class:`Struct` of field specs. Spec kinds:
``Int``, ``Float`` (ints accepted), ``Str`` (optional choices), ``Bool``, ``Array`` (allowed
dtypes and one or more allowed shapes, ``None`` = any length on that axis), ``List`` (item spec,
optional exact length), ``Struct`` (required + optional fields), ``Nullable``.
:func:`register` adds a type (other packages may add their own); :data:`REGISTRY` maps names.

Units: pixels are OpenCV image coordinates of the named camera; 3D is the rig's world frame in
metres (z up); times are integer nanoseconds (``time.time_ns()`` clock of the publishing host).

Message types, version 1 (fields; ``?`` = optional). Beyond types and shapes, values are
checked too (a message failing them is rejected): times in ``[0, MAX_TIME_NS)``; calibration
cameras finite, K a camera matrix, R a rotation, plausible image sizes, unique names; camera
frames' image shape fitting the encoding; detections' joints and PAFs finite; skeletons
without infinities.

Message types:

- ``calibration``: ``cameras``: list of {``name`` str, ``K`` (3,3) f8 px, ``R`` (3,3) f8
  world->camera, ``t`` (3,) f8 metres, ``width``/``height`` int px, ``dist`` (5,) f8 OpenCV
  k1 k2 p1 p2 k3}; ``source``? str: the publishing service (``[bus] calibration_from``).
- ``camera_frame``: ``camera`` str, ``seq`` int (hardware trigger sequence number, the same for
  all cameras of one exposure), ``t_trigger_ns`` int, ``t_host_ns`` int (host receive time),
  ``encoding`` one of rgb8/bgr8/mono8/bayer_rggb8/bayer_bggr8/bayer_gbrg8/bayer_grbg8/jpeg,
  ``image`` uint8 (H,W) or (H,W,3), or (N,) the JPEG file bytes (appliance.capture.frame.to_rgb
  decodes any of them); optional ``t_device_ns`` (the camera's own exposure timestamp),
  ``frame_id`` (the camera's frame counter), ``trigger_count`` (the trigger box's pulse count).
  Real grabbers and the simulator publish the same message.
- ``body_detections``: ``frame`` int, ``seq`` int, ``timestamp_ns`` int, ``views``: list (rig
  order) of {``camera`` str, ``joints``: 25 arrays (n,3) f4/f8 [x px, y px, score],
  ``pafs``: 26 arrays (n_a,n_b) f4/f8 raw PAF scores in ``body25.PAF_PAIRS`` order}.
- ``hand_detections``: ``frame``, ``seq``, ``timestamp_ns``, ``views``: list of {``camera``,
  ``hands``: list of {``box`` (4,) [x0 y0 x1 y1] px, ``score`` float, ``keypoints`` (21,3)
  [x px, y px, score], ``chirality`` left/right/unknown, ``chirality_score`` float,
  ``pose``? {``params`` (P,) pose-regression parameters, ``joints_2d`` (21,2) px},
  ``roi``? {``person`` track id, ``side`` left/right, ``center`` (2,) px, ``radius`` px}: the
  skeleton RoI the box was found in (the pose regression ran for roi.side), ``source``?
  crop/views: the hand network ran on this view's crop, or the hand triangulated from its
  other views is projected here (appliance.inference.frameset, ``hand_consensus``) }}.
- ``hand_associations``: ``frame``, ``timestamp_ns``, ``hands``: list of {``id`` track id,
  ``side`` left/right, ``views``: list of {``camera``, ``box`` (4,) px, ``keypoints`` (21,3)
  [x px, y px, score], ``joints_2d``? (21,2) px regressed, ``zeta``, ``xi`` consistency scores},
  ``pose``? (K,) the pose regression of the view with the highest zeta + xi} -- the output of
  the double-check NMS (appliance.bootstrap.hand_association), one entry per hand seen.
- ``face_associations``: ``frame``, ``timestamp_ns``, ``faces``: list of {``id`` track id,
  ``views``: list of {``camera``, ``box`` (4,) px, ``keypoints`` (68,3) [x px, y px, score],
  ``xi`` cross-scale score}} (appliance.bootstrap.face_association), one entry per face seen.
- ``face_detections``: as hands with ``faces``: list of {``box``, ``score``, ``keypoints`` (68,3)}.
- ``skeletons``: ``frame``, ``timestamp_ns``, ``people``: list of {``id`` int track id,
  ``joints`` (25,4) f4/f8: x y z metres + confidence in BODY25 order; a missing joint is NaN
  xyz and confidence 0}; ``assignment``? per view (rig order), per joint, an int array with the
  person id of each 2D candidate of that frame's body_detections (-1: unassigned).
  ``epoch``? int: the tracking session the ids belong to; it stays the same when a restarted
  association resumes its tracks and changes when the ids start again (a client then forgets
  the old ids).
- ``smplx`` (version 2): ``frame``, ``timestamp_ns`` (capture: the trigger time of the frame's
  detections), ``publish_ns``, ``rig``, ``backend`` ("anny" | "smplx"), ``shape_labels`` and
  ``expression_labels`` (names of the label tables, appliance.fitting.stream.LABELS),
  ``people``: list of {``id`` track id, ``transl`` (3,) metres world, ``global_orient`` (3,)
  axis-angle rad, ``body_pose`` (21,3), ``jaw_pose``/``leye_pose``/``reye_pose`` (3,),
  ``left_hand_pose``/``right_hand_pose`` (15,3), ``shape`` (S,), ``expression`` (E,),
  ``confidence`` (4,) body/left hand/right hand/face in [0, 1], ``joints``? (55,3) SMPL-X-layout
  joints, metres}; ``epoch``? int: the tracking session the ids belong to (the skeletons'
  ``epoch``: a change means the ids started again); float32 (or float16 where allowed), all finite. Conventions:
  docs/smplx_stream.md (axes, units, rest pose, joint order).
- ``feedback_masks``: ``frame`` (the frame of the fitted models rendered), ``timestamp_ns``
  (its capture time), ``scale`` (mask size / image size), ``falloff_px`` (full-resolution
  pixels over which tau falls from 1 to 0), ``views``: list (rig order) of {``camera`` str,
  ``height``/``width`` int (mask pixels), ``people``: list of {``id`` track id, ``y0``/``x0``
  int top-left mask pixel of the box, ``tau`` (h, w) uint8 soft occupancy x 255 on the box}}
  (services/feedback_renderer.py; mask pixel (u, v) covers the full-resolution pixel
  ((u + 0.5) / scale - 0.5, ...)).
- ``heartbeat``: ``service`` str, ``pid`` int, ``state`` starting/ready/running/stopping,
  ``mode`` live/replay, ``uptime_s``, ``msgs_in``, ``msgs_out``, ``dropped`` (live queue
  overflow, newest wins), ``rejected`` (bad messages), ``errors`` (processing failures),
  ``latency_ms`` (mean receive->publish
  over the last interval), ``latency_ms_max``, ``fps`` (outputs per second over the last
  interval), ``last_error`` str ("" if none); ``feedback``? {``used``, ``late``, ``missing``,
  ``fallback``} frames of the association service (visibility feedback, services/association.py).
- ``end_of_stream``: ``source`` service name, ``stream`` key it ends, ``frames`` int (messages
  published on it).
- ``trigger``: ``count`` int (the trigger box's last pulse number), ``t_pulse_ns`` int (its
  time, host clock), ``period_ns`` int, ``running`` bool.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from appliance.errors import DataFormatError


class MessageError(DataFormatError):
    """A bus message failed to decode or validate; names the type and the field."""

    def __init__(self, type_name: str, field_path: str, reason: str):
        self.type_name = type_name
        self.field_path = field_path
        self.reason = reason
        where = f".{field_path}" if field_path else ""
        super().__init__(f"message {type_name}{where}: {reason}")


class _Bad(Exception):
    """Internal: a validation failure at a field path."""

    def __init__(self, path: str, reason: str):
        self.path, self.reason = path, reason

    def under(self, path: str, name: str | int) -> "_Bad":
        """Prefix this failure's (relative) path with ``path`` + ``name``; returns self."""
        head = _join(path, name)
        if not self.path:
            self.path = head
        elif self.path.startswith("["):
            self.path = head + self.path
        else:
            self.path = f"{head}.{self.path}"
        return self


class Spec:
    def check(self, value: Any, path: str) -> None:  # pragma: no cover - interface
        raise NotImplementedError


def _join(path: str, name: str | int) -> str:
    if isinstance(name, int):
        return f"{path}[{name}]"
    return f"{path}.{name}" if path else name


class Int(Spec):
    def check(self, value, path):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise _Bad(path, f"expected int, got {type(value).__name__}")


class Float(Spec):
    def check(self, value, path):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise _Bad(path, f"expected float, got {type(value).__name__}")


class Bool(Spec):
    def check(self, value, path):
        if not isinstance(value, (bool, np.bool_)):
            raise _Bad(path, f"expected bool, got {type(value).__name__}")


class Str(Spec):
    def __init__(self, choices: tuple[str, ...] | None = None):
        self.choices = choices

    def check(self, value, path):
        if not isinstance(value, str):
            raise _Bad(path, f"expected str, got {type(value).__name__}")
        if self.choices is not None and value not in self.choices:
            raise _Bad(path, f"{value!r} is not one of {list(self.choices)}")


class Array(Spec):
    """A numpy array of one of ``dtypes`` (names) and one of ``shapes`` (None = any size)."""

    def __init__(self, dtypes: str | tuple[str, ...], *shapes: tuple):
        self.dtypes = tuple(np.dtype(d) for d in ((dtypes,) if isinstance(dtypes, str) else dtypes))
        self._dtype_set = frozenset(self.dtypes)
        self._dtype_strs = frozenset(d.str for d in self.dtypes)
        self.shapes = shapes
        # per pattern: its number of axes and the (axis, size) pairs it fixes
        self._patterns = tuple((len(p), tuple((i, n) for i, n in enumerate(p) if n is not None)) for p in shapes)

    def check(self, value, path):
        if type(value) is not np.ndarray and not isinstance(value, np.ndarray):
            raise _Bad(path, f"expected array, got {type(value).__name__}")
        dt = value.dtype
        if dt not in self._dtype_set and dt.str not in self._dtype_strs:
            native = dt if dt.isnative else dt.newbyteorder("=")
            if native.str not in self._dtype_strs:
                raise _Bad(path, f"dtype {value.dtype} not allowed (expected {'/'.join(str(d) for d in self.dtypes)})")
        if self._patterns:
            shape = value.shape
            for ndim, fixed in self._patterns:
                if len(shape) == ndim:
                    for axis, size in fixed:
                        if shape[axis] != size:
                            break
                    else:
                        return
            want = " or ".join(_fmt_shape(s) for s in self.shapes)
            raise _Bad(path, f"shape {value.shape} does not match {want}")


def _shape_ok(shape: tuple, pattern: tuple) -> bool:
    return len(shape) == len(pattern) and all(p is None or p == s for s, p in zip(shape, pattern))


def _fmt_shape(pattern: tuple) -> str:
    return "(" + ", ".join("*" if p is None else str(p) for p in pattern) + ")"


class List(Spec):
    def __init__(self, item: Spec, length: int | None = None, min_length: int = 0):
        self.item, self.length, self.min_length = item, length, min_length

    def check(self, value, path):
        if not isinstance(value, (list, tuple)):
            raise _Bad(path, f"expected list, got {type(value).__name__}")
        if self.length is not None and len(value) != self.length:
            raise _Bad(path, f"expected {self.length} items, got {len(value)}")
        if len(value) < self.min_length:
            raise _Bad(path, f"expected at least {self.min_length} items, got {len(value)}")
        item = self.item
        for i, v in enumerate(value):
            try:
                item.check(v, "")
            except _Bad as bad:  # build the path only on failure (validation is per message)
                raise bad.under(path, i)


class Nullable(Spec):
    def __init__(self, inner: Spec):
        self.inner = inner

    def check(self, value, path):
        if value is not None:
            self.inner.check(value, path)


class Struct(Spec):
    """A dict with required ``fields`` and ``optional`` ones; unknown keys are allowed (forward compat)."""

    def __init__(self, fields: dict[str, Spec], optional: dict[str, Spec] | None = None):
        self.fields = fields
        self.optional = optional or {}

    def check(self, value, path):
        if not isinstance(value, dict):
            raise _Bad(path, f"expected map, got {type(value).__name__}")
        for name, spec in self.fields.items():
            if name not in value:
                raise _Bad(_join(path, name), "missing required field")
            try:
                spec.check(value[name], "")
            except _Bad as bad:
                raise bad.under(path, name)
        for name, spec in self.optional.items():
            if name in value:
                try:
                    spec.check(value[name], "")
                except _Bad as bad:
                    raise bad.under(path, name)


@dataclass
class MessageType:
    """One registered message type. ``extra_check(body)`` may raise ``_Bad`` for cross-field rules."""

    name: str
    version: int
    body: Struct
    doc: str = ""
    extra_check: Callable[[dict], None] | None = field(default=None, repr=False)

    def validate(self, body: dict) -> None:
        """Raise :class:`MessageError` naming the field unless ``body`` fits the schema."""
        try:
            self.body.check(body, "")
            if self.extra_check is not None:
                self.extra_check(body)
        except _Bad as bad:
            raise MessageError(self.name, bad.path, bad.reason) from None


REGISTRY: dict[str, MessageType] = {}


def register(mt: MessageType) -> MessageType:
    if mt.name in REGISTRY and REGISTRY[mt.name] is not mt:
        raise ValueError(f"message type {mt.name!r} is already registered")
    REGISTRY[mt.name] = mt
    return mt


def get(name: str) -> MessageType:
    try:
        return REGISTRY[name]
    except KeyError:
        raise MessageError(name, "", f"unknown message type (known: {sorted(REGISTRY)})") from None


# -- the appliance's message types ----------------------------------------------------------
F = ("float32", "float64")
F16 = ("float16", "float32")
_TIMED = {"frame": Int(), "timestamp_ns": Int()}

register(
    MessageType(
        "calibration",
        1,
        Struct(
            {
                "cameras": List(
                    Struct(
                        {
                            "name": Str(),
                            "K": Array("float64", (3, 3)),
                            "R": Array("float64", (3, 3)),
                            "t": Array("float64", (3,)),
                            "width": Int(),
                            "height": Int(),
                            "dist": Array("float64", (5,)),
                        }
                    ),
                    min_length=1,
                )
            },
            optional={"source": Str()},
        ),
        "the rig's cameras (pixels, metres, world->camera)",
    )
)

#: a camera frame's fields other than the image (also carried by its frame_ref)
CAMERA_FRAME_HEADER = {
    "camera": Str(),
    "seq": Int(),
    "t_trigger_ns": Int(),
    "t_host_ns": Int(),
    "encoding": Str(("rgb8", "bgr8", "mono8", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8", "jpeg")),
}
CAMERA_FRAME_OPTIONAL = {"t_device_ns": Int(), "frame_id": Int(), "trigger_count": Int()}

register(
    MessageType(
        "camera_frame",
        1,
        Struct(
            dict(CAMERA_FRAME_HEADER, image=Array("uint8", (None, None), (None, None, 3), (None,))),
            CAMERA_FRAME_OPTIONAL,
        ),
        "one camera image with trigger sequence number and timestamps",
    )
)

register(
    MessageType(
        "frame_ref",
        1,
        Struct({"ring": Str(), "slot": Int(), "gen": Int(), "nbytes": Int()},
               {"header": Struct(CAMERA_FRAME_HEADER, CAMERA_FRAME_OPTIONAL)}),
        "where a big message (a live camera frame) waits in a shared-memory frame ring on this host "
        "(appliance.bus.frame_ring); ``header``: the frame's fields other than the image, for "
        "consumers that need no pixels",
    )
)


def _check_body_views(body: dict) -> None:
    from appliance.skeletons import body25

    for v, view in enumerate(body["views"]):
        joints, pafs = view["joints"], view["pafs"]
        for p, (a, b) in enumerate(body25.PAF_PAIRS):
            na, nb = len(joints[a]), len(joints[b])
            shape = pafs[p].shape
            if na and nb and shape != (na, nb):
                raise _Bad(f"views[{v}].pafs[{p}]", f"shape {shape} does not match candidate counts ({na}, {nb})")
            if (not na or not nb) and pafs[p].size:
                raise _Bad(f"views[{v}].pafs[{p}]", f"shape {shape} but joint {a} or {b} has no candidates")


register(
    MessageType(
        "body_detections",
        1,
        Struct(
            {
                **_TIMED,
                "seq": Int(),
                "views": List(
                    Struct(
                        {
                            "camera": Str(),
                            "joints": List(Array(F, (None, 3)), length=25),
                            "pafs": List(Array(F, (None, None)), length=26),
                        }
                    )
                ),
            }
        ),
        "multi-view BODY25 joint candidates and PAF scores (pixels)",
        extra_check=_check_body_views,
    )
)

_BOX = {"box": Array(F, (4,)), "score": Float()}
register(
    MessageType(
        "hand_detections",
        1,
        Struct(
            {
                **_TIMED,
                "seq": Int(),
                "views": List(
                    Struct(
                        {
                            "camera": Str(),
                            "hands": List(
                                Struct(
                                    {
                                        **_BOX,
                                        "keypoints": Array(F, (21, 3)),
                                        "chirality": Str(("left", "right", "unknown")),
                                        "chirality_score": Float(),
                                    },
                                    optional={
                                        "pose": Nullable(
                                            Struct({"params": Array(F, (None,)), "joints_2d": Array(F, (21, 2))})
                                        ),
                                        "roi": Struct({"person": Int(), "side": Str(("left", "right")),
                                                       "center": Array(F, (2,)), "radius": Float()}),
                                        "source": Str(("crop", "views")),
                                    },
                                )
                            ),
                        }
                    )
                ),
            }
        ),
        "per view hand boxes, 21 keypoints (pixels), chirality, optional pose regression",
    )
)

register(
    MessageType(
        "hand_associations",
        1,
        Struct(
            {
                **_TIMED,
                "hands": List(
                    Struct(
                        {
                            "id": Int(),
                            "side": Str(("left", "right")),
                            "views": List(
                                Struct(
                                    {"camera": Str(), "box": Array(F, (4,)), "keypoints": Array(F, (21, 3)),
                                     "zeta": Float(), "xi": Float()},
                                    optional={"joints_2d": Array(F, (21, 2))},
                                )
                            ),
                        },
                        optional={"pose": Array(F, (None,))},
                    )
                ),
            }
        ),
        "hand boxes and keypoints per tracked person and side, per view (double-check NMS)",
    )
)

register(
    MessageType(
        "face_associations",
        1,
        Struct(
            {
                **_TIMED,
                "faces": List(
                    Struct(
                        {
                            "id": Int(),
                            "views": List(
                                Struct({"camera": Str(), "box": Array(F, (4,)), "keypoints": Array(F, (68, 3)),
                                        "xi": Float()})
                            ),
                        }
                    )
                ),
            }
        ),
        "face boxes and 68 landmarks per tracked person, per view",
    )
)

register(
    MessageType(
        "face_detections",
        1,
        Struct(
            {
                **_TIMED,
                "seq": Int(),
                "views": List(
                    Struct({"camera": Str(), "faces": List(Struct({**_BOX, "keypoints": Array(F, (68, 3))}))})
                ),
            }
        ),
        "per view face boxes and 68 keypoints (pixels)",
    )
)

register(
    MessageType(
        "skeletons",
        1,
        Struct(
            {**_TIMED, "people": List(Struct({"id": Int(), "joints": Array(F, (25, 4))}))},
            optional={"assignment": List(List(Array(("int32", "int64"), (None,)), length=25)), "epoch": Int()},
        ),
        "tracked 3D BODY25 skeletons, metres, world frame, per-joint confidence",
    )
)

def _check_smplx(body: dict) -> None:
    """Every number finite; shape / expression lengths consistent across people."""
    for i, p in enumerate(body["people"]):
        for name, value in p.items():
            if isinstance(value, np.ndarray) and not np.isfinite(value).all():
                raise _Bad(f"people[{i}].{name}", "non-finite value")
    if not (0 <= body["publish_ns"] and 0 <= body["timestamp_ns"]):
        raise _Bad("timestamp_ns", "negative timestamp")


register(
    MessageType(
        "smplx",
        2,
        Struct(
            {
                **_TIMED,
                "publish_ns": Int(),
                "rig": Str(),
                "backend": Str(),
                "shape_labels": Str(),
                "expression_labels": Str(),
                "people": List(
                    Struct(
                        {
                            "id": Int(),
                            "transl": Array(F, (3,)),
                            "global_orient": Array(F, (3,)),
                            "body_pose": Array(F16, (21, 3)),
                            "jaw_pose": Array(F16, (3,)),
                            "leye_pose": Array(F16, (3,)),
                            "reye_pose": Array(F16, (3,)),
                            "left_hand_pose": Array(F16, (15, 3)),
                            "right_hand_pose": Array(F16, (15, 3)),
                            "shape": Array(F16, (None,)),
                            "expression": Array(F16, (None,)),
                            "confidence": Array(F16, (4,)),
                        },
                        optional={"joints": Array(F16, (55, 3))},
                    )
                ),
            },
            optional={"epoch": Int()},
        ),
        "compact SMPL-X-layout parameters per person (axis-angle radians, metres); docs/smplx_stream.md",
        extra_check=_check_smplx,
    )
)

def _check_feedback_masks(body: dict) -> None:
    """Scale in (0, 1], boxes inside their view's mask."""
    if not 0 < body["scale"] <= 1:
        raise _Bad("scale", f"must be in (0, 1], got {body['scale']!r}")
    if not body["falloff_px"] >= 0:
        raise _Bad("falloff_px", f"must be >= 0, got {body['falloff_px']!r}")
    for v, view in enumerate(body["views"]):
        H, W = view["height"], view["width"]
        if not (0 < H <= MAX_IMAGE_SIDE and 0 < W <= MAX_IMAGE_SIDE):
            raise _Bad(f"views[{v}]", f"implausible mask size {W}x{H}")
        for i, p in enumerate(view["people"]):
            h, w = p["tau"].shape
            if p["y0"] < 0 or p["x0"] < 0 or p["y0"] + h > H or p["x0"] + w > W:
                raise _Bad(f"views[{v}].people[{i}]", f"box {w}x{h} at ({p['x0']}, {p['y0']}) outside the {W}x{H} mask")


register(
    MessageType(
        "feedback_masks",
        1,
        Struct(
            {
                **_TIMED,
                "scale": Float(),
                "falloff_px": Float(),
                "views": List(
                    Struct(
                        {
                            "camera": Str(),
                            "height": Int(),
                            "width": Int(),
                            "people": List(
                                Struct({"id": Int(), "y0": Int(), "x0": Int(), "tau": Array("uint8", (None, None))})
                            ),
                        }
                    )
                ),
            }
        ),
        "per view soft occupancy of every fitted person (uint8 x 255 on its box), for the next frame",
        extra_check=_check_feedback_masks,
    )
)

register(
    MessageType(
        "heartbeat",
        1,
        Struct(
            {
                "service": Str(),
                "pid": Int(),
                "state": Str(("starting", "ready", "running", "stopping")),
                "mode": Str(("live", "replay")),
                "uptime_s": Float(),
                "msgs_in": Int(),
                "msgs_out": Int(),
                "dropped": Int(),
                "rejected": Int(),
                "errors": Int(),
                "latency_ms": Float(),
                "latency_ms_max": Float(),
                "fps": Float(),
                "last_error": Str(),
            },
            optional={"feedback": Struct({"used": Int(), "late": Int(), "missing": Int(), "fallback": Int()})},
        ),
        "service health counters, about once a second",
    )
)

register(
    MessageType(
        "end_of_stream",
        1,
        Struct({"source": Str(), "stream": Str(), "frames": Int()}),
        "a finite stream has ended after `frames` messages",
    )
)

register(
    MessageType(
        "trigger",
        1,
        Struct(
            {
                "count": Int(),
                "t_pulse_ns": Int(),
                "period_ns": Int(),
                "running": Bool(),
            }
        ),
        "the trigger box's last pulse: its number and host-clock time (services/trigger_box.py)",
    )
)

# -- plausible values (beyond types and shapes) -------------------------------------------------
#: timestamps (integer ns since the epoch, or since the start of a replay) lie in [0, MAX_TIME_NS)
MAX_TIME_NS = 4 * 10**18  # the year 2096
#: image width / height, pixels
MAX_IMAGE_SIDE = 32768
#: |t| of a camera, metres
MAX_CAMERA_DISTANCE_M = 10_000.0


def _chain(type_name: str, check: Callable[[dict], None]) -> None:
    """Add ``check`` after the type's existing extra_check."""
    mt = REGISTRY[type_name]
    prev = mt.extra_check

    def both(body, _prev=prev, _check=check):
        if _prev is not None:
            _prev(body)
        _check(body)

    mt.extra_check = both


def _time(body: dict, name: str, path: str = "") -> None:
    v = body[name]
    if not 0 <= v < MAX_TIME_NS:
        raise _Bad(_join(path, name), f"{v} ns is not a plausible time (0 <= t < {MAX_TIME_NS:.0e})")


def _finite(arr, path: str) -> None:
    if arr.size and not np.isfinite(arr).all():
        raise _Bad(path, "has NaN or infinite values")


def check_camera_values(c: dict, path: str = "") -> None:
    """A calibration camera that can be used: finite, a camera matrix K (fx, fy > 0, last row
    0 0 1), a rotation R (R^T R = I, det +1), |t| <= 10 km, plausible image size."""
    p = f"{path}." if path else ""
    for k in ("K", "R", "t", "dist"):
        _finite(np.asarray(c[k]), p + k)
    K = np.asarray(c["K"], np.float64)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], (0.0, 0.0, 1.0), atol=1e-9) and K[1, 0] == 0):
        raise _Bad(p + "K", "not a camera matrix (needs fx > 0, fy > 0, last row 0 0 1)")
    R = np.asarray(c["R"], np.float64)
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise _Bad(p + "R", "not a rotation (needs R^T R = I and det R = +1)")
    if np.abs(np.asarray(c["t"])).max() > MAX_CAMERA_DISTANCE_M:
        raise _Bad(p + "t", f"more than {MAX_CAMERA_DISTANCE_M:.0f} m from the origin")
    for k in ("width", "height"):
        if not 1 <= c[k] <= MAX_IMAGE_SIDE:
            raise _Bad(p + k, f"{c[k]} px is not a plausible image size (1..{MAX_IMAGE_SIDE})")


def _calibration_values(body: dict) -> None:
    seen = set()
    for i, c in enumerate(body["cameras"]):
        if c["name"] in seen:
            raise _Bad(f"cameras[{i}].name", f"camera {c['name']!r} appears twice")
        seen.add(c["name"])
        check_camera_values(c, f"cameras[{i}]")


_PLANAR = ("mono8", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8")


def _camera_frame_header_values(body: dict, path: str = "") -> None:
    _time(body, "t_trigger_ns", path)
    _time(body, "t_host_ns", path)
    if body["seq"] < 0:
        raise _Bad(_join(path, "seq"), f"{body['seq']} is negative")


def _frame_ref_values(body: dict) -> None:
    if "header" in body:
        _camera_frame_header_values(body["header"], "header")


def _camera_frame_values(body: dict) -> None:
    _camera_frame_header_values(body)
    img, enc = body["image"], body["encoding"]
    want = 1 if enc == "jpeg" else 2 if enc in _PLANAR else 3
    if img.ndim != want:
        raise _Bad("image", f"shape {img.shape} does not fit encoding {enc}")
    if enc != "jpeg" and not all(1 <= s <= MAX_IMAGE_SIDE for s in img.shape[:2]):
        raise _Bad("image", f"shape {img.shape} is not a plausible image size (1..{MAX_IMAGE_SIDE} px)")
    if enc == "jpeg" and img.size == 0:
        raise _Bad("image", "empty JPEG")


def _all_finite(arrays: list) -> bool:
    """Whether every value of these numeric arrays is finite, in one numpy call per dtype over
    their bytes joined in Python. (Not ``np.concatenate``: it lets go of the GIL around each
    array's copy, and a bus callback thread decoding while its service's main thread runs
    Python waits a switch interval, 5 ms, to get it back each time: a 6-view body_detections
    message took 70-140 ms to decode instead of 1.)"""
    groups: dict = {}
    for a in arrays:
        groups.setdefault(a.dtype, []).append(a.data if a.flags.c_contiguous else a.tobytes())
    return all(np.isfinite(np.frombuffer(b"".join(bufs), dt)).all() for dt, bufs in groups.items())


def _detections_values(body: dict) -> None:
    _time(body, "timestamp_ns")
    views = body["views"]
    arrays = [a for view in views for a in (*view["joints"], *view["pafs"])]
    if _all_finite(arrays):
        return  # one check of every value (a few hundred small arrays); on failure, name it
    for v, view in enumerate(views):
        for j, arr in enumerate(view["joints"]):
            _finite(arr, f"views[{v}].joints[{j}]")
        for p, arr in enumerate(view["pafs"]):
            _finite(arr, f"views[{v}].pafs[{p}]")


def _skeletons_values(body: dict) -> None:
    _time(body, "timestamp_ns")
    for i, person in enumerate(body["people"]):
        j = np.asarray(person["joints"])
        if np.isinf(j).any() or not np.isfinite(j[:, 3]).all():
            raise _Bad(f"people[{i}].joints", "infinite values or a non-finite confidence (a missing joint is NaN xyz, confidence 0)")


_chain("calibration", _calibration_values)
_chain("camera_frame", _camera_frame_values)
_chain("frame_ref", _frame_ref_values)
_chain("body_detections", _detections_values)
_chain("skeletons", _skeletons_values)
for _name in ("hand_detections", "face_detections", "hand_associations", "face_associations"):
    _chain(_name, lambda body: _time(body, "timestamp_ns"))
