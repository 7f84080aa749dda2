"""Feedback renderer: fitted body models in, per-view soft person masks out (paper section
"Feedback Mechanism").

For every ``smplx`` frame it poses each person's mesh (appliance.fitting.posing.Poser, the
fitting's backend), renders all of them together into every view with the numba z-buffer
rasterizer at ``scale`` x the image size (the depth buffer decides who is seen where people
overlap) and softens each person's mask into the occupancy tau in [0, 1] (1 inside, falling
linearly to 0 over ``falloff_px`` full-resolution pixels outside;
appliance.feedback.rendered). The association service (``feedback = "rendered"``) reweights
the next frame's temporal edges with it.

Inputs:
    mocap/<rig>/calibration           calibration (subscription; at start-up also queried)
    mocap/<rig>/smplx                 smplx (fitted people, docs/smplx_stream.md)
    mocap/<rig>/control/eos           end_of_stream of smplx -> forwarded for feedback_masks
Outputs:
    mocap/<rig>/feedback/masks        feedback_masks: frame rendered from, scale, falloff_px,
                                      per view per person {id, y0, x0, tau uint8 (h, w)}
    mocap/<rig>/control/eos           end_of_stream (stream = feedback masks key)
Settings ([services.feedback_renderer]):
    scale = 0.125      mask size / image size (128 x 128 masks of 1024 x 1024 views) [0.01..1.0]
    falloff_px = 40.0  full-resolution pixels over which tau falls from 1 to 0 [>= 0.0]
    keep_faces = 0.25  fraction of the mesh's triangles drawn (a regular subset) [0.01..1.0]
    body_model = ""    "" = the [fitting] table's body model (anny by default)
An empty smplx frame (nobody fitted) still gets a message (with no people), so the
association knows the renderer is keeping up.
"""

from __future__ import annotations

import sys
import time

from appliance.bus import keys
from appliance.bus.convert import cameras_from_body
from appliance.bus.schemas import MessageError
from appliance.feedback.rendered import MeshMaskRenderer, decimate_faces, masks_to_views
from appliance.service.base import Service, main
from appliance.service.config import Setting


class FeedbackRendererService(Service):
    """Render every fitted person into every view; publish soft masks for the next frame."""

    WARM_UP_KERNELS = ("appliance.geometry.camera",)  # projects through the lens model
    SETTINGS = (
        Setting("scale", 0.125, "mask size / image size (128 x 128 masks of 1024 x 1024 views)", min=0.01, max=1.0),
        Setting("falloff_px", 40.0, "full-resolution pixels over which tau falls from 1 to 0", min=0.0),
        Setting("keep_faces", 0.25, "fraction of the mesh's triangles drawn (a regular subset)", min=0.01, max=1.0),
        Setting("body_model", "", '"" = the [fitting] table\'s body model (anny by default)'),
    )

    def configure(self, s):
        self.scale = s.get("scale")
        self.falloff_px = s.get("falloff_px")
        self.keep_faces = s.get("keep_faces")
        self.body_model = s.get("body_model")
        self.renderer = None
        self.cameras = None
        self._faces: dict[int, object] = {}
        self._published = 0
        self.render_seconds = 0.0

    def setup(self):
        from appliance.fitting import FittingConfig
        from appliance.fitting.posing import Poser

        table = dict(self.config.get("fitting", {}))
        if self.body_model:
            table["body_model"] = self.body_model
        from appliance.bodymodels.smplx_model import load_body_model

        model = load_body_model(FittingConfig.from_table(table).body_model_table(), "feedback_renderer")
        self.poser = Poser(model)
        self.subscribe_calibration(self.on_calibration)
        self.subscribe(keys.smplx(self.rig), "smplx", self.on_smplx)
        self.pub = self.publisher(keys.feedback_masks(self.rig), "feedback_masks")
        self.pub_eos = self.publisher(keys.end_of_stream(self.rig), "end_of_stream", control=True)

    def on_calibration(self, body, key):
        self.cameras = cameras_from_body(body)
        self.renderer = MeshMaskRenderer(list(self.cameras), self.scale, self.falloff_px)

    def _decimated(self, faces):
        hit = self._faces.get(id(faces))
        if hit is None or hit[0] is not faces:
            hit = self._faces[id(faces)] = (faces, decimate_faces(faces, self.keep_faces))
        return hit[1]

    def on_smplx(self, body, key):
        if self.renderer is None:
            raise MessageError("smplx", "", "no calibration received yet")
        t0 = time.perf_counter()
        ids, meshes = [], []
        for p in body["people"]:
            v, f = self.poser.mesh(p)
            ids.append(int(p["id"]))
            meshes.append((v, self._decimated(f)))
        masks = self.renderer.render(meshes)
        self.render_seconds += time.perf_counter() - t0
        self.pub.put({
            "frame": int(body["frame"]), "timestamp_ns": int(body["timestamp_ns"]),
            "scale": self.scale, "falloff_px": self.falloff_px,
            "views": masks_to_views(masks, ids, self.cameras.names),
        })
        self._published += 1

    def on_end_of_stream(self, body):
        if body["stream"] == keys.smplx(self.rig):
            self.pub_eos.put({"source": self.section, "stream": self.pub.key, "frames": self._published})

    def teardown(self):
        if self._published:
            self.log.info("%d frames, %.1f ms/frame (posing + rendering)", self._published,
                          1000 * self.render_seconds / self._published)


if __name__ == "__main__":
    sys.exit(main(FeedbackRendererService))
