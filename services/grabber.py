"""Grabber: one camera (V4L2 device or video file, through OpenCV) publishing camera frames.

One process per camera. Each frame goes out as ``camera_frame`` (rgb8) with the rig's
trigger sequence number ``seq`` and timestamps:

- live mode, a device: frames as the camera delivers them; ``t_host_ns`` on arrival, ``seq`` /
  ``t_trigger_ns`` from appliance.capture.trigger (hardware-synchronized cameras on one host
  get the same ``seq`` for the same exposure). A camera that cannot be opened or stops
  delivering is reported (error count and ``last_error`` in the heartbeat, a log line) and
  reopened every ``reopen_s``; the service keeps running;
- live mode, a file: played at ``fps`` (default: the file's own rate) on the host clock's
  trigger grid, looping at the end (``loop = true``) -- a recorded take as a live camera;
- replay mode, a file: frames 0..N-1 in order, ``seq`` = frame, ``t_trigger_ns`` = frame x
  period, lossless, then end_of_stream.

Inputs:
    mocap/<rig>/service/*/heartbeat   only while waiting for ``wait_for`` services
Outputs:
    mocap/<rig>/cam/<camera>/frame    camera_frame (encoding rgb8, image (H, W, 3) uint8)
    mocap/<rig>/control/eos           end_of_stream after the last frame (replay mode)
Settings ([services.<name>], module = "grabber"):
    camera = ""             camera name, as in the rig's calibration (required)
    source = ""             /dev/videoN or N (V4L2 device), or a video file (required)
    width = 0, height = 0   requested device capture size (0: the device's default)
    fps = 0.0               trigger rate (Hz); device: requested rate; file: playback rate
                            (0: the file's rate, else 30)
    fourcc = ""             requested device pixel format, e.g. "MJPG"
    latency_ms = 0.0        exposure-to-host delay subtracted from the arrival time
    reopen_s = 2.0          retry interval for a camera that failed
    loop = true             live mode, file: start over at its end
    wait_for = []           service sections whose "ready" heartbeat must be seen first
    wait_timeout_s = 60.0   give up (exit code 1) if they are not all ready by then
"""

from __future__ import annotations

import sys
import time

from appliance.bus import keys
from appliance.capture.opencv_source import CaptureError, OpenCVSource
from appliance.capture.trigger import TriggerClock
from appliance.errors import ConfigError
from appliance.service.base import Service, main


class Grabber(Service):
    """Publish one camera's frames (OpenCV source) with trigger sequence numbers."""

    idle_wait_s = 0.001

    def configure(self, s):
        self.camera = s.get("camera", "", str)
        uri = s.get("source", "", str)
        if not self.camera or not uri:
            raise ConfigError(f"[services.{self.section}] camera and source are required")
        keys.check_name(self.camera, "camera")
        self.source = OpenCVSource(uri, s.get("width", 0, int), s.get("height", 0, int), s.get("fps", 0.0, float),
                                   s.get("fourcc", "", str))
        self.fps = s.get("fps", 0.0, float)
        self.latency_ns = int(s.get("latency_ms", 0.0, float) * 1e6)
        self.reopen_s = s.get("reopen_s", 2.0, float)
        self.loop = s.get("loop", True, bool)
        self.configure_wait_for(s, 60.0)
        if self.mode == "replay" and self.source.is_device:
            raise ConfigError(f"[services.{self.section}] replay mode needs a video file, not device {uri}")
        self._phase = "waiting"
        self._published = 0
        self._next_open = 0.0
        self._clock = None
        self._period_ns = None
        self._last_tick = None

    def setup(self):
        self.pub = self.publisher(keys.camera_frame(self.rig, self.camera), "camera_frame", use_shm=True)
        self.pub_eos = self.publisher(keys.end_of_stream(self.rig), "end_of_stream", control=True)
        self.subscribe_wait_for()

    def _ensure_open(self) -> bool:
        if self.source.is_open:
            return True
        if time.monotonic() < self._next_open:
            return False
        self._next_open = time.monotonic() + self.reopen_s
        try:
            self.source.open()
        except CaptureError as exc:
            self.record_error(f"camera {self.camera}", exc)
            if self.mode == "replay":
                self.stop(1)       # a replay cannot go on without its file
            return False
        fps = self.fps or self.source.file_fps() or 30.0
        self._period_ns = int(round(1e9 / fps))
        self._clock = TriggerClock(fps, self.latency_ns)
        self.log.info("camera %s: %s open (%.1f fps)", self.camera, self.source.uri, fps)
        return True

    def _put(self, image, seq: int, t_trigger_ns: int, t_host_ns: int) -> None:
        self.pub.put({"camera": self.camera, "seq": int(seq), "t_trigger_ns": int(t_trigger_ns),
                      "t_host_ns": int(t_host_ns), "encoding": "rgb8", "image": image})
        self._published += 1

    def _read(self):
        try:
            return self.source.read()
        except CaptureError as exc:
            self.record_error(f"camera {self.camera}", exc)
            self.source.close()
            return None

    def tick(self) -> bool:
        if self._phase == "waiting":
            if self.waiting_for_services():
                return False
            self._phase = "publishing"
        if self._phase != "publishing" or not self._ensure_open():
            return False
        if self.mode == "replay":
            image = self._read()
            if image is None:
                self.pub_eos.put({"source": self.section, "stream": self.pub.key, "frames": self._published})
                self.log.info("end of stream after %d frames", self._published)
                self._phase = "done"
                return False
            k = self._published
            self._put(image, k, k * self._period_ns, time.time_ns())
            return True
        if self.source.is_device:
            image = self._read()
            if image is None:
                return False
            t_host = time.time_ns()
            seq, t_trigger = self._clock.stamp(t_host)
            self._put(image, seq, t_trigger, t_host)
            return True
        # a file as a live camera: one frame per trigger of the host clock's grid
        now = time.time_ns()
        tick = now // self._period_ns
        if self._last_tick is not None and tick <= self._last_tick:
            time.sleep(min(((self._last_tick + 1) * self._period_ns - now) / 1e9, 0.05))
            return True
        if self._last_tick is not None and tick > self._last_tick + 1:
            self.dropped += int(tick - self._last_tick - 1)
        self._last_tick = tick
        image = self._read()
        if image is None:
            if not self.loop:
                self._phase = "done"
                return False
            self.source.close()
            self._next_open = 0.0
            return True
        self._put(image, tick, tick * self._period_ns, time.time_ns())
        return True

    def teardown(self):
        self.source.close()


if __name__ == "__main__":
    sys.exit(main(Grabber))
