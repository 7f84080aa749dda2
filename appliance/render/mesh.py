"""Triangle meshes handed to the renderer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    """One renderable object (usually one person).

    Attributes:
        vertices: (V, 3) float32 world coordinates in metres (z up).
        faces: (F, 3) int32 vertex indices. Winding may be either way (a closed mesh's
            orientation is detected from its signed volume for shading).
        colors: (V, 3) uint8 RGB vertex colours (interpolated across faces).
        instance: person index written to the instance mask (>= 0); -1 is reserved for
            background and room.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    instance: int = 0

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices)
        f = np.asarray(self.faces)
        c = np.asarray(self.colors)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Mesh.vertices must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"Mesh.faces must have shape (F, 3), got {f.shape}")
        if c.ndim == 1 and c.shape == (3,):
            c = np.broadcast_to(c, v.shape)
        if c.shape != v.shape:
            raise ValueError(f"Mesh.colors must have shape {v.shape} (one RGB per vertex), got {c.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"Mesh.faces index outside [0, {len(v)}): min {f.min()}, max {f.max()}")
        if not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"Mesh.faces must be integers, got {f.dtype}")
        if int(self.instance) != self.instance or self.instance < 0 or self.instance > 32767:
            raise ValueError(f"Mesh.instance must be an integer in [0, 32767], got {self.instance!r}")
        self.vertices = np.ascontiguousarray(v, dtype=np.float32)
        self.faces = np.ascontiguousarray(f, dtype=np.int32)
        self.colors = np.ascontiguousarray(c, dtype=np.uint8)
        self.instance = int(self.instance)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])
