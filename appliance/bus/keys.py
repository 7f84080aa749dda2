"""Every Zenoh key expression of the appliance, as functions of the rig name.

Layout (``<rig>`` and ``<camera>``/``<name>`` are single key chunks, no ``/`` or wildcards)::

    mocap/<rig>/cam/<camera>/frame          camera_frame    images from grabbers (real or sim)
    mocap/<rig>/calibration                 calibration     the rig's cameras (also a queryable)
    mocap/<rig>/detections/body             body_detections multi-view BODY25 candidates + PAFs
    mocap/<rig>/detections/hands            hand_detections per view hand boxes/keypoints
    mocap/<rig>/detections/face             face_detections per view face boxes/keypoints
    mocap/<rig>/skeletons                   skeletons       tracked 3D BODY25 people (metres)
    mocap/<rig>/hands                       hand_associations hand boxes per person and side
    mocap/<rig>/faces                       face_associations face boxes per person
    mocap/<rig>/smplx                       smplx           compact SMPL-X-layout parameters
    mocap/<rig>/service/<name>/heartbeat    heartbeat       per service, about once a second
    mocap/<rig>/control/eos                 end_of_stream   a finite stream (replay) has ended
    mocap/<rig>/control/<what>              (other control messages)
    mocap/<rig>/trigger                     trigger         the trigger box's last pulse

The right-hand column is the message type (appliance.bus.schemas) carried on the key.
"""

from __future__ import annotations

from appliance.errors import ConfigError

PREFIX = "mocap"
_FORBIDDEN = set("/*$?#@ ")


def check_name(name: str, what: str = "name") -> str:
    """Raise ConfigError unless ``name`` can be one key chunk (no '/', wildcards or spaces)."""
    if not isinstance(name, str) or not name or set(name) & _FORBIDDEN:
        raise ConfigError(f"{what} {name!r}: must be a non-empty key chunk without any of '/*$?#@ '")
    return name


def _root(rig: str) -> str:
    return f"{PREFIX}/{check_name(rig, 'rig')}"


def camera_frame(rig: str, camera: str) -> str:
    return f"{_root(rig)}/cam/{check_name(camera, 'camera')}/frame"


def camera_frames(rig: str) -> str:
    """Key expression matching every camera's frames."""
    return f"{_root(rig)}/cam/*/frame"


def calibration(rig: str) -> str:
    return f"{_root(rig)}/calibration"


def body_detections(rig: str) -> str:
    return f"{_root(rig)}/detections/body"


def hand_detections(rig: str) -> str:
    return f"{_root(rig)}/detections/hands"


def hand_associations(rig: str) -> str:
    return f"{_root(rig)}/hands"


def face_associations(rig: str) -> str:
    return f"{_root(rig)}/faces"


def face_detections(rig: str) -> str:
    return f"{_root(rig)}/detections/face"


def skeletons(rig: str) -> str:
    return f"{_root(rig)}/skeletons"


def smplx(rig: str) -> str:
    return f"{_root(rig)}/smplx"


def feedback_masks(rig: str) -> str:
    """Soft masks of the fitted people per view (services/feedback_renderer.py)."""
    return f"{_root(rig)}/feedback/masks"


def heartbeat(rig: str, service: str) -> str:
    return f"{_root(rig)}/service/{check_name(service, 'service')}/heartbeat"


def heartbeats(rig: str) -> str:
    """Key expression matching every service's heartbeat."""
    return f"{_root(rig)}/service/*/heartbeat"


def control(rig: str, what: str) -> str:
    return f"{_root(rig)}/control/{check_name(what, 'control')}"


def end_of_stream(rig: str) -> str:
    return control(rig, "eos")


def trigger(rig: str) -> str:
    return f"{_root(rig)}/trigger"


#: symbolic stream names used in config files (``inputs``/``outputs``) -> key function
STREAMS = {
    "calibration": calibration,
    "body_detections": body_detections,
    "hand_detections": hand_detections,
    "face_detections": face_detections,
    "skeletons": skeletons,
    "smplx": smplx,
    "feedback_masks": feedback_masks,
    "end_of_stream": end_of_stream,
}
