"""Pose a body model from one ``smplx`` stream person: what a client does to drive an avatar.

:class:`Poser` keeps one rest body per distinct shape and turns a person record
(:mod:`appliance.fitting.stream`) into its 55 SMPL-X-layout joints (metres, world) and, on
request, the full mesh, with the same kinematics the fitter uses
(:mod:`appliance.fitting.kinematics`), so the joints match the fitted ones.
"""

from __future__ import annotations

import numpy as np
import torch

from appliance.fitting.kinematics import Kinematics, ShapeBatch
from appliance.fitting.layout import make_layout
from appliance.fitting.stream import params_from_record


class Poser:
    """Joints and meshes of stream people for one backend (default: anny)."""

    def __init__(self, model=None, max_shapes: int = 64, landmarks: str = "smplx55"):
        if model is None:
            from appliance.bodymodels.anny_model import load_anny_model

            model = load_anny_model()
        from appliance.fitting.fitter import model_regressors

        self.model = model
        self.layout = make_layout(len(model.expression_labels), "jaw" in model.bone_labels)
        if landmarks == "smplx55":
            reg = model_regressors(model)["smplx55"]
        elif landmarks == "fitting":  # BODY25 + hands + face68, the fitter's landmarks
            from appliance.fitting.fitter import landmark_set

            reg = landmark_set(model)
        else:
            raise ValueError(f"landmarks must be 'smplx55' or 'fitting', got {landmarks!r}")
        self.kin = Kinematics(model, reg, self.layout)
        self._rest: dict[bytes, tuple] = {}
        self.max_shapes = max_shapes

    def _shape(self, shape: np.ndarray):
        shape = np.asarray(shape, dtype=np.float32)
        key = shape.tobytes()
        hit = self._rest.get(key)
        if hit is None:
            if len(self._rest) >= self.max_shapes:
                self._rest.pop(next(iter(self._rest)))
            rest = self.model.rest(torch.tensor(shape[None]))
            hit = (rest, self.kin.body_shape(rest))
            self._rest[key] = hit
        return hit

    def vector(self, person: dict) -> np.ndarray:
        return self.layout.pack(params_from_record(person, self.layout.has_jaw))

    def joints(self, person: dict) -> np.ndarray:
        """(55, 3) SMPL-X-layout joints (metres, world) of one stream person (with
        ``landmarks="fitting"``: (135, 3) BODY25, left hand 21, right hand 21, face 68)."""
        _, shape = self._shape(person["shape"])
        return self.kin.points(ShapeBatch.stack([shape]), self.vector(person)[None])[0]

    def mesh(self, person: dict, vertices: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) posed vertices (metres, world, float32) and (F, 3) triangles of one person.
        ``vertices``: only these vertex indices are posed, (len(vertices), 3) in their order (a
        decimated mesh's kept vertices: skinning and expressions cost what they keep)."""
        rest, shape = self._shape(person["shape"])
        x = self.vector(person)[None]
        posed = self.kin.forward(ShapeBatch.stack([shape]), x)
        T = np.zeros((1, self.kin.num_bones, 4, 4))
        T[..., :3, :3] = posed.skin_rot
        T[..., :3, 3] = posed.skin_t
        T[..., 3, 3] = 1.0
        T = torch.tensor(T, dtype=torch.float32)
        ids = torch.arange(self.model.num_vertices) if vertices is None else torch.as_tensor(vertices, dtype=torch.long)
        verts = rest.vertices if vertices is None else rest.vertices[:, ids]
        if len(self.model.expression_labels):
            w = torch.tensor(x[:, self.layout.slice("expression")], dtype=torch.float32)
            verts = verts + self.model.expression_offsets(w, ids)
        if vertices is None:
            v = self.model.skin_all_vertices(verts, T)[0].numpy()
        else:
            v = self.model.skin(verts, ids, T)[0].numpy()
        return v, self.faces

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) triangles of the full mesh (one array, the same object at every call)."""
        if getattr(self, "_faces", None) is None:
            self._faces = self.model.faces.numpy()
        return self._faces
