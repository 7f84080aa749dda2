"""Aravis's fake GigE Vision camera (``arv-fake-gv-camera-0.8``) on 127.0.0.1, for tests.

Bound to loopback only; always stopped (SIGTERM, then SIGKILL) when the context ends.
"""

from __future__ import annotations

import shutil
import subprocess
import time

import pytest

from appliance.capture.aravis_source import INSTALL_HINT, aravis_missing

FAKE_GV = "arv-fake-gv-camera-0.8"


def skip_without_aravis():
    why = aravis_missing()
    if why:
        pytest.skip(why)
    if shutil.which(FAKE_GV) is None:
        pytest.skip(f"{FAKE_GV} not installed (Debian aravis-tools; {INSTALL_HINT})")


class FakeGvCamera:
    """``with FakeGvCamera() as cam:`` -- the fake camera runs at 127.0.0.1 inside the block."""

    def __init__(self):
        self.proc: subprocess.Popen | None = None

    def start(self, wait_s: float = 5.0) -> None:
        from appliance.capture.aravis_source import load_aravis

        self.proc = subprocess.Popen([FAKE_GV, "-i", "127.0.0.1"], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True)
        Aravis, Gio = load_aravis()
        lo = Gio.InetAddress.new_from_string("127.0.0.1")
        deadline = time.monotonic() + wait_s
        while True:
            try:
                probe = Aravis.GvDevice.new(lo, lo)
                del probe                   # gives the camera's control channel back
                import gc

                gc.collect()
                return
            except Exception:  # noqa: BLE001 - not answering yet
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.stop()
                    raise RuntimeError(f"{FAKE_GV} did not come up on 127.0.0.1") from None
                time.sleep(0.1)

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(3)
        self.proc = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
