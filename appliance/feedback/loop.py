"""The feedback loop in one process (evaluation): associate frame t with the masks of the
models fitted at frame t-1, then fit frame t and render its masks for t+1.

What the services do over the bus (association -> fitting -> feedback renderer ->
association), in order, for offline evaluation (``appliance eval shelf --feedback on``).
Body-only fitting (hands and face terms off), as the Shelf protocol needs.
"""

from __future__ import annotations

import numpy as np

from appliance.feedback.inbox import FeedbackInbox
from appliance.feedback.rendered import MeshMaskRenderer, decimate_faces, masks_to_views


class FeedbackLoop:
    """Fit + render after each association step; masks for the next step.

    Args:
        cameras: the rig (CameraGroup).
        scale, falloff_px, keep_faces: as the feedback renderer's settings.
        fallback: tracks not fitted yet: "capsule" or "none".
    """

    def __init__(self, cameras, scale: float = 0.125, falloff_px: float = 40.0, keep_faces: float = 0.25,
                 fallback: str = "capsule"):
        from appliance.fitting import FittingConfig, TotalFitter
        from appliance.fitting.posing import Poser

        self.cameras = cameras
        self.fitter = TotalFitter(cameras, FittingConfig(hands=False, face=False))
        self.fitter.shapes.warm_up()
        self.poser = Poser(self.fitter.model)
        self.renderer = MeshMaskRenderer(list(cameras), scale, falloff_px)
        self.keep_faces = keep_faces
        self.inbox = FeedbackInbox(cameras.names, max_age=1, fallback=fallback)
        self._faces = None
        self.fitted: list = []  # the last frame's fit results

    def masks_for(self, t: int, associator):
        """FeedbackMasks for associating frame ``t`` (tracker slot order), or None."""
        tr = associator.tracker
        joints, valid = tr.previous()
        return self.inbox.for_frame(t, tr.ids, self.cameras, joints, valid)

    def after_step(self, t: int, people) -> list:
        """Fit frame ``t``'s reported people (Person3D: id, (25, 4) joints), render their
        masks for frame t+1; returns the fit results."""
        from appliance.fitting import PersonObservation
        from appliance.fitting.stream import person_record

        obs = [PersonObservation(int(p.id), np.asarray(p.joints, np.float64)) for p in people]
        res = self.fitter.fit(t, obs) if obs else []
        meshes, ids = [], []
        for r in res:
            v, f = self.poser.mesh(person_record(r, self.fitter.model.expression_labels))
            if self._faces is None or self._faces[0] is not f:
                self._faces = (f, decimate_faces(f, self.keep_faces))
            meshes.append((v, self._faces[1]))
            ids.append(int(r.track_id))
        masks = self.renderer.render(meshes)
        self.inbox.add({"frame": t, "scale": masks.scale, "falloff_px": self.renderer.falloff_px,
                        "views": masks_to_views(masks, ids, self.cameras.names)})
        self.fitted = res
        return res
