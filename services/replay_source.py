"""Replay source: publishes a 4D Association layout dataset frame by frame.

Reads any dataset in the 4DA layout (``calibration.json`` + ``detection/<camera>.txt``; any
number of cameras and image size) with appliance.datasets.fourda.load_dataset. A corrupt or
truncated file stops the process at start-up with a message naming the file (exit code 2).

Inputs:
    mocap/<rig>/service/*/heartbeat   only while waiting for ``wait_for`` services (replay
                                      starts once all are ready and detections have a subscriber)
Outputs:
    mocap/<rig>/calibration           calibration (published once before frame 0; also served
                                      as a queryable for services that start later)
    mocap/<rig>/detections/body       body_detections, one multi-view message per frame
    mocap/<rig>/control/eos           end_of_stream after the last frame (not when looping)
Settings ([services.replay_source]):
    dataset = ""            dataset folder (a 4D Association layout) [required]
    max_frames = 0          publish at most this many frames (0: all) [>= 0]
    fps = 30.0              live mode: frames per second (0: as fast as possible); replay mode
                            always goes as fast as downstream takes them (lossless) [0.0..10000.0]
    loop = true             live mode: start again after the last frame
    wait_for = []           service sections whose "ready" heartbeat must be seen first
    wait_timeout_s = 120.0  give up (exit code 1) if they are not all ready by then [>= 0.0]
"""

from __future__ import annotations

import sys
import time

from appliance.bus import keys
from appliance.bus.convert import body_detections_body
from appliance.datasets.fourda import load_dataset
from appliance.errors import ConfigError
from appliance.service.base import Service, main, wait_for_settings
from appliance.service.config import Setting


class ReplaySource(Service):
    """Publish a 4D Association dataset's calibration and per-frame multi-view detections."""

    SETTINGS = (
        Setting("dataset", "", "dataset folder (a 4D Association layout)", required=True),
        Setting("max_frames", 0, "publish at most this many frames (0: all)", min=0),
        Setting("fps", 30.0, "live mode: frames per second (0: as fast as possible); replay mode always goes "
                "as fast as downstream takes them (lossless)", min=0.0, max=10000.0),
        Setting("loop", True, "live mode: start again after the last frame"),
        *wait_for_settings(120.0),
    )

    idle_wait_s = 0.002

    def configure(self, s):
        self.dataset_dir = s.get("dataset", "", str)
        if not self.dataset_dir:
            raise ConfigError(f"[services.{self.section}] dataset: required (a 4D Association dataset folder)")
        max_frames = s.get("max_frames", 0, int)
        self.fps = float(s.get("fps", 30.0, float))
        self.loop = s.get("loop", True, bool) and self.mode == "live"
        self.configure_wait_for(s, 120.0)
        self.dataset = load_dataset(self.dataset_dir, max_frames=max_frames or None)
        self.camera_names = self.dataset.cameras.names
        self.log.info(
            "%s: %d frames, %d cameras", self.dataset_dir, self.dataset.num_frames, len(self.camera_names)
        )
        self._next = 0
        self._seq = 0
        self._published = 0
        self._phase = "waiting"
        self._next_t = 0.0

    def setup(self):
        rig = self.rig
        self.calib_source = self.serve_calibration(self.dataset.cameras, publish_now=False)
        self.pub_det = self.publisher(keys.body_detections(rig), "body_detections")
        self.pub_eos = self.publisher(keys.end_of_stream(rig), "end_of_stream", control=True)
        self.subscribe_wait_for()

    def tick(self) -> bool:
        if self._phase == "waiting":
            # ready heartbeats seen, and (belt and braces) the detections publisher matched
            if self.waiting_for_services(self.pub_det.matching, "(no detection subscriber)"):
                return False
            self.calib_source.put()
            self._phase = "publishing"
            self._next_t = time.monotonic()
            return True
        if self._phase != "publishing":
            return False
        if self.mode == "live" and self.fps > 0:
            now = time.monotonic()
            if now < self._next_t:
                return False
            self._next_t = max(self._next_t + 1.0 / self.fps, now - 1.0)
        k = self._next
        t0 = time.perf_counter()
        self.pub_det.put(
            body_detections_body(k, self.dataset.frames[k], self.camera_names, time.time_ns(), seq=self._seq)
        )
        self._record_latency(time.perf_counter() - t0)
        self._seq += 1
        self._published += 1
        self._next += 1
        if self._next >= self.dataset.num_frames:
            if self.loop:
                self._next = 0
            else:
                self.pub_eos.put(
                    {"source": self.section, "stream": self.pub_det.key, "frames": self._published}
                )
                self.log.info("end of stream after %d frames", self._published)
                self._phase = "done"
        return True

    def _record_latency(self, seconds: float) -> None:
        self._lat_sum += seconds
        self._lat_n += 1
        self._lat_max = max(self._lat_max, seconds)


if __name__ == "__main__":
    sys.exit(main(ReplaySource))
