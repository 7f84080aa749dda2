"""A trigger box emulated behind a pyusb backend (``usb.backend.IBackend``): the firmware's
protocol (appliance.capture.trigger_box) in Python, for tests and for trying a rig without
the hardware (services/trigger_box.py ``fake = true``).

``FakeTriggerBoxBackend(serial="TB0001")`` enumerates one device 0x1209:0x0001 answering the
vendor requests and the string descriptors pyusb reads for the serial number. Its clock is
``clock_us()`` (default: the host's monotonic clock, microseconds) so tests can drive time.
Faults to inject: ``stall`` (requests answered with a STALL), ``timeout`` (requests that time
out), ``replies`` (request -> raw reply bytes replacing the real one: short, corrupt),
``unplugged`` (every transfer fails with ENODEV), :meth:`skip_pulses` (the count jumps).
``align = True`` puts the pulses on the multiples of the period of ``clock_us`` (with the host's
``time.time_ns() // 1000`` as clock: the trigger grid appliance.capture.fake_source's cameras
expose on, so an emulated rig behaves like a wired one).
"""

from __future__ import annotations

import errno
import struct
import time

import usb.backend
import usb.core

from appliance.capture import trigger_box as tb


class _DeviceDescriptor:
    bLength, bDescriptorType, bcdUSB = 18, 1, 0x0200
    bDeviceClass = bDeviceSubClass = bDeviceProtocol = 0
    bMaxPacketSize0 = 64
    idVendor, idProduct, bcdDevice = tb.VID, tb.PID, 0x0100
    iManufacturer, iProduct, iSerialNumber = 1, 2, 3
    bNumConfigurations = 1
    address, bus, port_number, port_numbers, speed = 7, 1, 1, (1,), 2


class FakeTriggerBoxBackend(usb.backend.IBackend):
    def __init__(self, serial: str = "TB0001", clock_us=None, align: bool = False):
        super().__init__()
        self.serial = serial
        self.clock_us = clock_us or (lambda: time.monotonic_ns() // 1000)
        self.align = bool(align)
        self.rate_mhz, self.pulse_us = 30_000, 1000
        self.running = False
        self._t_first_us = 0          # time of pulse 1 since START
        self._count_base = 0          # count carried over (START keep / STOP / SET_RATE)
        self._extra = 0               # injected jumps
        self._last_stopped_us = 0     # the last pulse's time once stopped
        self.stall: set[int] = set()
        self.timeout: set[int] = set()
        self.replies: dict[int, bytes] = {}
        self.unplugged = False
        self.requests: list[int] = []

    # -- the firmware's state ---------------------------------------------------------------
    @property
    def period_us(self) -> float:
        return 1e9 / self.rate_mhz

    def _pulses_since_start(self, now: int) -> int:
        if not self.running or now < self._t_first_us:
            return 0
        return int((now - self._t_first_us) // self.period_us) + 1

    def count(self, now: int | None = None) -> int:
        now = self.clock_us() if now is None else now
        return self._count_base + self._extra + self._pulses_since_start(now)

    def last_pulse_us(self, now: int) -> int:
        n = self._pulses_since_start(now)
        return int(self._t_first_us + (n - 1) * self.period_us) if n else self._last_stopped_us

    def skip_pulses(self, n: int) -> None:
        self._extra += int(n)

    def _freeze(self, now: int) -> None:
        """Fold the pulses so far into the base count (before changing the rate or stopping)."""
        if self.running:
            self._last_stopped_us = self.last_pulse_us(now)
            self._count_base += self._pulses_since_start(now)
            self._t_first_us = int(self._last_stopped_us + self.period_us)

    def _request(self, req: int, value: int, data: bytes) -> bytes:
        now = self.clock_us()
        if req == tb.SET_RATE:
            if len(data) != 6:
                raise usb.core.USBError("stall", errno.EPIPE, errno.EPIPE)
            rate_mhz, pulse_us = struct.unpack("<IH", data)
            if not 1000 <= rate_mhz <= 1_000_000 or pulse_us < 1 or pulse_us >= 1e9 / rate_mhz:
                raise usb.core.USBError("stall", errno.EPIPE, errno.EPIPE)
            self._freeze(now)
            self.rate_mhz, self.pulse_us = rate_mhz, pulse_us
            return b""
        if req == tb.START:
            if not value:
                self._count_base, self._extra = 0, 0
            elif self.running:
                self._freeze(now)
            self.running = True
            self._t_first_us = now + 1000
            if self.align:   # pulses on the multiples of the period (the fake cameras' grid)
                self._t_first_us = int(-(-self._t_first_us // self.period_us) * self.period_us)
            return b""
        if req == tb.STOP:
            self._freeze(now)
            self.running = False
            return b""
        if req == tb.GET_COUNTER:
            return struct.pack("<Q", self.count(now))
        if req == tb.GET_LAST_PULSE:
            n = self.count(now)
            return struct.pack("<QQQ", n, self.last_pulse_us(now) if n else 0, now)
        if req == tb.GET_INFO:
            return struct.pack("<4sBBIH", tb.MAGIC, tb.PROTOCOL_VERSION, int(self.running), self.rate_mhz, self.pulse_us)
        raise usb.core.USBError("stall", errno.EPIPE, errno.EPIPE)

    # -- IBackend ----------------------------------------------------------------------------
    def enumerate_devices(self):
        yield "fake-trigger-box"

    def get_device_descriptor(self, dev):
        return _DeviceDescriptor()

    def open_device(self, dev):
        return "handle"

    def close_device(self, dev_handle):
        pass

    def _string(self, index: int) -> bytes:
        if index == 0:
            body = struct.pack("<H", 0x0409)                 # langid en-US
        else:
            text = {1: "mocap-appliance", 2: "trigger box", 3: self.serial}.get(index, "")
            body = text.encode("utf-16-le")
        return bytes([2 + len(body), 3]) + body

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        if self.unplugged:
            raise usb.core.USBError("no device", errno.ENODEV, errno.ENODEV)
        if bmRequestType == 0x80 and bRequest == 6 and (wValue >> 8) == 3:        # GET_DESCRIPTOR string
            reply = self._string(wValue & 0xFF)
            n = min(len(reply), len(data))
            data[:n] = type(data)(data.typecode, reply[:n])
            return n
        if bmRequestType & 0x60 != 0x40:
            raise usb.core.USBError("stall", errno.EPIPE, errno.EPIPE)
        self.requests.append(bRequest)
        if bRequest in self.timeout:
            raise usb.core.USBTimeoutError("timeout", errno.ETIMEDOUT, errno.ETIMEDOUT)
        if bRequest in self.stall:
            raise usb.core.USBError("stall", errno.EPIPE, errno.EPIPE)
        if bmRequestType & 0x80 == 0:                                              # OUT
            payload = bytes(data) if data is not None else b""
            self._request(bRequest, wValue, payload)
            return len(payload)
        reply = self.replies.get(bRequest)
        if reply is None:
            reply = self._request(bRequest, wValue, b"")
        n = min(len(reply), len(data))
        data[:n] = type(data)(data.typecode, reply[:n])
        return n
