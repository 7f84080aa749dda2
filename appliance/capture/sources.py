"""One camera source from a grabber's settings: ``source`` picks the kind, ``address`` the camera.

Kinds (``source``): ``"v4l2"`` (OpenCVSource on ``/dev/videoN``), ``"video"`` (OpenCVSource on
a file), ``"aravis"`` (AravisSource: GigE Vision by IP ``address`` or USB3 Vision by ``serial``),
``"fake"`` (FakeCameraSource, synthetic frames on the host trigger grid). Older configs give a
device path / index or a file path directly as ``source``. Every source has ``open()``,
``close()``, ``is_open``, ``uri`` and ``read()`` (a Frame or an RGB array; None: no frame now /
end of file) and raises CaptureError naming the camera when it fails. The settings each kind
reads are documented in services/grabber.py.
"""

from __future__ import annotations

from appliance.capture.opencv_source import OpenCVSource, _DEVICE
from appliance.errors import ConfigError

KINDS = ("v4l2", "video", "aravis", "fake")


def make_source(s, where: str):
    """(kind, source) for the settings ``s`` (appliance.service.config.Settings) of ``[where]``."""
    from appliance.capture.aravis_source import AravisSource
    from appliance.capture.fake_source import FakeCameraSource
    from appliance.capture.opencv_source import CaptureError

    kind = s.get("source", "", str)
    address = s.get("address", "", str)
    if kind not in KINDS:
        if not kind:
            raise ConfigError(f"[{where}] camera and source are required")
        address, kind = kind, ("v4l2" if _DEVICE.match(kind) else "video")
    width, height, fps = s.get("width", 0, int), s.get("height", 0, int), s.get("fps", 0.0, float)
    fmt = s.get("pixel_format", "", str)
    camera = s.get("camera", "", str)
    try:
        if kind in ("v4l2", "video"):
            if not address:
                raise ConfigError(f"[{where}] source = {kind!r} needs address (a device or a file)")
            if (kind == "v4l2") != bool(_DEVICE.match(address)):
                raise ConfigError(f"[{where}] address {address!r} is not a {'V4L2 device' if kind == 'v4l2' else 'file'}")
            return kind, OpenCVSource(address, width, height, fps, fmt or s.get("fourcc", "", str))
        if kind == "fake":
            return kind, FakeCameraSource(width or 640, height or 480, fps or 30.0, fmt or "mono8", camera or "fake")
        gain = s.get("gain_db", -1.0, float)
        return kind, AravisSource(
            address=address, serial=s.get("serial", "", str), interface_address=s.get("interface_address", "", str),
            pixel_format=fmt or "Mono8", width=width, height=height, offset_x=s.get("offset_x", 0, int),
            offset_y=s.get("offset_y", 0, int), exposure_us=s.get("exposure_us", 0.0, float),
            gain_db=None if gain < 0 else gain, fps=fps, trigger=s.get("trigger", "free_run", str),
            trigger_line=s.get("trigger_line", "Line0", str), buffers=s.get("buffers", 8, int),
            lost_after_s=s.get("lost_after_s", 2.0, float), packet_size=s.get("packet_size", 0, int),
            usb_vendor=s.get("usb_vendor", "", str), usb_model=s.get("usb_model", "", str))
    except CaptureError as exc:
        raise ConfigError(f"[{where}] {exc}") from None
