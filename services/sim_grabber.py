"""Sim grabber: one camera of a simulated rig, publishing frames as a real grabber does.

Plays the rendered frames of one camera of a dataset written by ``appliance sim --images``
(``images/<camera>/<frame>.jpg``) as ``camera_frame`` messages with a trigger sequence
number and timestamps, exactly like a hardware-triggered grabber:

- live mode: the trigger runs on the host clock's grid of period ``1/fps`` -- trigger k
  fires at ``t_trigger_ns = k * period_ns``, its ``seq`` is k, so every camera process on
  the host gives the same exposure the same ``seq`` without talking to the others; the scene
  frame of ``seq`` (``loop``: ``seq mod frames``, or forwards and backwards, see
  appliance.sim.playback) is published, its index in ``frame_id``; ``t_host_ns`` is the host time once the image is
  "received" (read). A grabber slower than the trigger keeps every stride-th trigger only
  (stride: the power of two that its publish time needs; the others are counted as
  dropped), so slow grabbers on one host still deliver the same ``seq`` values;
- replay mode: frames 0..N-1 in order with ``seq`` = frame and ``t_trigger_ns`` = frame x
  period (deterministic), as fast as the bus takes them (lossless), then end_of_stream.

Inputs:
    mocap/<rig>/service/*/heartbeat   only while waiting for ``wait_for`` services
Outputs:
    mocap/<rig>/cam/<camera>/frame    camera_frame (encoding rgb8, image (H, W, 3) uint8)
    mocap/<rig>/control/eos           end_of_stream after the last frame (replay mode)
Settings ([services.<name>], module = "sim_grabber"):
    dataset = ""           simulated dataset folder [required]
    camera = ""            camera name in its calibration [required]
    fps = 30.0             trigger rate, frames per second [0.01..1000.0]
    loop = "wrap"          live: after the last frame "wrap" to the first (people jump) or "bounce"
                           (play backwards, then forwards again: people move on and keep their
                           tracks) [one of "wrap", "bounce"]
    max_frames = 0         replay: publish at most this many frames (0: all) [>= 0]
    blank_images = false   publish mid-grey frames when the dataset has no images (for runs that
                           only need the timing, e.g. with the sim detector)
    cache_mb = 0.0         keep decoded frames up to this many MiB (the first ones read; a camera
                           delivers pixels without a JPEG decode, so a looping live run should not
                           pay one per frame) [>= 0.0]
    wait_for = []          service sections whose "ready" heartbeat must be seen first
    wait_timeout_s = 60.0  give up (exit code 1) if they are not all ready by then [>= 0.0]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from appliance.bus import keys
from appliance.capture.transport import publish_frame
from appliance.errors import ConfigError, DataFormatError
from appliance.geometry import CameraGroup
from appliance.service.base import Service, main, wait_for_settings
from appliance.service.config import Setting
from appliance.sim.playback import IMAGE_EXT, rendered_images, scene_frame


class SimGrabber(Service):
    """Publish one simulated camera's frames with trigger sequence numbers and timestamps."""

    SETTINGS = (
        Setting("dataset", "", "simulated dataset folder", required=True),
        Setting("camera", "", "camera name in its calibration", required=True),
        Setting("fps", 30.0, "trigger rate, frames per second", min=0.01, max=1000.0),
        Setting("loop", "wrap", 'live: after the last frame "wrap" to the first (people jump) or "bounce" '
                "(play backwards, then forwards again: people move on and keep their tracks)",
                choices=("wrap", "bounce")),
        Setting("max_frames", 0, "replay: publish at most this many frames (0: all)", min=0),
        Setting("blank_images", False, "publish mid-grey frames when the dataset has no images (for runs that "
                "only need the timing, e.g. with the sim detector)"),
        Setting("cache_mb", 0.0, "keep decoded frames up to this many MiB (the first ones read; a camera "
                "delivers pixels without a JPEG decode, so a looping live run should not pay one per frame)",
                min=0.0),
        *wait_for_settings(60.0),
    )

    idle_wait_s = 0.001

    def configure(self, s):
        self.dataset_dir = Path(s.get("dataset", "", str))
        self.camera = s.get("camera", "", str)
        if not str(self.dataset_dir) or not self.camera:
            raise ConfigError(f"[services.{self.section}] dataset and camera are required")
        keys.check_name(self.camera, "camera")
        self.fps = float(s.get("fps", 30.0, float))
        if self.fps <= 0:
            raise ConfigError(f"[services.{self.section}] fps = {self.fps}: must be > 0")
        self.period_ns = int(round(1e9 / self.fps))
        max_frames = s.get("max_frames", 0, int)
        self.blank = s.get("blank_images", False, bool)
        self.loop = s.get("loop")
        self.cache_bytes = int(s.get("cache_mb", 0.0, float) * (1 << 20))
        self._cache: dict[int, np.ndarray] = {}        # scene frame -> decoded image (read-only)
        self._blank_image: np.ndarray | None = None     # the one grey frame, made on first use
        self.configure_wait_for(s, 60.0)
        cams = CameraGroup.load(self.dataset_dir / "calibration.json")
        if self.camera not in cams.names:
            raise ConfigError(f"[services.{self.section}] camera {self.camera!r} is not in "
                              f"{self.dataset_dir / 'calibration.json'} (has {cams.names})")
        cam = cams[cams.names.index(self.camera)]
        self.size = (cam.height, cam.width)
        info_path = self.dataset_dir / "scene.json"
        try:
            self.num_frames = int(json.loads(info_path.read_text())["frames"])
        except (OSError, ValueError, KeyError) as exc:
            raise DataFormatError(f"{info_path}: cannot read the frame count ({exc})") from exc
        if max_frames:
            self.num_frames = min(self.num_frames, max_frames)
        images = rendered_images(self.dataset_dir)      # this dataset's own frames (scene.json)
        self.image_dir = None if images is None else images / self.camera
        if (self.image_dir is None or not self.image_dir.is_dir()) and not self.blank:
            raise ConfigError(f"{self.dataset_dir / 'images' / self.camera}: no images of this dataset (write "
                              "them with `appliance sim --images`, or set blank_images = true)")
        self._phase = "waiting"
        self._published = 0
        self._next_seq = 0
        self._last_tick = None
        self._ema_publish_s = 0.0

    def setup(self):
        self.pub = self.publisher(keys.camera_frame(self.rig, self.camera), "camera_frame", use_shm=True)
        self.pub_eos = self.publisher(keys.end_of_stream(self.rig), "end_of_stream", control=True)
        self.subscribe_wait_for()

    def load_image(self, frame: int) -> np.ndarray:
        """RGB (H, W, 3) uint8 of scene frame ``frame`` (read-only when it comes from the cache)."""
        hit = self._cache.get(frame)
        if hit is not None:
            return hit
        img = self._read_image(frame)
        if img is not self._blank_image and \
                sum(a.nbytes for a in self._cache.values()) + img.nbytes <= self.cache_bytes:
            img.flags.writeable = False
            self._cache[frame] = img
        return img

    def _read_image(self, frame: int) -> np.ndarray:
        path = None if self.image_dir is None else self.image_dir / f"{frame:06d}.{IMAGE_EXT}"
        if path is None or not path.exists():
            if self.blank:  # one grey image, made once (read-only: it is only published)
                if self._blank_image is None:
                    self._blank_image = np.full(self.size + (3,), 128, np.uint8)
                    self._blank_image.flags.writeable = False
                return self._blank_image
            raise DataFormatError(f"{path}: frame image missing")
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None or img.shape[:2] != self.size:
            raise DataFormatError(f"{path}: unreadable or not {self.size[1]}x{self.size[0]}")
        return np.ascontiguousarray(img[..., ::-1])

    def _publish(self, seq: int, frame: int, t_trigger_ns: int) -> None:
        t0 = time.perf_counter()
        image = self.load_image(frame)
        publish_frame(self.pub, {"camera": self.camera, "seq": int(seq), "t_trigger_ns": int(t_trigger_ns),
                                 "t_host_ns": time.time_ns(), "encoding": "rgb8", "frame_id": int(frame),
                                 "image": image})
        self._published += 1
        lat = time.perf_counter() - t0
        self._lat_sum += lat
        self._lat_n += 1
        self._lat_max = max(self._lat_max, lat)

    def tick(self) -> bool:
        if self._phase == "waiting":
            if self.waiting_for_services():
                return False
            self._phase = "publishing"
            return True
        if self._phase != "publishing":
            return False
        if self.mode == "replay":
            k = self._next_seq
            self._publish(k, k, k * self.period_ns)
            self._next_seq += 1
            if self._next_seq >= self.num_frames:
                self.pub_eos.put({"source": self.section, "stream": self.pub.key, "frames": self._published})
                self.log.info("end of stream after %d frames", self._published)
                self._phase = "done"
            return True
        now = time.time_ns()
        tick = now // self.period_ns
        if self._last_tick is not None and tick <= self._last_tick:
            wait_s = ((self._last_tick + 1) * self.period_ns - now) / 1e9
            if wait_s > 0:
                time.sleep(min(wait_s, 0.05))
            return True
        # a grabber slower than the trigger keeps only every stride-th trigger, with the stride a
        # power of two from its own publish time: grabbers of similar speed keep the same
        # triggers, and any two keep all multiples of the larger stride, so frame sets complete
        stride = 1
        while stride < 64 and self._ema_publish_s > 0.9 * stride * self.period_ns / 1e9:
            stride *= 2
        target = -(-tick // stride) * stride
        if target > tick:
            time.sleep(min((target * self.period_ns - now) / 1e9, 0.05))
            return True
        if self._last_tick is not None and tick > self._last_tick + 1:
            self.dropped += int(tick - self._last_tick - 1)
        self._last_tick = tick
        t0 = time.perf_counter()
        self._publish(tick, scene_frame(tick, self.num_frames, self.loop), tick * self.period_ns)
        dt = time.perf_counter() - t0
        self._ema_publish_s = dt if self._ema_publish_s == 0 else 0.8 * self._ema_publish_s + 0.2 * dt
        return True

if __name__ == "__main__":
    sys.exit(main(SimGrabber))
