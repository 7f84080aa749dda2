"""The hardware trigger box: a USB microcontroller that fires every camera's trigger input and
counts the pulses (host side of the protocol; the RP2040 firmware is in deploy/trigger_box/).

The box drives one TTL output (fanned out to each camera's trigger line, e.g. ``Line0``) at a
set rate, counts every pulse since START and timestamps the last one with its microsecond
clock. Every grabber tags its frames with that count (``seq``), so frames of one exposure meet
in the frame-set synchronizer by number, not by guessing from arrival times, and a pulse a
camera missed shows up as a gap.

USB protocol (vendor requests on endpoint 0, recipient device; all integers little-endian)::

    VID:PID 0x1209:0x0001 (pid.codes test PID; set your own in the firmware and the config)
    bmRequestType 0x40 (OUT) / 0xC0 (IN); wValue = wIndex = 0 unless stated

    req  name            dir  data                                   effect / reply
    0x01 SET_RATE        OUT  <I rate_mhz> <H pulse_us>  (6 bytes)    rate in millihertz
                                                                      (1 Hz..1 kHz), pulse width us;
                                                                      applies at the next pulse
    0x02 START           OUT  none; wValue=1 keeps the count          count := 0 (unless kept),
                                                                      first pulse 1 ms later
    0x03 STOP            OUT  none                                    no more pulses; count kept
    0x04 GET_COUNTER     IN   8 bytes: <Q count>                      pulses since START
    0x05 GET_LAST_PULSE  IN   24 bytes: <Q count> <Q t_pulse_us>      the last pulse's number and
                              <Q t_now_us>                            time, and the box's clock
                                                                      now (one atomic read)
    0x06 GET_INFO        IN   12 bytes: <4s "MCTB"> <B version=1>     magic, protocol version,
                              <B running> <I rate_mhz> <H pulse_us>   state
                              (12 bytes)

A request the box does not know, or a SET_RATE out of range, is answered with a STALL.

:class:`TriggerBox` talks to one box (found by VID/PID and optionally its serial number) through
pyusb; any USB failure or malformed reply raises :class:`TriggerBoxError` naming the request
and what was wrong. :class:`BoxClock` maps the box's microsecond clock to the host clock (ns)
from GET_LAST_PULSE round trips, so the service that owns the box (services/trigger_box.py)
can publish each pulse's host time.

**GigE rigs without a box.** GigE Vision cameras that implement IEEE 1588 (PTP) can share one
clock: enable ``GevIEEE1588`` (or ``PtpEnable``) on every camera (Aravis: ``camera.set_boolean
("GevIEEE1588", True)``) and wait until one is master and the others ``Slave``
(``GevIEEE1588Status``); their ``t_device_ns`` then agree to about a microsecond and the
synchronizer can group by timestamp (``key = "timestamp"``). With PTP running, a *scheduled
action command* (GigE Vision 2.0) triggers all cameras at one future PTP time: set
``ActionDeviceKey``, ``ActionGroupKey`` / ``ActionGroupMask`` and ``TriggerSource = Action1`` on
each camera (GenICam features, through Aravis's ``set_integer`` / ``set_string``), then send
the GVCP ACTION_CMD packet (UDP port 3956, with the keys and an ``action_time`` in PTP ns) to
the camera subnet's broadcast address -- Aravis 0.8.26 as packaged by Debian has no call for
it, so it is a small UDP sender, and it is a broadcast: only on the camera network, never
here. Without either, the host-clock trigger grid
(appliance.capture.trigger, and software triggers on that grid) stays the fallback.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from appliance.errors import ApplianceError

VID, PID = 0x1209, 0x0001
OUT, IN = 0x40, 0xC0
SET_RATE, START, STOP, GET_COUNTER, GET_LAST_PULSE, GET_INFO = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
MAGIC = b"MCTB"
PROTOCOL_VERSION = 1
REQUEST_NAMES = {SET_RATE: "SET_RATE", START: "START", STOP: "STOP", GET_COUNTER: "GET_COUNTER",
                 GET_LAST_PULSE: "GET_LAST_PULSE", GET_INFO: "GET_INFO"}
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 1000.0


class TriggerBoxError(ApplianceError):
    """The trigger box is missing, failed a request, or replied something malformed."""


@dataclass
class BoxInfo:
    version: int
    running: bool
    rate_hz: float
    pulse_us: int


@dataclass
class LastPulse:
    count: int          # pulses since START (the last pulse's number)
    t_pulse_us: int     # its time, box clock (microseconds since the box booted)
    t_now_us: int       # the box clock when it answered


class TriggerBox:
    """One trigger box over pyusb (see module docstring).

    Args:
        vid, pid: USB ids; serial: the box's serial number string ("" = the first box);
        backend: a pyusb backend (None: libusb; tests pass a fake one); timeout_ms per request.
    """

    def __init__(self, vid: int = VID, pid: int = PID, serial: str = "", backend=None, timeout_ms: int = 200):
        self.vid, self.pid, self.serial, self.timeout_ms = int(vid), int(pid), str(serial), int(timeout_ms)
        self.name = f"trigger box {self.vid:04x}:{self.pid:04x}" + (f" serial {self.serial}" if self.serial else "")
        self._dev = self._find(backend)

    def _find(self, backend):
        import usb.core
        import usb.util

        def match(dev):
            if not self.serial:
                return True
            try:
                return usb.util.get_string(dev, dev.iSerialNumber) == self.serial
            except (usb.core.USBError, ValueError):
                return False

        try:
            dev = usb.core.find(idVendor=self.vid, idProduct=self.pid, backend=backend, custom_match=match)
        except usb.core.NoBackendError:
            raise TriggerBoxError(f"{self.name}: no USB backend (install libusb-1.0)") from None
        except usb.core.USBError as exc:
            raise TriggerBoxError(f"{self.name}: USB error while looking for it ({exc})") from None
        if dev is None:
            raise TriggerBoxError(f"{self.name}: not found (plugged in? udev rule for access, deploy/trigger_box/README.md)")
        return dev

    # -- transfers ---------------------------------------------------------------------------
    def _out(self, req: int, data: bytes = b"", value: int = 0) -> None:
        import usb.core

        try:
            n = self._dev.ctrl_transfer(OUT, req, value, 0, data or None, self.timeout_ms)
        except usb.core.USBError as exc:
            raise TriggerBoxError(f"{self.name}: {REQUEST_NAMES[req]} failed ({self._why(exc)})") from None
        if data and n != len(data):
            raise TriggerBoxError(f"{self.name}: {REQUEST_NAMES[req]}: the box took {n} of {len(data)} bytes")

    def _in(self, req: int, length: int) -> bytes:
        import usb.core

        try:
            data = bytes(self._dev.ctrl_transfer(IN, req, 0, 0, length, self.timeout_ms))
        except usb.core.USBError as exc:
            raise TriggerBoxError(f"{self.name}: {REQUEST_NAMES[req]} failed ({self._why(exc)})") from None
        if len(data) != length:
            raise TriggerBoxError(f"{self.name}: {REQUEST_NAMES[req]}: reply of {len(data)} bytes, expected {length}")
        return data

    @staticmethod
    def _why(exc) -> str:
        import errno

        import usb.core

        if isinstance(exc, usb.core.USBTimeoutError) or exc.errno == errno.ETIMEDOUT:
            return "timeout: the box does not answer"
        if exc.errno == errno.EPIPE:
            return "stalled: the box refused the request (unknown request or value out of range)"
        if exc.errno == errno.ENODEV:
            return "the box was unplugged"
        return str(exc)

    # -- requests ---------------------------------------------------------------------------
    def set_rate(self, rate_hz: float, pulse_us: int = 1000) -> None:
        """Pulse rate (Hz, 1..1000) and pulse width (us, below the period)."""
        if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
            raise TriggerBoxError(f"{self.name}: rate {rate_hz} Hz out of range {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g}")
        if not 1 <= pulse_us < 1e6 / rate_hz:
            raise TriggerBoxError(f"{self.name}: pulse width {pulse_us} us does not fit a {rate_hz} Hz period")
        self._out(SET_RATE, struct.pack("<IH", int(round(rate_hz * 1000)), int(pulse_us)))

    def start(self, keep_count: bool = False) -> None:
        self._out(START, value=1 if keep_count else 0)

    def stop(self) -> None:
        self._out(STOP)

    def counter(self) -> int:
        return struct.unpack("<Q", self._in(GET_COUNTER, 8))[0]

    def last_pulse(self) -> LastPulse:
        count, t_pulse, t_now = struct.unpack("<QQQ", self._in(GET_LAST_PULSE, 24))
        if count and t_pulse > t_now:
            raise TriggerBoxError(f"{self.name}: GET_LAST_PULSE: pulse time {t_pulse} us is after the box's "
                                  f"clock {t_now} us (corrupt reply)")
        return LastPulse(count, t_pulse, t_now)

    def info(self) -> BoxInfo:
        magic, version, running, rate_mhz, pulse_us = struct.unpack("<4sBBIH", self._in(GET_INFO, 12))
        if magic != MAGIC:
            raise TriggerBoxError(f"{self.name}: GET_INFO: magic {magic!r}, expected {MAGIC!r} (not a trigger box?)")
        if version != PROTOCOL_VERSION:
            raise TriggerBoxError(f"{self.name}: protocol version {version}, this host speaks {PROTOCOL_VERSION}")
        return BoxInfo(version, bool(running), rate_mhz / 1000.0, pulse_us)

    def close(self) -> None:
        import usb.util

        usb.util.dispose_resources(self._dev)


class BoxClock:
    """Box microseconds -> host nanoseconds, from request round trips.

    :meth:`update` takes one GET_LAST_PULSE reply with the host times just before and after
    the request; the offset comes from the round trip with the smallest delay among the last
    ``window`` (the box's answer lies between the two host times; the midpoint errs by at most
    half the round trip).
    """

    def __init__(self, window: int = 32):
        self.window = int(window)
        self._samples: list[tuple[int, int]] = []    # (round trip ns, offset ns)
        self.offset_ns: int | None = None

    def update(self, pulse: LastPulse, t_before_ns: int, t_after_ns: int) -> None:
        rtt = int(t_after_ns - t_before_ns)
        offset = (t_before_ns + t_after_ns) // 2 - pulse.t_now_us * 1000
        self._samples = (self._samples + [(rtt, offset)])[-self.window :]
        self.offset_ns = min(self._samples)[1]

    def to_host_ns(self, t_box_us: int) -> int:
        if self.offset_ns is None:
            raise TriggerBoxError("box clock: no round trip yet")
        return int(t_box_us) * 1000 + self.offset_ns


def seq_from_box(count: int, t_pulse_ns: int, period_ns: int, t_frame_ns: int, latency_ns: int = 0) -> int:
    """The box's pulse number of a frame that reached the host at ``t_frame_ns`` (ns, host
    clock), ``latency_ns`` after its exposure, given the box's last known pulse (``count`` at
    ``t_pulse_ns``, host clock, see BoxClock) and the pulse period: the nearest pulse."""
    return int(count + round((t_frame_ns - latency_ns - t_pulse_ns) / period_ns))
