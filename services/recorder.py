"""Recorder: writes the 3D skeleton stream to a JSON Lines file (the replay output format).

File format: first line ``{"joint_names": [25 BODY25 names]}``; then one line per frame,
in arrival order (= frame order; replay is lossless and ordered)::

    {"frame": k, "people": [{"id": int, "joints": [[x, y, z, conf] or null, ... 25 ...]}]}

x y z in metres in the dataset's world frame; a joint is null when it is missing (NaN
position or confidence 0). Values are rounded to 1e-6.

Inputs:
    mocap/<rig>/skeletons             skeletons
    mocap/<rig>/control/eos           with eos_from = ["association"]: exit 0 at the end
Outputs: the file only (and the heartbeat).
Settings ([services.recorder]):
    out = "out/skeletons.jsonl"  output file (folders are created)
    flush_every = 30             flush the file every N frames [>= 1]
    stats_out = ""               at exit write JSON figures here: frames, fps (first to last frame
                                 received), end-to-end latency (ms, detections timestamp -> written;
                                 same-host clock)
    on_start = "replace"         what a start does with an existing file: "replace" it and its
                                 segments (a restart of this service within the same `appliance up`
                                 run continues it), or "append" to it always [one of "replace",
                                 "append"]
    segment_mb = 0.0             close the file as a numbered segment <stem>.<NNNNNN><suffix> once
                                 it passes this size and start a new one under the same name (0: one
                                 file) [>= 0.0]
    keep_mb = 0.0                delete the oldest segments while the file and its segments pass
                                 this size (0: keep all) [>= 0.0]
    min_free_mb = 500.0          write nothing while the disk holding the file has less free space
                                 than this (counted as dropped_disk; goes on once there is room) [>=
                                 0.0]
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from appliance.bus import keys
from appliance.bus.convert import skeletons_record
from appliance.errors import ConfigError, DataFormatError
from appliance.service.base import Service, main
from appliance.service.config import Setting
from appliance.service.output_files import OUTPUT_SETTINGS, GrowingFile
from appliance.skeletons import body25


class Recorder(Service):
    """Write the skeleton stream to a JSON Lines file."""

    SETTINGS = (
        Setting("out", "out/skeletons.jsonl", "output file (folders are created)"),
        Setting("flush_every", 30, "flush the file every N frames", min=1),
        Setting("stats_out", "", "at exit write JSON figures here: frames, fps (first to last frame received), "
                "end-to-end latency (ms, detections timestamp -> written; same-host clock)"),
        *OUTPUT_SETTINGS,
    )

    def configure(self, s):
        self.out_path = Path(s.get("out", "out/skeletons.jsonl", str))
        self.flush_every = s.get("flush_every", 30, int)
        self.stats_out = s.get("stats_out", "", str)
        self.output = GrowingFile(self.section, self.out_path, s, self.log)
        self.frames_written = 0
        self._file = None
        self._size = 0  # bytes in the file
        self._t_first = self._t_last = None
        # latency (ms) of the frames written: running sum and max (no per-frame list: a
        # recorder runs for days)
        self._lat_ms_sum = 0.0
        self._lat_ms_max = 0.0

    def setup(self):
        try:
            self.out_path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self._open()
        except OSError as exc:
            raise ConfigError(f"[services.{self.section}] out = {str(self.out_path)!r}: cannot write "
                              f"({exc.strerror}{'; it is a folder' if self.out_path.is_dir() else ''})") from None
        self.subscribe(keys.skeletons(self.rig), "skeletons", self.on_skeletons)

    def _open(self):
        """The output file: replaced (header first), or continued after its last whole line."""
        resumed = self.output.resume(_whole_lines_end)
        if resumed is None:
            return self._new_file()
        self._size = resumed
        return self.out_path.open("a")

    def _new_file(self):
        fh = self.out_path.open("w")
        head = json.dumps({"joint_names": list(body25.JOINT_NAMES)}) + "\n"
        fh.write(head)
        fh.flush()
        self._size = len(head)
        return fh

    def on_skeletons(self, body, key):
        if not self.output.writable():  # the disk is short of min_free_mb (counted)
            return
        line = json.dumps(skeletons_record(body), separators=(",", ":")) + "\n"  # ASCII: 1 byte a character
        self._file.write(line)
        self._size += len(line)
        if self.output.due(self._size):
            self._file.close()
            self.output.rotate()
            self._file = self._new_file()
        now = time.time_ns()
        self._t_first = self._t_first or now
        self._t_last = now
        lat = (now - body["timestamp_ns"]) / 1e6
        self._lat_ms_sum += lat
        self._lat_ms_max = max(self._lat_ms_max, lat) if self.frames_written else lat
        self.frames_written += 1
        self._count_out()
        if self.frames_written % self.flush_every == 0:
            self._file.flush()

    def heartbeat_body(self) -> dict:
        body = super().heartbeat_body()
        body["output"] = self.output.status()
        return body

    def stats(self) -> dict:
        n = self.frames_written
        span = (self._t_last - self._t_first) / 1e9 if n > 1 else 0.0
        return {
            "frames": n,
            "fps": (n - 1) / span if span > 0 else 0.0,
            "latency_ms_mean": self._lat_ms_sum / n if n else 0.0,
            "latency_ms_max": self._lat_ms_max if n else 0.0,
        }

    def teardown(self):
        if self._file is not None:
            self._file.close()
            st = self.stats()
            self.log.info("%s: %d frames, %.1f fps, latency %.1f ms mean", self.out_path, st["frames"], st["fps"], st["latency_ms_mean"])
            if self.stats_out:
                Path(self.stats_out).write_text(json.dumps(st))


def _whole_lines_end(path: Path) -> int:
    """Byte offset after the last newline of a skeleton file (what follows is a line cut by a
    crash); DataFormatError naming the file when its first line is not the header."""
    with path.open("rb") as fh:
        head = fh.readline()
        try:
            ok = head.endswith(b"\n") and "joint_names" in json.loads(head)
        except (ValueError, TypeError):
            ok = False
        if not ok:
            raise DataFormatError(f"{path}: not a skeleton file (its first line is not the joint_names header)")
        size = fh.seek(0, 2)
        pos = size
        while pos > len(head):
            step = min(65536, pos - len(head))
            fh.seek(pos - step)
            chunk = fh.read(step)
            k = chunk.rfind(b"\n")
            if k >= 0:
                return pos - step + k + 1
            pos -= step
        return len(head)


if __name__ == "__main__":
    sys.exit(main(Recorder))
