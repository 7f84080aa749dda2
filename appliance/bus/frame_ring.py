"""Camera frames through named shared-memory rings that outlive a restarted grabber.

Why not Zenoh's shared memory for live frames: a process that receives Zenoh SHM buffers --
every frame consumer, and the router that routes them -- keeps the sender's pool mapped (and
locked) for its own lifetime, also after the sender died (eclipse-zenoh/zenoh#2787, open in
1.10). Each restart of a grabber then left its whole pool (16-64 MiB) in the router and in every
consumer: an always-on studio whose grabbers get restarted grows without bound.

A :class:`FrameRing` is one file per publishing key in ``/dev/shm``
(``appliance-ring-<name>``, ``name`` from the key), ``slots`` slots of ``slot_bytes`` each.
The publisher writes an encoded message into the next slot and publishes a small ``frame_ref``
message (ring name, slot, generation, length) on the same key; a receiver copies the slot
out (:class:`RingReader`, one mapping per ring, kept) and decodes it as usual. A restarted
publisher reopens the same file (same geometry), so the memory stays the same however often
it restarts; a ring whose geometry changed is a new file, and readers drop their mapping
of the old one when they see it.

Slot layout: a 64-byte header (``gen`` u64: odd while being written, ``nbytes`` u64) then the
data. A reader checks the generation before and after its copy: a slot written over meanwhile
(the consumer fell more than ``slots`` frames behind) is reported as :class:`StaleFrame`, a
live-mode drop, not a bad message. Writes and reads are plain stores and copies: ordered on
x86-64 (TSO), the GPU PC's architecture.

Rings are for one host: a ``frame_ref`` reaching a consumer on another host names a ring it
does not have (rejected with that reason): frames for another host go with ``transport =
"jpeg"`` or ``[bus] shm = false`` (plain bytes).
"""

from __future__ import annotations

import mmap
import os
import re
import struct
import threading
import time
from pathlib import Path

from appliance.bus.schemas import MessageError

#: where the rings live (tmpfs)
RING_DIR = Path("/dev/shm")
RING_PREFIX = "appliance-ring-"
_MAGIC = b"APRING01"
_FILE_HEADER = struct.Struct("<8sIIQ")     # magic, version, slots, slot_bytes
_SLOT_HEADER = struct.Struct("<QQ")        # gen, nbytes
_HEADER_BYTES = 64                         # file header and each slot header, padded
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,200}$")


class StaleFrame(Exception):
    """The slot a ``frame_ref`` names was written over before it was read (the reader is behind)."""


def ring_name(endpoint: str, key: str = "") -> str:
    """The ring name of a publishing key on a bus endpoint (``tcp/127.0.0.1:7447``,
    ``mocap/studio/cam/0/frame`` -> ``127.0.0.1_7447_mocap_studio_cam_0_frame``): two appliances
    on one host (other endpoints) never share a ring."""
    ep = endpoint[4:] if endpoint.startswith("tcp/") else endpoint
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{ep}_{key}")
    return name[:200]


def ring_path(name: str) -> Path:
    return RING_DIR / f"{RING_PREFIX}{name}"


def available() -> bool:
    """Whether rings can be made here (a writable ``/dev/shm``)."""
    return RING_DIR.is_dir() and os.access(RING_DIR, os.W_OK)


def _slot_offset(slot: int, slot_bytes: int) -> int:
    return _HEADER_BYTES + slot * (_HEADER_BYTES + slot_bytes)


def _file_bytes(slots: int, slot_bytes: int) -> int:
    return _slot_offset(slots, slot_bytes)


