"""Trigger box: owns the rig's USB trigger box and publishes its pulses' numbers and times.

Sets the box's rate, starts it, then polls its last pulse (GET_LAST_PULSE) ``poll_hz`` times a
second and publishes ``trigger`` with the pulse number and its host-clock time (the box clock
mapped to the host's from the fastest recent round trips, appliance.capture.trigger_box.BoxClock),
from the box's first pulse on (before it, a count of 0 has no pulse time). A restarted box (this
service restarted, the box power-cycled) counts from 0 again: downstream services go on in the
new numbering (appliance.capture.trigger.TriggerOrder).
Grabbers with ``trigger_box = true`` tag each frame with the box's count of its pulse. A box
that fails or is unplugged is reported (errors, last_error) and reopened every ``reopen_s``;
it is stopped on exit.

Inputs:
    (none)
Outputs:
    mocap/<rig>/trigger               trigger (count, t_pulse_ns host clock, period_ns, running)
Settings ([services.trigger_box]):
    rate_hz = 30.0      pulse rate (Hz), the rig's frame rate [0.01..10000.0]
    pulse_us = 1000     pulse width (microseconds) [>= 1]
    vid = 4617          USB vendor id of the box (deploy/trigger_box/README.md) [0..65535]
    pid = 1             USB product id of the box [0..65535]
    serial = ""         the box's serial number ("": the first box found)
    poll_hz = 20.0      GET_LAST_PULSE requests per second [>= 0.001]
    keep_count = false  START keeps the count of a previous run instead of restarting at 0
    reopen_s = 2.0      retry interval for a failed box [>= 0.0]
    fake = false        an emulated box (appliance.capture.fake_trigger_box), no hardware; its
                        pulses fall on the host clock's trigger grid (fake cameras)
"""

from __future__ import annotations

import sys
import time

from appliance.bus import keys
from appliance.capture.trigger_box import VID, PID, BoxClock, TriggerBox, TriggerBoxError
from appliance.errors import ConfigError
from appliance.service.base import Service, main
from appliance.service.config import Setting


class TriggerBoxService(Service):
    """Run the trigger box and publish its pulses."""

    SETTINGS = (
        Setting("rate_hz", 30.0, "pulse rate (Hz), the rig's frame rate", min=0.01, max=10000.0),
        Setting("pulse_us", 1000, "pulse width (microseconds)", min=1),
        Setting("vid", VID, "USB vendor id of the box (deploy/trigger_box/README.md)", min=0, max=0xFFFF),
        Setting("pid", PID, "USB product id of the box", min=0, max=0xFFFF),
        Setting("serial", "", 'the box\'s serial number ("": the first box found)'),
        Setting("poll_hz", 20.0, "GET_LAST_PULSE requests per second", min=0.001),
        Setting("keep_count", False, "START keeps the count of a previous run instead of restarting at 0"),
        Setting("reopen_s", 2.0, "retry interval for a failed box", min=0.0),
        Setting("fake", False, "an emulated box (appliance.capture.fake_trigger_box), no hardware; its pulses "
                "fall on the host clock's trigger grid (fake cameras)"),
    )

    idle_wait_s = 0.002
    allow_missing_section = True

    def configure(self, s):
        self.rate_hz = s.get("rate_hz", 30.0, float)
        self.pulse_us = s.get("pulse_us", 1000, int)
        self.vid, self.pid = s.get("vid", VID, int), s.get("pid", PID, int)
        self.serial = s.get("serial", "", str)
        self.poll_s = 1.0 / max(1e-3, s.get("poll_hz", 20.0, float))
        self.keep_count = s.get("keep_count", False, bool)
        self.reopen_s = s.get("reopen_s", 2.0, float)
        self.fake = s.get("fake", False, bool)
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise ConfigError(f"[services.{self.section}] rate_hz = {self.rate_hz}: expected 1..1000")
        self.period_ns = int(round(1e9 / self.rate_hz))
        self.box = None
        self.clock = BoxClock()
        self._next_open = 0.0
        self._next_poll = 0.0
        self.count = 0
        self.rtt_us = 0.0

    def setup(self):
        self.pub = self.publisher(keys.trigger(self.rig), "trigger")

    def _open(self) -> bool:
        if self.box is not None:
            return True
        if time.monotonic() < self._next_open:
            return False
        self._next_open = time.monotonic() + self.reopen_s
        backend = None
        if self.fake:
            from appliance.capture.fake_trigger_box import FakeTriggerBoxBackend

            # on the host clock's trigger grid, where the synthetic cameras expose
            backend = FakeTriggerBoxBackend(serial=self.serial or "FAKE", clock_us=lambda: time.time_ns() // 1000,
                                            align=True)
        try:
            box = TriggerBox(self.vid, self.pid, self.serial, backend=backend)
            box.info()
            box.set_rate(self.rate_hz, self.pulse_us)
            box.start(keep_count=self.keep_count)
        except TriggerBoxError as exc:
            self.record_error("trigger box", exc)
            return False
        self.box, self.clock = box, BoxClock()
        self.log.info("%s: %.3f Hz, pulses of %d us", box.name, self.rate_hz, self.pulse_us)
        return True

    def tick(self) -> bool:
        if not self._open():
            return False
        now = time.monotonic()
        if now < self._next_poll:
            return False
        self._next_poll = now + self.poll_s
        try:
            t0 = time.time_ns()
            pulse = self.box.last_pulse()
            t1 = time.time_ns()
        except TriggerBoxError as exc:
            self.record_error("trigger box", exc)
            self.box = None
            return False
        self.clock.update(pulse, t0, t1)
        self.rtt_us = (t1 - t0) / 1000
        if pulse.count < self.count:
            self.log.warning("trigger box count went back from %d to %d (box restarted?)", self.count, pulse.count)
        self.count = pulse.count
        if pulse.count == 0:
            # no pulse since START yet: its "last pulse" time is no pulse's (the box's clock
            # origin), and a grabber would tag frames with a number from it (~1e10)
            return False
        self.pub.put({"count": int(pulse.count), "t_pulse_ns": self.clock.to_host_ns(pulse.t_pulse_us),
                      "period_ns": self.period_ns, "running": True})
        return True

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        body["trigger"] = {"count": self.count, "rtt_us": self.rtt_us, "open": self.box is not None}
        return body

    def teardown(self):
        if self.box is not None:
            try:
                self.box.stop()
                self.box.close()
            except TriggerBoxError as exc:
                self.log.warning("stopping the trigger box: %s", exc)


if __name__ == "__main__":
    sys.exit(main(TriggerBoxService, default_section="trigger_box"))
