"""GigE Vision and USB3 Vision industrial cameras through Aravis 0.8 (``gi.repository.Aravis``).

Opened without discovery broadcasts: a GigE camera by its IP ``address`` (a unicast control
connection from ``interface_address``, the host's address on the camera network; 127.0.0.1 for
the loopback fake camera), a USB3 Vision camera by its ``serial`` (USB enumeration only, the
GigE interface disabled first: no network; with ``usb_vendor`` and ``usb_model``, the USB
manufacturer and product strings, it is opened by those three directly). With an address and
a serial, the GigE camera's serial number is checked against ``serial``. (The USB3 Vision path
has no camera to be tested against here.)

Settings applied on open and read back (:meth:`AravisSource.readback`): ``pixel_format``
(``Mono8``, ``RGB8``, ``BayerRG8``/``BayerBG8``/``BayerGB8``/``BayerGR8``), ``width`` / ``height``
/ ``offset_x`` / ``offset_y`` (ROI in sensor pixels; 0 size: the full sensor), ``exposure_us``
(microseconds), ``gain_db`` (dB), ``fps`` (free-run frame rate, Hz), ``trigger``:

- ``"free_run"``: the camera runs at ``fps`` on its own clock;
- ``"line"``: one frame per rising edge on ``trigger_line`` (e.g. ``"Line0"``, wired to the
  trigger box, deploy/trigger_box), ``FrameStart`` trigger;
- ``"software"``: one frame per :meth:`AravisSource.software_trigger` call.

``buffers`` stream buffers are queued (default 8); :meth:`read` waits up to ``timeout_s`` for
one and returns a :class:`~appliance.capture.frame.Frame` with the camera's timestamp
(``t_device_ns``) and frame counter (``frame_id``), or None on a timeout (no trigger yet);
``lost_after_s`` without any frame (or the control connection lost) raises
:class:`CaptureError` so that the grabber reopens the camera. Incomplete buffers (lost packets)
are counted in ``incomplete`` and skipped.

Needs the Debian packages ``libaravis-0.8-0 gir1.2-aravis-0.8`` and PyGObject (<3.51,
``pip install 'mocap-appliance[aravis]'``); ``make install`` installs them where it can.
:func:`aravis_missing` says what is missing ("" when everything is there).
"""

from __future__ import annotations

import ipaddress
import time

import numpy as np

from appliance.capture.frame import Frame
from appliance.capture.opencv_source import CaptureError

INSTALL_HINT = ("apt-get install -y libaravis-0.8-0 gir1.2-aravis-0.8 aravis-tools libcairo2-dev "
                "libgirepository1.0-dev && .venv/bin/pip install 'PyGObject<3.51'")

#: GenICam PixelFormat -> (camera_frame encoding, channels)
PIXEL_FORMATS = {
    "Mono8": ("mono8", 1),
    "RGB8": ("rgb8", 3),
    "RGB8Packed": ("rgb8", 3),
    "BayerRG8": ("bayer_rggb8", 1),
    "BayerBG8": ("bayer_bggr8", 1),
    "BayerGB8": ("bayer_gbrg8", 1),
    "BayerGR8": ("bayer_grbg8", 1),
}
TRIGGERS = ("free_run", "line", "software")


def load_aravis():
    """The ``Aravis`` 0.8 module (and Gio), or raise CaptureError with the install command."""
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis, Gio
    except (ImportError, ValueError) as exc:
        raise CaptureError(f"Aravis 0.8 is not available ({exc}); install it with: {INSTALL_HINT}") from None
    return Aravis, Gio


def aravis_missing() -> str:
    """"" when Aravis can be used, else why not (with the install command)."""
    try:
        load_aravis()
    except CaptureError as exc:
        return str(exc)
    return ""


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


