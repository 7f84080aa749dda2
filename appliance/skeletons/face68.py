"""iBUG 68-point face landmarks and their realisation on anny.

Order (iBUG 300-W): 0-16 jaw contour from the person's right ear level over the chin to
the left, 17-21 right brow (outer to inner), 22-26 left brow (inner to outer), 27-30 nose
bridge to tip, 31-35 nostril base right to left, 36-41 right eye (outer corner, upper lid,
inner corner, lower lid), 42-47 left eye (inner corner, upper lid, outer corner, lower
lid), 48-59 outer lip contour from the right mouth corner, 60-67 inner lip contour.
"Right" is the person's own right (the image left in a frontal view).

On anny each landmark is one mesh vertex, chosen once on the default-phenotype rest mesh
(the topology is shared, so the vertex keeps its meaning for every phenotype and
expression): the frontmost face-skin vertex near a target (x, z) position that was read
off a frontal rendering of that mesh (canonical frame: x = person's left, z up, metres).
Upper and lower inner-lip points are told apart by how the vertex moves with ``jawOpen``.
"""

from __future__ import annotations

import functools

import numpy as np

from appliance.bodymodels.landmarks import LandmarkRegressor

NUM_LANDMARKS = 68
JOINT_NAMES: tuple[str, ...] = (
    tuple(f"jaw_{i:02d}" for i in range(17))
    + tuple(f"right_brow_{i}" for i in range(5))
    + tuple(f"left_brow_{i}" for i in range(5))
    + tuple(f"nose_bridge_{i}" for i in range(4))
    + tuple(f"nostril_{i}" for i in range(5))
    + tuple(f"right_eye_{i}" for i in range(6))
    + tuple(f"left_eye_{i}" for i in range(6))
    + tuple(f"outer_lip_{i:02d}" for i in range(12))
    + tuple(f"inner_lip_{i}" for i in range(8))
)

# Target (x, z) of the person's right half (x <= 0) of the default anny face, metres.
_JAW_RIGHT = [(-0.0725, 0.692), (-0.0715, 0.679), (-0.0695, 0.666), (-0.0665, 0.653),
              (-0.0620, 0.640), (-0.0565, 0.629), (-0.0480, 0.616), (-0.0320, 0.601)]
_CHIN = (0.0, 0.5895)
_BROW_RIGHT = [(-0.052, 0.7035), (-0.044, 0.709), (-0.034, 0.712), (-0.024, 0.711), (-0.013, 0.7075)]
_NOSE_BRIDGE = [(0.0, 0.697), (0.0, 0.686), (0.0, 0.675), (0.0, 0.662)]
_NOSTRIL = [(-0.0105, 0.6535), (-0.0055, 0.652), (0.0, 0.6512), (0.0055, 0.652), (0.0105, 0.6535)]
_EYE_RIGHT = [(-0.0431, 0.6958), (-0.0344, 0.7000), (-0.0257, 0.7002), (-0.0170, 0.6930),
              (-0.0257, 0.6915), (-0.0344, 0.6914)]
_OUTER_LIP = [(-0.0215, 0.6290), (-0.0145, 0.6322), (-0.0065, 0.6340), (0.0, 0.6336),
              (0.0065, 0.6340), (0.0145, 0.6322), (0.0215, 0.6290), (0.0145, 0.6205),
              (0.0065, 0.6172), (0.0, 0.6167), (-0.0065, 0.6172), (-0.0145, 0.6205)]
_INNER_LIP = [(-0.0195, 0.6290), (-0.0085, 0.6295), (0.0, 0.6295), (0.0085, 0.6295),
              (0.0195, 0.6290), (0.0085, 0.6285), (0.0, 0.6285), (-0.0085, 0.6285)]
#: +1 = upper lip (moves least with jawOpen), -1 = lower lip, 0 = either.
_INNER_LIP_SIDE = [0, 1, 1, 1, 0, -1, -1, -1]


def _mirror(points):
    return [(-x, z) for x, z in points]


def targets() -> np.ndarray:
    """(68, 2) target (x, z) positions on the default anny face (metres, canonical frame)."""
    jaw = _JAW_RIGHT + [_CHIN] + _mirror(_JAW_RIGHT)[::-1]
    brows = _BROW_RIGHT + _mirror(_BROW_RIGHT)[::-1]
    eye_r = _EYE_RIGHT
    # left eye: inner corner, upper lid (inner -> outer), outer corner, lower lid (outer -> inner)
    m = _mirror(_EYE_RIGHT)
    eye_l = [m[3], m[2], m[1], m[0], m[5], m[4]]
    pts = jaw + brows + _NOSE_BRIDGE + _NOSTRIL + eye_r + eye_l + _OUTER_LIP + _INNER_LIP
    assert len(pts) == NUM_LANDMARKS
    return np.asarray(pts, dtype=np.float64)


@functools.lru_cache(maxsize=4)
def face68_vertex_ids(model) -> np.ndarray:
    """(68,) anny vertex index of each landmark (see module docstring)."""
    import torch

    from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE, dominant_bone

    rest = model.rest(torch.tensor([DEFAULT_PHENOTYPE]))
    v = rest.vertices[0].numpy().astype(np.float64)
    dom = dominant_bone(model)
    eyes = {model.bone_index["eye.L"], model.bone_index["eye.R"]}
    head_y = float(rest.bone_heads[0, model.bone_index["head"], 1])
    skin = np.nonzero(~np.isin(dom, list(eyes)) & (v[:, 1] < head_y) & (v[:, 2] > 0.55))[0]
    jaw_open = model.expression_labels.index("jawOpen")
    w = torch.zeros((1, len(model.expression_labels)))
    w[0, jaw_open] = 1.0
    dz = model.expression_offsets(w, torch.as_tensor(skin))[0, :, 2].numpy()
    out = np.zeros(NUM_LANDMARKS, dtype=np.int64)
    tgt = targets()
    for k, (x, z) in enumerate(tgt):
        planar = np.hypot(v[skin, 0] - x, v[skin, 2] - z)
        ok = np.ones(len(skin), dtype=bool)
        if k >= 60:
            side = _INNER_LIP_SIDE[k - 60]
            if side == 1:
                ok = dz > -0.002
            elif side == -1:
                ok = dz < -0.004
        radius = 0.0025
        while True:
            cand = np.nonzero(ok & (planar < radius))[0]
            if len(cand) or radius > 0.02:
                break
            radius *= 1.5
        if not len(cand):
            raise RuntimeError(f"no anny vertex near face landmark {k} target {(x, z)}")
        front = v[skin[cand], 1].min()
        cand = cand[v[skin[cand], 1] < front + 0.004]
        out[k] = skin[cand[np.argmin(planar[cand])]]
    return out


@functools.lru_cache(maxsize=4)
def crown_vertex_id(model) -> int:
    """The top-of-skull vertex (highest point of the default rest head)."""
    import torch

    from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE

    v = model.rest(torch.tensor([DEFAULT_PHENOTYPE])).vertices[0].numpy()
    return int(np.argmax(v[:, 2]))


@functools.lru_cache(maxsize=4)
def face68_regressor(model) -> LandmarkRegressor:
    """The 68 landmarks as a regressor (one vertex each)."""
    ids = face68_vertex_ids(model)
    return LandmarkRegressor.from_terms(JOINT_NAMES, [[(int(i), 1.0)] for i in ids])
