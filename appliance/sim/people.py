"""Synthetic people: anny phenotypes of a chosen standing height, and per-vertex albedo.

A :class:`Person` holds the anny phenotype (gender, age, muscle, weight, height,
proportions; anny's [0, 1] values, gender 0 = male, 1 = female) whose rest mesh stands
``height_m`` tall (sole to crown, metres), and the albedo of skin, clothes, hair, shoes.

Body parts (:data:`PART_NAMES`, one label per vertex, shared by everyone because the
topology is shared): 0 skin, 1 upper cloth (a T-shirt: trunk and upper arms), 2 lower
cloth (trousers: below a waist line 7 cm above the hip joints, down to the ankles), 3 hair (top and back of the skull),
4 shoes (feet and toes), 5 eyes (eyeballs). Labels come from the dominant skinning bone of
each vertex plus a few geometric cuts on the default rest mesh (canonical frame).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

PART_NAMES: tuple[str, ...] = ("skin", "upper_cloth", "lower_cloth", "hair", "shoes", "eyes")
PART_INDEX = {n: i for i, n in enumerate(PART_NAMES)}

#: Standing heights the generator draws from (metres).
HEIGHT_RANGE_M = (1.52, 1.93)

_SKIN_TONES = np.array([
    [241, 194, 167], [224, 172, 138], [198, 140, 105], [161, 110, 75], [120, 80, 55], [88, 58, 40],
], dtype=np.float64)
_HAIR = np.array([[30, 22, 18], [60, 40, 25], [110, 75, 40], [180, 150, 95], [90, 90, 90], [15, 15, 15]],
                 dtype=np.float64)
# Distinct, saturated garment colours (upper, lower drawn without repeats inside a scene).
_GARMENTS = np.array([
    [200, 40, 40], [40, 90, 200], [40, 160, 70], [230, 180, 30], [140, 60, 170], [240, 120, 30],
    [30, 170, 170], [220, 220, 220], [50, 50, 60], [120, 200, 240], [230, 90, 150], [110, 140, 40],
], dtype=np.float64)
_SHOES = np.array([[25, 25, 25], [240, 240, 240], [90, 60, 40], [60, 60, 110]], dtype=np.float64)


@dataclass
class Person:
    person_id: int
    #: (6,) anny phenotype values in the model's phenotype_labels order.
    phenotype: np.ndarray
    height_m: float
    skin_rgb: np.ndarray
    upper_rgb: np.ndarray
    lower_rgb: np.ndarray
    hair_rgb: np.ndarray
    shoe_rgb: np.ndarray


def phenotype_for_height(model, gender: float, age: float, muscle: float, weight: float,
                         proportions: float, height_m: float) -> np.ndarray:
    """The phenotype whose rest mesh is ``height_m`` tall; anny's height is linear in its
    ``height`` parameter for fixed other values, so two evaluations solve it exactly."""
    from appliance.bodymodels.anny_model import rest_heights

    rows = torch.tensor([[gender, age, muscle, weight, h, proportions] for h in (0.0, 1.0)],
                        dtype=torch.float32)
    h0, h1 = (float(x) for x in rest_heights(model, rows))
    x = float(np.clip((height_m - h0) / (h1 - h0), 0.0, 1.0))
    return np.array([gender, age, muscle, weight, x, proportions], dtype=np.float32)


def make_people(model, count: int, rng: np.random.Generator, first_id: int = 0) -> list[Person]:
    """``count`` distinct people (heights spread over :data:`HEIGHT_RANGE_M`, varied build,
    skin tone, clothes). Deterministic for a given generator state."""
    if count < 1:
        raise ValueError(f"need at least one person, got {count}")
    lo, hi = HEIGHT_RANGE_M
    # Spread heights: one per stratum, shuffled, so any scene mixes short and tall people.
    strata = (np.arange(count) + rng.uniform(0.1, 0.9, count)) / count
    heights = lo + (hi - lo) * rng.permutation(strata)
    garment_order = rng.permutation(len(_GARMENTS))
    people = []
    for i in range(count):
        tall = (heights[i] - lo) / (hi - lo)
        gender = float(np.clip(rng.normal(0.75 - 0.6 * tall, 0.2), 0.0, 1.0))
        phen = phenotype_for_height(
            model,
            gender=round(gender, 3),
            age=round(float(rng.uniform(0.55, 0.9)), 3),
            muscle=round(float(rng.uniform(0.25, 0.8)), 3),
            weight=round(float(rng.uniform(0.2, 0.85)), 3),
            proportions=round(float(rng.uniform(0.3, 0.7)), 3),
            height_m=float(heights[i]),
        )
        upper = _GARMENTS[garment_order[(2 * i) % len(_GARMENTS)]]
        lower = _GARMENTS[garment_order[(2 * i + 1) % len(_GARMENTS)]] * 0.7
        people.append(Person(
            person_id=first_id + i,
            phenotype=phen,
            height_m=float(heights[i]),
            skin_rgb=_SKIN_TONES[rng.integers(len(_SKIN_TONES))],
            upper_rgb=upper,
            lower_rgb=lower,
            hair_rgb=_HAIR[rng.integers(len(_HAIR))],
            shoe_rgb=_SHOES[rng.integers(len(_SHOES))],
        ))
    return people


@functools.lru_cache(maxsize=4)
def vertex_parts(model) -> np.ndarray:
    """(V,) int8 body-part label of every vertex (see :data:`PART_NAMES`)."""
    from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE, dominant_bone

    rest = model.rest(torch.tensor([DEFAULT_PHENOTYPE]))
    v = rest.vertices[0].numpy()
    heads = rest.bone_heads[0].numpy()
    dom = dominant_bone(model)
    names = [model.bone_labels[b] for b in dom]
    parts = np.zeros(model.num_vertices, dtype=np.int8)
    for i, n in enumerate(names):
        if n.startswith(("spine", "clavicle", "shoulder01", "upperarm", "breast")):
            parts[i] = PART_INDEX["upper_cloth"]
        elif n.startswith(("pelvis", "upperleg", "lowerleg", "root")):
            parts[i] = PART_INDEX["lower_cloth"]
        elif n.startswith(("foot", "toe")):
            parts[i] = PART_INDEX["shoes"]
        elif n.startswith("eye."):
            parts[i] = PART_INDEX["eyes"]
    # Trouser hems end just above the ankle; the shirt covers the waist down to the hips.
    ankle_z = heads[model.bone_index["foot.L"], 2]
    low = (parts == PART_INDEX["lower_cloth"]) & (v[:, 2] < ankle_z + 0.02)
    parts[low] = PART_INDEX["shoes"]
    # one horizontal waist line between shirt and trousers (trunk and thigh vertices)
    hip_z = heads[model.bone_index["upperleg01.L"], 2]
    waist_z = hip_z + 0.07
    trunk = np.array([n.startswith(("spine", "root", "pelvis", "upperleg")) for n in names])
    parts[trunk & (v[:, 2] > waist_z)] = PART_INDEX["upper_cloth"]
    parts[trunk & (v[:, 2] <= waist_z)] = PART_INDEX["lower_cloth"]
    # Hair: the skull above the brows, except the face; the back of the head down to the ears.
    head = model.bone_index["head"]
    hb = heads[head]
    skull = np.array([n in ("head", "neck03") for n in names])
    brow_z = hb[2] + 0.06
    face_front = v[:, 1] < hb[1] - 0.06
    hair = skull & (((v[:, 2] > brow_z) & ~(face_front & (v[:, 2] < brow_z + 0.035)))
                    | ((v[:, 1] > hb[1] + 0.01) & (v[:, 2] > hb[2] + 0.01)))
    parts[hair] = PART_INDEX["hair"]
    return parts


@functools.lru_cache(maxsize=4)
def iris_vertices(model) -> np.ndarray:
    """Eyeball vertices within 17 degrees of the eye's forward axis (-y at rest) seen from
    the eye centre: coloured dark, so the rendered eyes show where they look."""
    from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE, dominant_bone

    rest = model.rest(torch.tensor([DEFAULT_PHENOTYPE]))
    v = rest.vertices[0].numpy().astype(np.float64)
    dom = dominant_bone(model)
    out = []
    for side in "LR":
        bone = model.bone_index[f"eye.{side}"]
        ids = np.flatnonzero(dom == bone)
        d = v[ids] - rest.bone_heads[0, bone].numpy()
        cos = -d[:, 1] / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        out.append(ids[cos > np.cos(np.radians(17.0))])
    return np.concatenate(out)


def vertex_colors(model, people: list[Person]) -> np.ndarray:
    """(P, V, 3) uint8 albedo per person and vertex (eyes: white with a dark iris)."""
    parts = vertex_parts(model)
    out = np.zeros((len(people), len(parts), 3), dtype=np.uint8)
    eye = np.array([235, 235, 230], dtype=np.float64)
    iris = iris_vertices(model)
    for p, person in enumerate(people):
        table = np.stack([person.skin_rgb, person.upper_rgb, person.lower_rgb, person.hair_rgb,
                          person.shoe_rgb, eye])
        out[p] = np.clip(table[parts], 0, 255).astype(np.uint8)
        out[p, iris] = (60, 42, 30)
    return out
