"""Association: multi-view BODY25 detections in, tracked 3D skeletons out.

Thin wrapper of the library Associator (appliance.association): per detection message it calls
``Associator.step`` and publishes every person's 3D skeleton (BODY25 order, metres, world
frame, per-joint confidence, track id). The Associator is (re)built when the calibration
changes; tracks persist otherwise.

Inputs:
    mocap/<rig>/calibration           calibration (subscription; at start-up also queried)
    mocap/<rig>/detections/body       body_detections (pixels)
    mocap/<rig>/control/eos           end_of_stream of detections/body -> forwarded for skeletons
Outputs:
    mocap/<rig>/skeletons             skeletons: per person id + (25, 4) x y z metres, confidence
                                      (+ per-candidate person ids, see publish_assignment)
    mocap/<rig>/control/eos           end_of_stream (stream = skeletons key)
Settings ([services.association]):
    associator = "appliance.association"  module providing Associator and AssociationConfig
                                          ("module:Class" picks another class of the module)
    association_config = ""               optional TOML file whose [association] table (or whole
                                          content) configures the Associator
    publish_assignment = true             add Associator.last_assignment (person id of every 2D
                                          candidate) to the skeletons message
  and the top-level ``[association]`` table of the config (overrides the file's values).
A detection message whose views do not match the calibration is rejected (counted).
"""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

import numpy as np

from appliance.bus import keys
from appliance.bus.convert import cameras_from_body, detections_from_body, skeletons_body
from appliance.bus.schemas import MessageError
from appliance.errors import ConfigError
from appliance.service.base import Service, main
from appliance.service.config import Setting, load_config


REPO = Path(__file__).resolve().parents[1]


class AssociationService(Service):
    """Run 4D association on multi-view BODY25 detections; publish tracked 3D skeletons."""

    SETTINGS = (
        Setting("associator", "appliance.association", 'module providing Associator and AssociationConfig '
                '("module:Class" picks another class of the module)'),
        Setting("association_config", "", "optional TOML file whose [association] table (or whole content) "
                "configures the Associator"),
        Setting("publish_assignment", True, "add Associator.last_assignment (person id of every 2D candidate) "
                "to the skeletons message"),
    )

    def configure(self, s):
        spec = s.get("associator", "appliance.association", str)
        module_name, _, class_name = spec.partition(":")
        try:
            mod = importlib.import_module(module_name)
            self._associator_cls = getattr(mod, class_name or "Associator")
        except (ImportError, AttributeError) as exc:
            raise ConfigError(
                f"[services.{self.section}] associator = {spec!r}: cannot load the Associator ({exc})"
            ) from None
        self._config_cls = getattr(mod, "AssociationConfig", None)
        table: dict = {}
        path = s.get("association_config", "", str)
        if path:
            p = Path(path)
            if not p.is_absolute() and not p.exists() and (REPO / p).exists():
                p = REPO / p  # relative to the repo root when not found from the current folder
            file_cfg = load_config(p)
            table.update(file_cfg.get("association", file_cfg))
        table.update(self.config.get("association", {}))
        self.association_table = table
        self.assoc_config = self._config_cls.from_dict(table) if self._config_cls is not None else table
        self.associator = None
        self.cameras = None
        self._calib_sig = None
        self._published = 0
        self.publish_assignment = s.get("publish_assignment", True, bool)
        self.step_seconds = 0.0  # total time in Associator.step
        self._early: list[dict] = []  # replay: detections that overtook the calibration

    def setup(self):
        rig = self.rig
        self.subscribe_calibration(self.on_calibration)
        self.subscribe(keys.body_detections(rig), "body_detections", self.on_detections)
        self.pub_skel = self.publisher(keys.skeletons(rig), "skeletons")
        self.pub_eos = self.publisher(keys.end_of_stream(rig), "end_of_stream", control=True)

    def on_calibration(self, body, key):
        sig = b"".join(np.asarray(c[k]).tobytes() for c in body["cameras"] for k in ("K", "R", "t", "dist"))
        sig += repr([(c["name"], c["width"], c["height"]) for c in body["cameras"]]).encode()
        if sig == self._calib_sig:
            return
        self.cameras = cameras_from_body(body)
        self.associator = self._associator_cls(self.cameras, config=self.assoc_config)
        self._calib_sig = sig
        self.log.info("calibration: %d cameras %s", len(self.cameras), self.cameras.names)
        early, self._early = self._early, []
        for det in early:
            self._process(det)

    def on_detections(self, body, key):
        if self.associator is None:
            if self.mode == "replay" and len(self._early) < 10000:
                self._early.append(body)  # Zenoh orders per key only; calibration comes soon
                return
            raise MessageError("body_detections", "", "no calibration received yet")
        self._process(body)

    def _process(self, body):
        names = [v["camera"] for v in body["views"]]
        if names != self.cameras.names:
            raise MessageError(
                "body_detections", "views", f"cameras {names} do not match the calibration {self.cameras.names}"
            )
        frame = detections_from_body(body)
        t0 = time.perf_counter()
        people = self.associator.step(frame)
        self.step_seconds += time.perf_counter() - t0
        assignment = getattr(self.associator, "last_assignment", None) if self.publish_assignment else None
        self.pub_skel.put(skeletons_body(body["frame"], body["timestamp_ns"], people, assignment))
        self._published += 1

    def teardown(self):
        if self._published:
            self.log.info(
                "%d frames, Associator.step %.1f ms/frame", self._published, 1000 * self.step_seconds / self._published
            )

    def on_end_of_stream(self, body):
        if body["stream"] == keys.body_detections(self.rig):
            self.pub_eos.put({"source": self.section, "stream": self.pub_skel.key, "frames": self._published})


if __name__ == "__main__":
    sys.exit(main(AssociationService))