class AravisSource:
    """One GigE Vision / USB3 Vision camera (see module docstring for the settings)."""

    def __init__(self, address: str = "", serial: str = "", interface_address: str = "",
                 pixel_format: str = "Mono8", width: int = 0, height: int = 0, offset_x: int = 0, offset_y: int = 0,
                 exposure_us: float = 0.0, gain_db: float | None = None, fps: float = 0.0,
                 trigger: str = "free_run", trigger_line: str = "Line0", buffers: int = 8,
                 timeout_s: float = 0.2, lost_after_s: float = 2.0, packet_size: int = 0,
                 usb_vendor: str = "", usb_model: str = ""):
        if not address and not serial:
            raise CaptureError("aravis camera: set address (GigE IP) or serial (USB3 Vision)")
        if address and not _is_ip(address):
            raise CaptureError(f"aravis camera address {address!r}: expected an IP address (no discovery here)")
        if pixel_format not in PIXEL_FORMATS:
            raise CaptureError(f"aravis camera {address or serial}: pixel_format {pixel_format!r} not supported "
                               f"(use one of {sorted(PIXEL_FORMATS)})")
        if trigger not in TRIGGERS:
            raise CaptureError(f"aravis camera {address or serial}: trigger {trigger!r}: expected one of {TRIGGERS}")
        self.address, self.serial = str(address), str(serial)
        self.usb_vendor, self.usb_model = str(usb_vendor), str(usb_model)
        self.interface_address = interface_address or ("127.0.0.1" if address and ipaddress.ip_address(address).is_loopback
                                                        else "0.0.0.0")
        self.pixel_format = pixel_format
        self.width, self.height, self.offset_x, self.offset_y = int(width), int(height), int(offset_x), int(offset_y)
        self.exposure_us, self.gain_db, self.fps = float(exposure_us), gain_db, float(fps)
        self.trigger, self.trigger_line = trigger, trigger_line
        self.buffers = max(2, int(buffers))
        self.timeout_s, self.lost_after_s, self.packet_size = float(timeout_s), float(lost_after_s), int(packet_size)
        self.uri = f"aravis://{self.address or 'usb'}" + (f"#{self.serial}" if self.serial else "")
        self.frames_read = 0
        self.incomplete = 0
        self._cam = self._stream = self._device_obj = None
        self._last_frame_t = 0.0
        self._lost = False

    # -- open / close ----------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._cam is not None

    @property
    def is_device(self) -> bool:
        return True

    def _device(self, Aravis, Gio):
        if self.address:
            return Aravis.GvDevice.new(Gio.InetAddress.new_from_string(self.interface_address),
                                       Gio.InetAddress.new_from_string(self.address))
        if self.usb_vendor and self.usb_model:
            return Aravis.UvDevice.new(self.usb_vendor, self.usb_model, self.serial)
        # by device id / serial over USB only: the GigE interface off, so nothing is broadcast
        Aravis.disable_interface("GigEVision")
        return Aravis.open_device(self.serial)

    def open(self) -> None:
        Aravis, Gio = load_aravis()
        self.close()
        try:
            device = self._device(Aravis, Gio)
            cam = Aravis.Camera.new_with_device(device)
        except Exception as exc:  # noqa: BLE001 - GLib.Error: the message names the device
            raise CaptureError(f"{self.uri}: cannot open the camera ({exc})") from None
        err = None
        try:
            if self.serial and self.address and cam.get_device_serial_number() != self.serial:
                raise CaptureError(f"{self.uri}: the camera at {self.address} has serial "
                                   f"{cam.get_device_serial_number()!r}, the config says {self.serial!r}")
            self._configure(Aravis, cam)
            stream = cam.create_stream(None, None)
            if stream is None:
                raise CaptureError(f"{self.uri}: cannot create the stream")
            payload = cam.get_payload()
            for _ in range(self.buffers):
                stream.push_buffer(Aravis.Buffer.new_allocate(payload))
            device.connect("control-lost", self._on_control_lost)
            cam.start_acquisition()
        except CaptureError as exc:
            err = str(exc)
        except Exception as exc:  # noqa: BLE001 - GLib.Error from a feature the camera refused
            err = f"{self.uri}: cannot configure the camera ({exc})"
        if err is not None:
            # release the camera's control channel now (a GigE camera takes one controller:
            # a half-opened one left to the garbage collector would lock the next attempt out)
            cam = device = stream = None
            import gc

            gc.collect()
            raise CaptureError(err)
        self._cam, self._stream, self._device_obj = cam, stream, device
        self._lost = False
        self._last_frame_t = time.monotonic()
        self.frames_read = 0

    def _on_control_lost(self, *_args) -> None:
        self._lost = True

    def _configure(self, Aravis, cam) -> None:
        cam.set_acquisition_mode(Aravis.AcquisitionMode.CONTINUOUS)
        cam.set_pixel_format_from_string(self.pixel_format)
        if self.width or self.height or self.offset_x or self.offset_y:
            sw, sh = cam.get_sensor_size()
            w = self.width or sw - self.offset_x
            h = self.height or sh - self.offset_y
            cam.set_region(self.offset_x, self.offset_y, w, h)
        if self.packet_size and cam.is_gv_device():
            cam.gv_set_packet_size(self.packet_size)
        if self.exposure_us > 0:
            if cam.is_exposure_auto_available():
                cam.set_exposure_time_auto(Aravis.Auto.OFF)
            cam.set_exposure_time(self.exposure_us)
        if self.gain_db is not None:
            if cam.is_gain_auto_available():
                cam.set_gain_auto(Aravis.Auto.OFF)
            cam.set_gain(float(self.gain_db))
        if self.trigger == "free_run":
            cam.clear_triggers()
            if self.fps > 0:
                cam.set_frame_rate(self.fps)
        else:
            cam.set_trigger("Software" if self.trigger == "software" else self.trigger_line)

    def readback(self) -> dict:
        """The camera's settings as it reports them now (what the config asked for, as applied)."""
        cam = self._need_open()
        region = cam.get_region()
        trig = cam.get_string("TriggerMode") if cam.is_feature_available("TriggerMode") else "Off"
        return {
            "vendor": cam.get_vendor_name(), "model": cam.get_model_name(), "serial": cam.get_device_serial_number(),
            "pixel_format": cam.get_pixel_format_as_string(),
            "offset_x": region.x, "offset_y": region.y, "width": region.width, "height": region.height,
            "exposure_us": cam.get_exposure_time(), "gain_db": cam.get_gain() if cam.is_gain_available() else None,
            "fps": cam.get_frame_rate() if cam.is_frame_rate_available() else 0.0,
            "trigger_mode": trig,
            "trigger_source": cam.get_trigger_source() if trig == "On" else "",
            "payload_bytes": cam.get_payload(),
        }

    def _need_open(self):
        if self._cam is None:
            raise CaptureError(f"{self.uri}: not open")
        return self._cam

    def close(self) -> None:
        """Stop acquisition and release the camera (its control channel: another process, or a
        reopen, can take it)."""
        cam = self._cam
        self._cam = self._stream = self._device_obj = None
        if cam is not None:
            try:
                cam.stop_acquisition()
            except Exception:  # noqa: BLE001 - a dead camera cannot be stopped: nothing to do
                pass
        del cam
        import gc

        gc.collect()       # drop the GObjects now: the GigE control channel closes with them

    # -- frames ----------------------------------------------------------------------------
    def software_trigger(self) -> None:
        self._need_open().software_trigger()

    def read(self) -> Frame | None:
        """The next frame, or None when none came within ``timeout_s`` (see module docstring)."""
        self._need_open()
        if self._lost:
            raise CaptureError(f"{self.uri}: the camera's control connection was lost")
        buf = self._stream.timeout_pop_buffer(int(self.timeout_s * 1e6))
        if buf is None:
            if time.monotonic() - self._last_frame_t > self.lost_after_s:
                raise CaptureError(f"{self.uri}: no frame for {self.lost_after_s:.1f} s (camera unplugged or stalled?)")
            return None
        try:
            return self._frame(buf)
        finally:
            self._stream.push_buffer(buf)

    def _frame(self, buf) -> Frame | None:
        from gi.repository import Aravis

        if buf.get_status() != Aravis.BufferStatus.SUCCESS:
            self.incomplete += 1
            return None
        self._last_frame_t = time.monotonic()
        w, h = buf.get_image_width(), buf.get_image_height()
        encoding, channels = PIXEL_FORMATS[self.pixel_format]
        data = buf.get_image_data()
        if len(data) < w * h * channels:
            self.incomplete += 1
            return None
        shape = (h, w) if channels == 1 else (h, w, channels)
        image = np.frombuffer(data, np.uint8, w * h * channels).reshape(shape)
        self.frames_read += 1
        return Frame(image, encoding, int(buf.get_timestamp()), int(buf.get_frame_id()))
