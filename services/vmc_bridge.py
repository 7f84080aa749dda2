"""VMC bridge: drives one avatar from the ``smplx`` stream over the VMC protocol (OSC over UDP).

Follows one person (a track id, or the one closest to ``centre``, switching to the closest
remaining person when they leave, and picking anew when the stream's tracking ``epoch``
changes: the ids started again) and sends each fitted frame as one OSC bundle to a VMC
receiver (VSeeFace, Warudo, EVMC4U, VMC4B): ``/VMC/Ext/OK``, ``/VMC/Ext/T``,
``/VMC/Ext/Root/Pos``, ``/VMC/Ext/Bone/Pos`` per Unity HumanBodyBones bone (fingers
included), ``/VMC/Ext/Blend/Val`` per ARKit expression weight and ``/VMC/Ext/Blend/Apply``
(conversion and packets: appliance.client.vmc). Frames without the followed person send
``/VMC/Ext/OK 0`` and the time only. With ``send_hz`` it sends at that rate instead, the
poses between two stream frames interpolated (``send_delay_s`` behind the newest), so an avatar
drawn at 60-120 Hz does not step at each stream frame; ``smoothing`` filters the jitter (One
Euro, some lag: docs/clients.md). A restarted bridge (a crash under the supervisor) follows the
person it followed before (``state_file``), not the one closest to ``centre``.

Inputs:
    mocap/<rig>/smplx                 smplx (the fitting service)
    mocap/<rig>/control/eos           with eos_from = [...]: exit 0 once those ended
Outputs: UDP packets to host:port (and the heartbeat).
Settings ([services.vmc_bridge]):
    host = "127.0.0.1"              the VMC receiver's address (loopback unless allow_non_loopback)
    port = 39539                    the VMC receiver's UDP port (VMC's default 39539) [1..65535]
    track_id = -1                   follow this track id; -1: the person closest to centre
    centre = [0.0, 0.0]             x, y (metres, world floor plane) for track_id = -1
    capitalize_blendshapes = false  send EyeBlinkLeft instead of ARKit's eyeBlinkLeft
    allow_non_loopback = false      allow a receiver on another host (sends over the network)
    smoothing = false               One Euro smoothing of the followed person
                                    (appliance.client.smoothing: less jitter, some lag;
                                    docs/clients.md)
    min_cutoff_hz = 10.0            smoothing: the cutoff of a still joint (lower: smoother, more
                                    lag) [>= 0.01]
    beta = 1.0                      smoothing: how fast the cutoff rises with speed (Hz per m/s of
                                    the translation, per unit/s of a joint quaternion) [>= 0.0]
    send_hz = 0.0                   send this many frames a second, the poses between the stream's
                                    frames interpolated (appliance.client.interpolation; 0: each
                                    stream frame as it comes) [0.0..240.0]
    send_delay_s = 0.07             with send_hz: how far the sent poses run behind the newest frame
                                    (s; about one stream frame period interpolates) [0.0..2.0]
    state_file = ""                 whom it follows, for restarts ("": the supervisor's run folder
                                    in live mode, none otherwise; "none": never)
    state_every_s = 1.0             save it at least this often while sending, and at every switch
                                    (s) [>= 0.0]
    state_max_age_s = 30.0          a saved state older than this is not resumed [>= 0.0]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from appliance.bus import keys
from appliance.errors import ConfigError
from appliance.service.base import Service, main
from appliance.service.config import Setting
from appliance.service.state_file import resume_state, save_state, state_path


#: with send_hz: nothing is sent once the newest stream frame is older than this (s)
MAX_HOLD_S = 1.0


class VmcBridge(Service):
    """The ``smplx`` stream -> VMC packets for one person."""

    WARM_UP_KERNELS = ("appliance.fitting.kinematics",)  # posing: else the first frame waits ~0.3 s

    SETTINGS = (
        Setting("host", "127.0.0.1", "the VMC receiver's address (loopback unless allow_non_loopback)"),
        Setting("port", 39539, "the VMC receiver's UDP port (VMC's default 39539)", min=1, max=65535),
        Setting("track_id", -1, "follow this track id; -1: the person closest to centre"),
        Setting("centre", [0.0, 0.0], "x, y (metres, world floor plane) for track_id = -1", items=float),
        Setting("capitalize_blendshapes", False, "send EyeBlinkLeft instead of ARKit's eyeBlinkLeft"),
        Setting("allow_non_loopback", False, "allow a receiver on another host (sends over the network)"),
        Setting("smoothing", False, "One Euro smoothing of the followed person (appliance.client.smoothing: less "
                "jitter, some lag; docs/clients.md)"),
        Setting("min_cutoff_hz", 10.0, "smoothing: the cutoff of a still joint (lower: smoother, more lag)", min=0.01),
        Setting("beta", 1.0, "smoothing: how fast the cutoff rises with speed (Hz per m/s of the translation, "
                "per unit/s of a joint quaternion)", min=0.0),
        Setting("send_hz", 0.0, "send this many frames a second, the poses between the stream's frames "
                "interpolated (appliance.client.interpolation; 0: each stream frame as it comes)", min=0.0, max=240.0),
        Setting("send_delay_s", 0.07, "with send_hz: how far the sent poses run behind the newest frame (s; about "
                "one stream frame period interpolates)", min=0.0, max=2.0),
        Setting("state_file", "", 'whom it follows, for restarts ("": the supervisor\'s run folder in live mode, '
                'none otherwise; "none": never)'),
        Setting("state_every_s", 1.0, "save it at least this often while sending, and at every switch (s)", min=0.0),
        Setting("state_max_age_s", 30.0, "a saved state older than this is not resumed", min=0.0),
    )

    def configure(self, s):
        from appliance.client.vmc import PersonSelector, VmcSender

        centre = list(s.get("centre"))
        if len(centre) != 2:
            raise ConfigError(f"[services.{self.section}] centre = {centre}: expected [x, y] metres")
        try:
            self.sender = VmcSender(s.get("host"), s.get("port"), s.get("allow_non_loopback"))
        except ValueError as exc:
            raise ConfigError(f"[services.{self.section}] host: {exc}") from None
        self.selector = PersonSelector(s.get("track_id"), centre)
        self.capitalize = s.get("capitalize_blendshapes")
        self.smoother = None
        if s.get("smoothing"):
            from appliance.client.smoothing import OneEuroSettings, StreamSmoother

            self.smoother = StreamSmoother(OneEuroSettings(min_cutoff_hz=s.get("min_cutoff_hz"), beta=s.get("beta")))
        self.send_hz = s.get("send_hz")
        self.timeline = None
        if self.send_hz > 0:
            from appliance.client.interpolation import PoseTimeline

            self.timeline = PoseTimeline(s.get("send_delay_s"))
            self.idle_wait_s = min(self.idle_wait_s, 0.5 / self.send_hz)   # wake for every send
        self._next_send = 0.0
        # (a bridge told its track id has nothing to remember)
        self.state_path = state_path(s.get("state_file"), self.section, self.mode) if s.get("track_id") < 0 else None
        self.state_every_s = s.get("state_every_s")
        self.state_max_age_s = s.get("state_max_age_s")
        self._saved, self._saved_at = None, 0.0
        self.converter = None
        self.frames_sent = 0
        self.bridge_ms = 0.0

    def setup(self):
        from appliance.client.vmc import PersonToVmc
        from appliance.fitting.posing import Poser

        self.converter = PersonToVmc(Poser())
        saved = resume_state(self.state_path, self.state_max_age_s, self.log)
        if saved is not None:
            self.selector.restore(saved[1])
            self.log.info("following track %s (epoch %s) again, from %s", self.selector.current,
                          self.selector.epoch, self.state_path)
        self.subscribe(keys.smplx(self.rig), "smplx", self._on_smplx)

    def _save_state(self) -> None:
        """Whom it follows, to the state file: at every switch, else at most every ``state_every_s``."""
        state = self.selector.state()
        now = time.monotonic()
        if self.state_path is None or (state == self._saved and now - self._saved_at < self.state_every_s):
            return
        try:
            save_state(self.state_path, {}, state)
        except OSError as exc:
            self.record_error(f"cannot write the bridge state {self.state_path}", exc)
            return
        self._saved, self._saved_at = state, now

    def _on_smplx(self, body: dict, key: str) -> None:
        if body["backend"] != self.converter.poser.model.name:
            raise ConfigError(f"{key}: backend {body['backend']!r}, this bridge poses "
                              f"{self.converter.poser.model.name!r}")
        if self.timeline is not None:      # sent by tick(), send_hz times a second
            self.timeline.add(self.smoother.smooth(body) if self.smoother is not None else body)
            return
        t0 = time.perf_counter()
        person = self.selector.pick(body["people"], body.get("epoch"))
        if person is not None and self.smoother is not None:
            person = self.smoother.smooth(dict(body, people=[person]))["people"][0]
        self._send(person, body, body["timestamp_ns"])
        self.bridge_ms += (time.perf_counter() - t0) * 1000.0

    def tick(self) -> bool:
        """With ``send_hz``: the followed person at the playback time, when a send is due (none
        once the newest frame is older than ``MAX_HOLD_S``: the stream stopped)."""
        if self.timeline is None or not self.timeline.frames:
            return False
        now = time.monotonic()
        if now < self._next_send:
            return False
        self._next_send += 1.0 / self.send_hz
        if self._next_send < now:             # late (or the first): the next one a period from now
            self._next_send = now + 1.0 / self.send_hz
        if now - self.timeline.frames[-1][1] > MAX_HOLD_S:
            return False
        t0 = time.perf_counter()
        people, newest = self.timeline.people(now)
        person = self.selector.pick(people, newest.get("epoch"))
        self._send(person, newest, self.timeline.playback_ns(now))
        self.bridge_ms += (time.perf_counter() - t0) * 1000.0
        return False

    def _send(self, person: dict | None, body: dict, t_ns: int) -> None:
        """One VMC bundle: ``person`` (None: /VMC/Ext/OK 0) with ``body``'s expression labels."""
        from appliance.client.vmc import blend_names
        from appliance.fitting.stream import LABELS

        self._save_state()
        pose, blend = None, []
        if person is not None:
            pose = self.converter.pose(person)
            labels = LABELS.get(body["expression_labels"], ())
            values = np.asarray(person["expression"], np.float64).tolist()
            blend = list(zip(blend_names(labels, self.capitalize), values))
        self.sender.send(pose, blend, t_ns * 1e-9)
        self.frames_sent += 1
        self._count_out()

    def teardown(self):
        if self.frames_sent:
            self.log.info("%d VMC frames sent, %.2f ms per frame, %d person switches", self.frames_sent,
                          self.bridge_ms / self.frames_sent, self.selector.switched)


if __name__ == "__main__":
    sys.exit(main(VmcBridge))
