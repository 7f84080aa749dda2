"""Grabber: one camera (V4L2, GigE / USB3 Vision through Aravis, a video file or a synthetic
camera) publishing camera frames with the rig's trigger sequence number.

One process per camera (a rig's ``[[rig.cameras]]`` table expands into one grabber section per
camera, appliance.capture.rig). Each frame goes out as ``camera_frame`` with its trigger ``seq``,
``t_trigger_ns`` / ``t_host_ns`` (host clock, ns), the camera's own ``t_device_ns`` and
``frame_id`` where it has them, in the camera's encoding (``mono8``, ``rgb8``, Bayer) or as JPEG
(``transport = "jpeg"``, for a consumer on another host; raw frames of >= 256 KiB go through
shared memory to consumers on this host when ``[bus] shm = true``: live, a frame ring,
appliance.bus.frame_ring; replay, Zenoh SHM).

Trigger ``seq`` (all grabbers of a rig give one exposure the same ``seq``):

- ``trigger_box = true``: the trigger box's pulse number (services/trigger_box.py publishes the
  box's last pulse and its host time; a frame gets the pulse nearest its arrival minus
  ``latency_ms``), also sent as ``trigger_count``; frames before the box is heard are dropped
  (counted);
- ``source = "aravis"`` with ``trigger = "software"``: the grabber fires the camera on the host
  clock's trigger grid of period ``1/fps`` (trigger k at ``k * period`` ns): ``seq = k``;
- ``source = "fake"``: the synthetic camera's trigger count (it runs on that same grid);
- any other live camera (free-running, or hardware-triggered on ``trigger_line``): the host
  arrival time mapped to the trigger grid (appliance.capture.trigger.TriggerClock);
- a video file: live, played on the grid (``seq`` = trigger k, looping at its end with
  ``loop = true``); replay, frames 0..N-1 with ``seq`` = frame, lossless, then end_of_stream.

Faults: a camera that cannot be opened, stops delivering, or disappears is reported (``errors``
and ``last_error`` in the heartbeat, a log line), closed, and reopened after ``reopen_s``,
doubling up to ``reopen_max_s`` until it delivers again; the service keeps running (downstream,
the frame-set synchronizer gives its sets up as partial meanwhile). Skipped triggers count as
``dropped``. The heartbeat also carries ``capture``: {camera, source, open, frames, reconnects,
skipped, incomplete, untagged, shm_puts, tcp_puts} (incomplete: frames the camera delivered
broken, lost packets; untagged: frames dropped before the trigger box was heard; shm/tcp_puts:
frames sent through shared memory / as bytes).

Inputs:
    mocap/<rig>/service/*/heartbeat   only while waiting for ``wait_for`` services
    mocap/<rig>/trigger               trigger (with ``trigger_box = true``)
Outputs:
    mocap/<rig>/cam/<camera>/frame    camera_frame
    mocap/<rig>/control/eos           end_of_stream after the last frame (replay mode)
Settings ([services.<name>], module = "grabber"):
    camera = ""             camera name, as in the rig's calibration (required)
    source = ""             "v4l2", "aravis", "video", "fake"; or (older configs) a /dev/videoN, N
                            or video file path, meaning v4l2 or video (required)
    address = ""            v4l2: /dev/videoN or N; video: file path; aravis: camera IP (GigE)
    serial = ""             aravis: USB3 Vision camera serial (no address), or the serial the GigE
                            camera at ``address`` must have
    usb_vendor = ""         aravis, USB3 Vision: the camera's USB manufacturer string (with
                            usb_model: opened by vendor, model and serial; else by serial / device
                            id)
    usb_model = ""          aravis, USB3 Vision: the camera's USB product string
    interface_address = ""  aravis: this host's address on the camera network ("": 127.0.0.1 for a
                            loopback camera, else any)
    pixel_format = ""       aravis: Mono8 / RGB8 / BayerRG8 / BayerBG8 / BayerGB8 / BayerGR8 ("":
                            Mono8); fake: mono8 / rgb8 / bayer_rggb8 ("": mono8); v4l2: a fourcc,
                            e.g. "MJPG" ("": the device's default)
    fourcc = ""             v4l2: same as pixel_format (older configs)
    width = 0               capture / ROI width (0: the device's default / full sensor; fake: 640)
                            [0..65536]
    height = 0              capture / ROI height (0: the device's default / full sensor; fake: 480)
                            [0..65536]
    offset_x = 0            aravis: ROI offset (sensor pixels) [>= 0]
    offset_y = 0            aravis: ROI offset (sensor pixels) [>= 0]
    exposure_us = 0.0       aravis: exposure time, microseconds (0: leave as is) [>= 0.0]
    gain_db = -1.0          aravis: gain, dB (< 0: leave as is)
    fps = 0.0               trigger rate (Hz); camera: requested frame rate; file: playback rate (0:
                            the file's rate, else 30) [0.0..10000.0]
    trigger = "free_run"    aravis: "free_run", "line" (hardware trigger on trigger_line) or
                            "software" (fired by this grabber on the host clock grid)
    trigger_line = "Line0"  aravis: trigger input line
    trigger_box = false     tag frames with the trigger box's pulse count (see above)
    buffers = 8             aravis: stream buffers queued [>= 1]
    packet_size = 0         aravis, GigE: stream packet size in bytes (0: the camera's) [>= 0]
    lost_after_s = 2.0      aravis: no frame for this long = the camera is gone (reopen) [>= 0.0]
    latency_ms = 0.0        exposure-to-host delay subtracted from the arrival time [>= 0.0]
    reopen_s = 0.5          first retry delay for a camera that failed (doubles per failure) [>=
                            0.0]
    reopen_max_s = 10.0     longest retry delay [>= 0.0]
    loop = true             live mode, file: start over at its end
    transport = "raw"       "raw": frames as captured; "jpeg": JPEG-compressed (remote hosts)
    jpeg_quality = 90       JPEG quality 1-100 [1..100]
    wait_for = []           service sections whose "ready" heartbeat must be seen first
    wait_timeout_s = 60.0   give up (exit code 1) if they are not all ready by then [>= 0.0]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from appliance.bus import keys
from appliance.capture.frame import Frame
from appliance.capture.opencv_source import CaptureError
from appliance.capture.sources import make_source
from appliance.capture.transport import jpeg_encode, publish_frame
from appliance.capture.trigger import TriggerClock
from appliance.capture.trigger_box import seq_from_box
from appliance.errors import ConfigError
from appliance.service.base import Service, main, wait_for_settings
from appliance.service.config import Setting


class Grabber(Service):
    """Publish one camera's frames with trigger sequence numbers."""

    SETTINGS = (
        Setting("camera", "", "camera name, as in the rig's calibration (required)"),
        Setting("source", "", '"v4l2", "aravis", "video", "fake"; or (older configs) a /dev/videoN, N or video '
                "file path, meaning v4l2 or video (required)"),
        Setting("address", "", "v4l2: /dev/videoN or N; video: file path; aravis: camera IP (GigE)"),
        Setting("serial", "", "aravis: USB3 Vision camera serial (no address), or the serial the GigE camera at "
                "``address`` must have"),
        Setting("usb_vendor", "", "aravis, USB3 Vision: the camera's USB manufacturer string (with usb_model: "
                "opened by vendor, model and serial; else by serial / device id)"),
        Setting("usb_model", "", "aravis, USB3 Vision: the camera's USB product string"),
        Setting("interface_address", "", 'aravis: this host\'s address on the camera network ("": 127.0.0.1 '
                "for a loopback camera, else any)"),
        Setting("pixel_format", "", 'aravis: Mono8 / RGB8 / BayerRG8 / BayerBG8 / BayerGB8 / BayerGR8 ("": '
                'Mono8); fake: mono8 / rgb8 / bayer_rggb8 ("": mono8); v4l2: a fourcc, e.g. "MJPG" ("": the '
                "device's default)"),
        Setting("fourcc", "", "v4l2: same as pixel_format (older configs)"),
        Setting("width", 0, "capture / ROI width (0: the device's default / full sensor; fake: 640)",
                min=0, max=65536),
        Setting("height", 0, "capture / ROI height (0: the device's default / full sensor; fake: 480)",
                min=0, max=65536),
        Setting("offset_x", 0, "aravis: ROI offset (sensor pixels)", min=0),
        Setting("offset_y", 0, "aravis: ROI offset (sensor pixels)", min=0),
        Setting("exposure_us", 0.0, "aravis: exposure time, microseconds (0: leave as is)", min=0.0),
        Setting("gain_db", -1.0, "aravis: gain, dB (< 0: leave as is)"),
        Setting("fps", 0.0, "trigger rate (Hz); camera: requested frame rate; file: playback rate (0: the "
                "file's rate, else 30)", min=0.0, max=10000.0),
        Setting("trigger", "free_run", 'aravis: "free_run", "line" (hardware trigger on trigger_line) or '
                '"software" (fired by this grabber on the host clock grid)'),
        Setting("trigger_line", "Line0", "aravis: trigger input line"),
        Setting("trigger_box", False, "tag frames with the trigger box's pulse count (see above)"),
        Setting("buffers", 8, "aravis: stream buffers queued", min=1),
        Setting("packet_size", 0, "aravis, GigE: stream packet size in bytes (0: the camera's)", min=0),
        Setting("lost_after_s", 2.0, "aravis: no frame for this long = the camera is gone (reopen)", min=0.0),
        Setting("latency_ms", 0.0, "exposure-to-host delay subtracted from the arrival time", min=0.0),
        Setting("reopen_s", 0.5, "first retry delay for a camera that failed (doubles per failure)", min=0.0),
        Setting("reopen_max_s", 10.0, "longest retry delay", min=0.0),
        Setting("loop", True, "live mode, file: start over at its end"),
        Setting("transport", "raw", '"raw": frames as captured; "jpeg": JPEG-compressed (remote hosts)'),
        Setting("jpeg_quality", 90, "JPEG quality 1-100", min=1, max=100),
        *wait_for_settings(60.0),
    )

    @classmethod
    def check_settings(cls, table, where):
        if not table["camera"] or not table["source"]:
            raise ConfigError(f"[{where}] camera and source are required")

    idle_wait_s = 0.001

    def configure(self, s):
        self.camera = s.get("camera", "", str)
        if not self.camera:
            raise ConfigError(f"[services.{self.section}] camera and source are required")
        keys.check_name(self.camera, "camera")
        self.kind, self.source = make_source(s, f"services.{self.section}")
        self.fps = s.get("fps", 0.0, float)
        self.trigger = s.get("trigger", "free_run", str)
        self.latency_ns = int(s.get("latency_ms", 0.0, float) * 1e6)
        self.use_box = s.get("trigger_box", False, bool)
        if self.use_box and (self.kind == "video" or self.trigger == "software"):
            raise ConfigError(f"[services.{self.section}] trigger_box = true needs a camera on the box's "
                              f"trigger line (not a {'video file' if self.kind == 'video' else 'software trigger'})")
        self._box = None
        self.untagged = 0
        self.reopen_s = s.get("reopen_s", 0.5, float)
        self.reopen_max_s = max(self.reopen_s, s.get("reopen_max_s", 10.0, float))
        self.loop = s.get("loop", True, bool)
        self.transport = s.get("transport", "raw", str)
        if self.transport not in ("raw", "jpeg"):
            raise ConfigError(f"[services.{self.section}] transport = {self.transport!r}: expected raw or jpeg")
        self.jpeg_quality = s.get("jpeg_quality", 90, int)
        self.configure_wait_for(s, 60.0)
        if self.mode == "replay" and self.kind != "video":
            raise ConfigError(f"[services.{self.section}] replay mode needs a video file, not {self.kind} "
                              f"{self.source.uri}")
        self._phase = "waiting"
        self._published = 0
        self._next_open = 0.0
        self._delay = self.reopen_s
        self._clock = None
        self._period_ns = None
        self._last_tick = None
        self._last_seq = None
        self.reconnects = 0
        self._opened_once = False
        self.skipped = 0

    def setup(self):
        # JPEG frames are for another host: never through this host's shared memory
        self.pub = self.publisher(keys.camera_frame(self.rig, self.camera), "camera_frame",
                                  use_shm=self.transport == "raw")
        self.pub_eos = self.publisher(keys.end_of_stream(self.rig), "end_of_stream", control=True)
        self.subscribe_wait_for()
        if self.use_box:
            self.subscribe(keys.trigger(self.rig), "trigger", self._on_trigger, counted=False)

    def _on_trigger(self, body, key):
        self._box = body

    # -- camera life cycle ---------------------------------------------------------------
    def _fail(self, exc: Exception) -> None:
        self.record_error(f"camera {self.camera}", exc)
        self.source.close()
        self._next_open = time.monotonic() + self._delay
        self._delay = min(self._delay * 2, self.reopen_max_s)

    def _ensure_open(self) -> bool:
        if self.source.is_open:
            return True
        if time.monotonic() < self._next_open:
            return False
        try:
            self.source.open()
        except CaptureError as exc:
            self._fail(exc)
            if self.mode == "replay":
                self.stop(1)       # a replay cannot go on without its file
            return False
        if self._opened_once:
            self.reconnects += 1
        self._opened_once = True
        fps = self.fps or (self.source.file_fps() if self.kind == "video" else 0.0) or 30.0
        self._period_ns = int(round(1e9 / fps))
        self._clock = TriggerClock(fps, self.latency_ns)
        self._last_tick = None
        self.log.info("camera %s: %s open (%.1f fps)", self.camera, self.source.uri, fps)
        return True

    def _read(self) -> Frame | None:
        try:
            out = self.source.read()
        except CaptureError as exc:
            self._fail(exc)
            return None
        if out is None or isinstance(out, Frame):
            return out
        return Frame(out, "rgb8")          # OpenCV sources give RGB arrays

    # -- publishing ----------------------------------------------------------------------
    def _put(self, frame: Frame, seq: int, t_trigger_ns: int, t_host_ns: int, trigger_count: int | None = None) -> None:
        if self._last_seq is not None and seq > self._last_seq + 1 and self.mode == "live":
            self.skipped += seq - self._last_seq - 1
            self.dropped += seq - self._last_seq - 1
        self._last_seq = seq
        image, encoding = frame.image, frame.encoding
        if self.transport == "jpeg":
            image, encoding = jpeg_encode(image, encoding, self.jpeg_quality), "jpeg"
        body = {"camera": self.camera, "seq": int(seq), "t_trigger_ns": int(t_trigger_ns),
                "t_host_ns": int(t_host_ns), "encoding": encoding}
        if frame.t_device_ns:
            body["t_device_ns"] = int(frame.t_device_ns)
        if frame.frame_id >= 0:
            body["frame_id"] = int(frame.frame_id)
        if trigger_count is not None:
            body["trigger_count"] = int(trigger_count)
        body["image"] = image
        publish_frame(self.pub, body)          # a big image is copied once, into shared memory
        self._published += 1
        self._delay = self.reopen_s      # delivering again: the next failure retries quickly

    def tick(self) -> bool:
        if self._phase == "waiting":
            if self.waiting_for_services():
                return False
            self._phase = "publishing"
        if self._phase != "publishing" or not self._ensure_open():
            return False
        if self.mode == "replay":
            return self._tick_replay()
        if self.kind == "video":
            return self._tick_file_live()
        if self.kind == "aravis" and self.trigger == "software":
            return self._tick_software_trigger()
        frame = self._read()
        if frame is None:
            return False
        t_host = time.time_ns()
        count = None
        if self.use_box:
            if self._box is None:
                self.untagged += 1
                self.dropped += 1
                return True
            b = self._box
            count = seq_from_box(b["count"], b["t_pulse_ns"], b["period_ns"], t_host, self.latency_ns)
            seq, t_trigger = count, b["t_pulse_ns"] + (count - b["count"]) * b["period_ns"]
        elif self.kind == "fake":
            seq, t_trigger = frame.frame_id, frame.t_device_ns
        else:
            seq, t_trigger = self._clock.stamp(t_host)
        self._put(frame, seq, t_trigger, t_host, count)
        return True

    def _tick_replay(self) -> bool:
        frame = self._read()
        if frame is None:
            self.pub_eos.put({"source": self.section, "stream": self.pub.key, "frames": self._published})
            self.log.info("end of stream after %d frames", self._published)
            self._phase = "done"
            return False
        k = self._published
        self._put(frame, k, k * self._period_ns, time.time_ns())
        return True

    def _next_grid_tick(self) -> int | None:
        """The host grid's trigger to serve now, or None after a short sleep towards it."""
        now = time.time_ns()
        tick = now // self._period_ns
        if self._last_tick is not None and tick <= self._last_tick:
            time.sleep(min(((self._last_tick + 1) * self._period_ns - now) / 1e9, 0.05))
            return None
        self._last_tick = tick
        return tick

    def _tick_software_trigger(self) -> bool:
        tick = self._next_grid_tick()
        if tick is None:
            return True
        try:
            self.source.software_trigger()
        except Exception as exc:  # noqa: BLE001 - GLib.Error: the camera is gone
            self._fail(CaptureError(f"{self.source.uri}: software trigger failed ({exc})"))
            return False
        frame = self._read()
        if frame is not None:
            self._put(frame, tick, tick * self._period_ns, time.time_ns())
        return True

    def _tick_file_live(self) -> bool:
        tick = self._next_grid_tick()
        if tick is None:
            return True
        frame = self._read()
        if frame is None:
            if not self.loop:
                self._phase = "done"
                return False
            self.source.close()
            self._next_open = 0.0
            self._opened_once = False          # a loop is not a reconnect
            return True
        self._put(frame, tick, tick * self._period_ns, time.time_ns())
        return True

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        body["capture"] = {"camera": self.camera, "source": self.source.uri, "open": bool(self.source.is_open),
                           "frames": self._published, "reconnects": self.reconnects, "skipped": self.skipped,
                           "incomplete": int(getattr(self.source, "incomplete", 0)),
                           "untagged": self.untagged, "shm_puts": getattr(self.pub, "shm_puts", 0),
                           "tcp_puts": getattr(self.pub, "tcp_puts", 0)}
        return body

    def teardown(self):
        self.source.close()


if __name__ == "__main__":
    sys.exit(main(Grabber))
