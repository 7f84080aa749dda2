"""The interface a body-model backend implements for the simulator and the fitter.

A backend exposes one mesh topology shared by every person, a tree of bones, and three
batched operations (all float32 torch tensors, metres, the model's own canonical frame):

- :meth:`BodyModel.rest` -- the rest (unposed) body of given phenotypes;
- :meth:`BodyModel.forward_kinematics` -- posed bone transforms from per-bone rotations;
- :meth:`BodyModel.skin` -- linear blend skinning of any subset of "points", where the
  points are the mesh vertices followed by one virtual point per bone head (index
  ``num_vertices + bone``), so joint centres and surface landmarks share one code path.

The canonical frame of :mod:`appliance.bodymodels.anny_model` is z up, x towards the
person's own left, -y forward (the person looks along -y); the simulator turns it into the
world frame with a yaw about z and a translation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import torch


@dataclass
class RestBody:
    """Rest state of a batch of P phenotypes (canonical frame, metres, float32)."""

    #: (P, V, 3) rest vertices (no expression).
    vertices: torch.Tensor
    #: (P, J, 4, 4) rest bone poses (bone frame -> canonical frame).
    bone_poses: torch.Tensor
    #: (P, 6) phenotype parameters in :attr:`BodyModel.phenotype_labels` order, in [0, 1].
    phenotypes: torch.Tensor

    @property
    def bone_heads(self) -> torch.Tensor:
        """(P, J, 3) rest bone heads (joint centres)."""
        return self.bone_poses[..., :3, 3]

    def points(self) -> torch.Tensor:
        """(P, V + J, 3): the vertices followed by the bone heads (the skinnable points)."""
        return torch.cat([self.vertices, self.bone_heads], dim=1)


class BodyModel(Protocol):
    """What the simulator needs from a body model (see module docstring)."""

    name: str
    #: (F, 3) int64 triangles.
    faces: torch.Tensor
    num_vertices: int
    bone_labels: Sequence[str]
    bone_parents: Sequence[int]
    phenotype_labels: Sequence[str]
    expression_labels: Sequence[str]

    def rest(self, phenotypes: torch.Tensor, keep: bool = True) -> RestBody:
        """Rest bodies of (P, len(phenotype_labels)) phenotype values; ``keep=False``: a one-off
        (a backend that caches rest bodies does not keep this one)."""
        ...

    def expression_offsets(self, weights: torch.Tensor, point_indices: torch.Tensor) -> torch.Tensor:
        """(B, S, 3) rest-pose offsets of points ``point_indices`` for (B, E) expression weights."""
        ...

    def forward_kinematics(
        self, rest_bone_poses: torch.Tensor, rotations: torch.Tensor, root_translation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed (transforms, bone_poses), each (B, J, 4, 4), for (B, J, 3, 3) local rotations."""
        ...

    def skin(
        self, rest_points: torch.Tensor, point_indices: torch.Tensor, transforms: torch.Tensor
    ) -> torch.Tensor:
        """(B, S, 3) posed points from (B, S, 3) rest points with indices ``point_indices``."""
        ...
