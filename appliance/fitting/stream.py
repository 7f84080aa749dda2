"""The compact per-person record of the ``smplx`` stream, built from fitting results and read back.

One person is a dict of small numpy arrays (the ``people`` items of the ``smplx`` message,
appliance.bus.schemas): ``id``, ``transl`` (3,) f4 metres, ``global_orient`` (3,) f4 and
``body_pose`` (21, 3) f4 axis-angle radians, ``jaw_pose``/``leye_pose``/``reye_pose`` (3,) f2,
``left_hand_pose``/``right_hand_pose`` (15, 3) f2, ``shape`` (S,) f4, ``expression`` (E,) f2,
``confidence`` (4,) f2 [body, left hand, right hand, face], optionally ``joints`` (55, 3) f4.
Body and root stay float32 so that a client posing the model reproduces the fitted joints to
well under 2 mm; fingers, eyes, jaw and expressions are float16 (<= 0.05 mm at the finger tips).
The conventions (axes, units, rest pose, joint order) are in docs/smplx_stream.md and
:mod:`appliance.fitting.layout`.
"""

from __future__ import annotations

import numpy as np

from appliance.fitting.layout import jaw_pose_from_expression

#: label tables named by the message's ``shape_labels`` / ``expression_labels``
LABELS: dict[str, tuple[str, ...]] = {}


def anny_labels() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """anny's phenotype and expression labels (fixed by the anny model; listed here so that
    clients need not load anny to read the stream)."""
    return ANNY_PHENOTYPE, ANNY_EXPRESSIONS


ANNY_PHENOTYPE = ("gender", "age", "muscle", "weight", "height", "proportions")
ANNY_EXPRESSIONS = (
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "cheekPuff",
    "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft", "eyeBlinkRight", "eyeLookDownLeft",
    "eyeLookDownRight", "eyeLookInLeft", "eyeLookInRight", "eyeLookOutLeft", "eyeLookOutRight",
    "eyeLookUpLeft", "eyeLookUpRight", "eyeSquintLeft", "eyeSquintRight", "eyeWideLeft", "eyeWideRight",
    "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimpleLeft", "mouthDimpleRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthFunnel", "mouthLeft", "mouthLowerDownLeft",
    "mouthLowerDownRight", "mouthPressLeft", "mouthPressRight", "mouthPucker", "mouthRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmileLeft",
    "mouthSmileRight", "mouthStretchLeft", "mouthStretchRight", "mouthUpperUpLeft", "mouthUpperUpRight",
    "noseSneerLeft", "noseSneerRight", "tongueOut",
)
LABELS["anny_phenotype"] = ANNY_PHENOTYPE
LABELS["arkit52"] = ANNY_EXPRESSIONS
LABELS["smplx_betas10"] = tuple(f"beta{i}" for i in range(10))
LABELS["smplx_expression10"] = tuple(f"expression{i}" for i in range(10))

PART_ORDER = ("body", "left_hand", "right_hand", "face")


def label_names(model) -> tuple[str, str]:
    """(shape label table, expression label table) of a backend."""
    if model.name == "anny":
        return "anny_phenotype", "arkit52"
    return f"smplx_betas{len(model.phenotype_labels)}", f"smplx_expression{len(model.expression_labels)}"


def person_record(result, expression_labels, with_joints: bool = False) -> dict:
    """One ``smplx`` message person from a :class:`appliance.fitting.observations.FitResult`."""
    p = result.params
    f4, f2 = np.float32, np.float16
    jaw = p.get("jaw_pose")
    if jaw is None:
        jaw = jaw_pose_from_expression(p["expression"], expression_labels)
    out = {
        "id": int(result.track_id),
        "transl": np.asarray(p["transl"], f4),
        "global_orient": np.asarray(p["global_orient"], f4),
        "body_pose": np.asarray(p["body_pose"], f4).reshape(21, 3),
        "jaw_pose": np.asarray(jaw, f2),
        "leye_pose": np.asarray(p["leye_pose"], f2),
        "reye_pose": np.asarray(p["reye_pose"], f2),
        "left_hand_pose": np.asarray(p["left_hand_pose"], f2).reshape(15, 3),
        "right_hand_pose": np.asarray(p["right_hand_pose"], f2).reshape(15, 3),
        "shape": np.asarray(result.shape, f4),
        "expression": np.asarray(p["expression"], f2),
        "confidence": np.array([result.confidence.get(k, 0.0) for k in PART_ORDER], f2),
    }
    if with_joints:
        out["joints"] = np.asarray(result.joints55, f4)
    return out


def params_from_record(person: dict, has_jaw: bool = False) -> dict:
    """The named parameters (float64) of one message person, as :class:`ParamLayout.pack` takes them."""
    names = ["transl", "global_orient", "body_pose", "leye_pose", "reye_pose", "left_hand_pose",
             "right_hand_pose", "expression"] + (["jaw_pose"] if has_jaw else [])
    return {n: np.asarray(person[n], dtype=np.float64) for n in names}