class FrameRing:
    """The writing side: ``ring = FrameRing(name, slots=4)``; ``ref = ring.write(data)`` returns
    the ``frame_ref`` body of the slot just written. The slot size is fixed at the first write
    (the payload rounded up to 1 MiB, with a quarter headroom); a bigger payload later makes a
    new ring file with bigger slots."""

    def __init__(self, name: str, slots: int = 4):
        if not _NAME.match(name):
            raise ValueError(f"frame ring name {name!r}: letters, digits, _ . - only")
        if slots < 2:
            raise ValueError(f"frame ring {name}: slots = {slots}, need at least 2")
        self.name, self.slots = name, int(slots)
        self.path = ring_path(name)
        self.slot_bytes = 0
        self._mm: mmap.mmap | None = None
        self._next = 0

    def _open(self, need: int) -> None:
        slot_bytes = -(-int(need * 1.25) // (1 << 20)) * (1 << 20)
        size = _file_bytes(self.slots, slot_bytes)
        if self._mm is not None:
            self._mm.close()
            self._mm = None
        try:  # a restarted publisher: reuse the ring if it has this geometry
            fd = os.open(self.path, os.O_RDWR)
            try:
                head = os.pread(fd, _FILE_HEADER.size, 0)
                if len(head) == _FILE_HEADER.size and os.fstat(fd).st_size == size:
                    magic, _, slots, sb = _FILE_HEADER.unpack(head)
                    if magic == _MAGIC and slots == self.slots and sb == slot_bytes:
                        self._mm = mmap.mmap(fd, size)
            finally:
                os.close(fd)
        except FileNotFoundError:
            pass
        if self._mm is None:  # a new file, renamed into place: readers see a new inode
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                # reserve the pages now: a full /dev/shm is an OSError here (the publisher then
                # sends plain bytes), not a SIGBUS at the first write into a sparse file
                os.posix_fallocate(fd, 0, size)
                self._mm = mmap.mmap(fd, size)
            except OSError:
                os.close(fd)
                fd = -1
                tmp.unlink(missing_ok=True)
                raise
            finally:
                if fd >= 0:
                    os.close(fd)
            self._mm[0:_FILE_HEADER.size] = _FILE_HEADER.pack(_MAGIC, 1, self.slots, slot_bytes)
            os.replace(tmp, self.path)
        self.slot_bytes = slot_bytes

    def write(self, data) -> dict:
        """Copy ``data`` (bytes-like) into the next slot; returns ``{"ring", "slot", "gen", "nbytes"}``."""
        return self.write_parts((data,))

    def write_parts(self, parts) -> dict:
        """:meth:`write` of the concatenation of ``parts`` (bytes-likes), copied straight into
        the slot (no joined copy in between)."""
        views = [memoryview(p).cast("B") for p in parts]
        n = sum(v.nbytes for v in views)
        if self._mm is None or n > self.slot_bytes:
            self._open(n)
        mm = self._mm
        slot = self._next % self.slots
        self._next += 1
        off = _slot_offset(slot, self.slot_bytes)
        gen, _ = _SLOT_HEADER.unpack_from(mm, off)
        gen = gen + 1 if gen % 2 == 0 else gen          # odd: being written
        _SLOT_HEADER.pack_into(mm, off, gen, 0)
        pos = off + _HEADER_BYTES
        for v in views:
            mm[pos:pos + v.nbytes] = v
            pos += v.nbytes
        gen += 1                                         # even: complete
        _SLOT_HEADER.pack_into(mm, off, gen, n)
        return {"ring": self.name, "slot": slot, "gen": gen, "nbytes": n}

    def close(self) -> None:
        if self._mm is not None:
            self._mm.close()
            self._mm = None


class RingReader:
    """The reading side: ``data = reader.read(ref)`` copies the slot a ``frame_ref`` body names.
    Raises :class:`MessageError` for a ref that names no valid ring or slot (a bad message),
    :class:`StaleFrame` when the slot was written over. Thread-safe; one mapping per ring,
    replaced when the ring file was replaced."""

    #: seconds a ring's file is trusted between checks that it was not replaced (a frame of
    #: a replaced ring read meanwhile fails its generation check: a live-mode drop)
    RECHECK_S = 0.5

    def __init__(self):
        self._maps: dict[str, tuple[mmap.mmap, int, int, int]] = {}  # name -> (map, inode, slots, slot_bytes)
        self._checked: dict[str, float] = {}   # name -> when its file was last stat'ed (monotonic s)
        self._lock = threading.Lock()

    def _ring(self, name: str, recheck: bool = False) -> tuple[mmap.mmap, int, int, bool]:
        """(mapping, slots, slot bytes, whether it came from the cache without a check)."""
        if not isinstance(name, str) or not _NAME.match(name):
            raise MessageError("frame_ref", "ring", f"{name!r} is not a ring name")
        have = self._maps.get(name)
        now = time.monotonic()
        if have is not None and not recheck and now - self._checked.get(name, -1e9) < self.RECHECK_S:
            return have[0], have[2], have[3], True
        path = ring_path(name)
        try:
            st = os.stat(path)
        except OSError:
            raise MessageError("frame_ref", "ring", f"{path} does not exist on this host (frame rings do not "
                               "leave the host: use transport = \"jpeg\" or [bus] shm = false for another host)") from None
        if have is not None and have[1] == st.st_ino:
            self._checked[name] = now
            return have[0], have[2], have[3], False
        if have is not None:
            # not closed here: another thread may be copying out of it (unmapped once unused)
            del self._maps[name]
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError as exc:
            raise MessageError("frame_ref", "ring", f"cannot open {path}: {exc}") from None
        try:
            size = os.fstat(fd).st_size
            if size < _HEADER_BYTES:
                raise MessageError("frame_ref", "ring", f"{path}: {size} bytes, not a frame ring")
            mm = mmap.mmap(fd, size, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        magic, _, slots, slot_bytes = _FILE_HEADER.unpack_from(mm, 0)
        if magic != _MAGIC or slots < 1 or _file_bytes(slots, slot_bytes) != size:
            mm.close()
            raise MessageError("frame_ref", "ring", f"{path} is not a frame ring (bad header)")
        self._maps[name] = (mm, st.st_ino, slots, slot_bytes)
        self._checked[name] = now
        return mm, slots, slot_bytes, False

    def read(self, ref: dict) -> bytes:
        with self._lock:   # the lookup only: the copies of several threads run side by side
            mm, slots, slot_bytes, cached = self._ring(ref.get("ring"))
        try:
            return self._copy(mm, slots, slot_bytes, ref)
        except (MessageError, StaleFrame):
            if not cached:
                raise
        # the ring may have been replaced since it was last checked: check it, read again
        with self._lock:
            mm, slots, slot_bytes, _ = self._ring(ref.get("ring"), recheck=True)
        return self._copy(mm, slots, slot_bytes, ref)

    @staticmethod
    def _copy(mm, slots: int, slot_bytes: int, ref: dict) -> bytes:
        slot, gen, n = ref.get("slot"), ref.get("gen"), ref.get("nbytes")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (slot, gen, n)):
            raise MessageError("frame_ref", "", "slot, gen and nbytes must be integers")
        if not 0 <= slot < slots:
            raise MessageError("frame_ref", "slot", f"{slot} is not in 0..{slots - 1}")
        if not 0 < n <= slot_bytes:
            raise MessageError("frame_ref", "nbytes", f"{n} is not in 1..{slot_bytes}")
        if gen <= 0 or gen % 2:
            raise MessageError("frame_ref", "gen", f"{gen}: not a completed write")
        off = _slot_offset(slot, slot_bytes)
        g1, n1 = _SLOT_HEADER.unpack_from(mm, off)
        if g1 != gen or n1 != n:
            raise StaleFrame(f"ring {ref['ring']} slot {slot}: generation {g1}, the ref wants {gen}")
        start = off + _HEADER_BYTES
        data = mm[start:start + n]
        g2, _ = _SLOT_HEADER.unpack_from(mm, off)
        if g2 != gen:
            raise StaleFrame(f"ring {ref['ring']} slot {slot}: written over while being read")
        return data

    def close(self) -> None:
        with self._lock:
            for mm, *_ in self._maps.values():
                mm.close()
            self._maps.clear()
            self._checked.clear()


_READER: RingReader | None = None
_REF_PREFIX: bytes | None = None


def ref_prefix() -> bytes:
    """The first bytes of every encoded ``frame_ref`` message."""
    global _REF_PREFIX
    if _REF_PREFIX is None:
        import msgpack

        _REF_PREFIX = b"\x83\xa4type" + msgpack.packb("frame_ref")
    return _REF_PREFIX


def resolve(data: bytes) -> bytes:
    """``data`` itself, or for a ``frame_ref`` message the message it points to (copied out of
    its ring). Raises MessageError (bad ref) or StaleFrame (written over)."""
    if not data.startswith(ref_prefix()):
        return data
    from appliance.bus.codec import decode

    return reader().read(decode(data, "frame_ref"))


def reader() -> RingReader:
    """The process-wide :class:`RingReader`."""
    global _READER
    if _READER is None:
        _READER = RingReader()
    return _READER


def remove_rings(endpoint: str) -> int:
    """Delete the ring files of a bus endpoint (an appliance that stopped); returns how many.
    Readers that still map one keep their mapping until they drop it."""
    start = RING_PREFIX + ring_name(endpoint)
    n = 0
    try:
        entries = list(RING_DIR.iterdir())
    except OSError:
        return 0
    for p in entries:
        if p.name.startswith(start):
            try:
                p.unlink()
                n += 1
            except OSError:
                pass
    return n
