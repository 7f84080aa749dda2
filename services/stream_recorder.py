"""Stream recorder: appends chosen bus streams to one recording file (appliance.bus.recording).

Every message of the configured streams is written as it arrives (validated, re-encoded
exactly as on the bus), with its key and receive time; the file is flushed every
``flush_s`` seconds, so a killed recorder loses at most that much, and the file can be read
while it grows. A recorder restarted within the run (a crash, a kill) continues the file
after its last whole record; segments and disk bounds: appliance.service.output_files.

Inputs:
    the streams named in ``streams`` (mocap/<rig>/...)
    mocap/<rig>/control/eos           with eos_from = [...]: exit 0 once those ended
Outputs: the file only (and the heartbeat).
Settings ([services.stream_recorder]):
    out = "out/recording.msgpack"  output file (folders are created)
    streams = ["smplx"]            stream names: skeletons, hand_associations, face_associations,
                                   smplx, body_detections, calibration
    flush_s = 0.5                  flush interval (seconds): the most a crash can lose [0.01..60.0]
    on_start = "replace"           what a start does with an existing file: "replace" it and its
                                   segments (a restart of this service within the same `appliance
                                   up` run continues it), or "append" to it always [one of
                                   "replace", "append"]
    segment_mb = 0.0               close the file as a numbered segment <stem>.<NNNNNN><suffix> once
                                   it passes this size and start a new one under the same name (0:
                                   one file) [>= 0.0]
    keep_mb = 0.0                  delete the oldest segments while the file and its segments pass
                                   this size (0: keep all) [>= 0.0]
    min_free_mb = 500.0            write nothing while the disk holding the file has less free space
                                   than this (counted as dropped_disk; goes on once there is room)
                                   [>= 0.0]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from appliance.bus.codec import encode
from appliance.bus.recording import STREAMS as STREAM_KEYS
from appliance.bus.recording import whole_records, write_record
from appliance.errors import ConfigError
from appliance.service.base import Service, main
from appliance.service.config import Setting
from appliance.service.output_files import OUTPUT_SETTINGS, GrowingFile


class StreamRecorder(Service):
    """Append the configured streams to a recording file."""

    SETTINGS = (
        Setting("out", "out/recording.msgpack", "output file (folders are created)"),
        Setting("streams", ["smplx"], "stream names: skeletons, hand_associations, face_associations, smplx, "
                "body_detections, calibration", items=str),
        Setting("flush_s", 0.5, "flush interval (seconds): the most a crash can lose", min=0.01, max=60.0),
        *OUTPUT_SETTINGS,
    )

    def configure(self, s):
        self.out_path = Path(s.get("out"))
        self.streams = list(s.get("streams"))
        bad = [n for n in self.streams if n not in STREAM_KEYS]
        if bad:
            raise ConfigError(f"[services.{self.section}] streams: unknown {bad} (known: {sorted(STREAM_KEYS)})")
        self.flush_s = s.get("flush_s")
        self.output = GrowingFile(self.section, self.out_path, s, self.log)
        self._file = None
        self._last_flush = time.monotonic()
        self.records = 0

    def setup(self):
        self.out_path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self._open()
        for name in self.streams:
            key_fn, type_name = STREAM_KEYS[name]
            key = key_fn(self.rig)
            self.subscribe(key, type_name, lambda body, k, _t=type_name: self._write(k, _t, body))

    def _open(self):
        """The output file: replaced, or continued after its last whole record."""
        resumed = self.output.resume(lambda path: whole_records(path)[1])
        return self.out_path.open("wb" if resumed is None else "ab")

    def _write(self, key: str, type_name: str, body: dict) -> None:
        if not self.output.writable():  # the disk is short of min_free_mb (counted)
            return
        write_record(self._file, key, type_name, time.time_ns(), encode(type_name, body))
        self.records += 1
        self._count_out()
        if self.output.due(self._file.tell()):
            self._file.close()
            self.output.rotate()
            self._file = self.out_path.open("wb")
        self.tick()

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        body["output"] = self.output.status()
        return body

    def tick(self) -> bool:
        if self._file is not None and time.monotonic() - self._last_flush >= self.flush_s:
            self._file.flush()
            self._last_flush = time.monotonic()
        return False

    def teardown(self):
        if self._file is not None:
            self._file.close()
            self.log.info("%s: %d records", self.out_path, self.records)


if __name__ == "__main__":
    sys.exit(main(StreamRecorder))
