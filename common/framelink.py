"""Camera frames between nodes: a small header plus the pixels, over a byte stream.

Contract 4 says nodes exchange bytes; frames are too large for MAVLink, so they have
their own framing, used unchanged in-process (a memory link) and across processes (TCP):

    offset  size  field
    0       4     magic b"SFRM"
    4       1     version (1)
    5       1     encoding: 0 = mono8, 1 = depth float32 (metres)
    6       2     camera id (index in the airframe's camera list)
    8       8     simulation time of the exposure mid-point, ns (uint64)
    16      2     width, px
    18      2     height, px
    20      4     payload length, bytes (= width * height * bytes per pixel)
    24      4     CRC32 of header bytes 0..23 and the payload
    28      ...   payload, row-major

All little-endian. The sender never blocks the lockstep loop: frames wait in a
bounded queue and, when the reader is slow, the oldest are dropped and counted.
The receiver resynchronises on the magic after garbage and counts what it skips.
"""
from __future__ import annotations

import logging
import struct
import threading
import zlib
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.errors import SflyError
from common.links import Link

log = logging.getLogger(__name__)

MAGIC = b"SFRM"
VERSION = 1
MONO8, DEPTH32F = 0, 1
_HEADER = struct.Struct("<4sBBHQHHI")
_CRC = struct.Struct("<I")
HEADER_BYTES = _HEADER.size + _CRC.size
_BYTES_PER_PX = {MONO8: 1, DEPTH32F: 4}
_DTYPE = {MONO8: np.uint8, DEPTH32F: np.float32}
MAX_PIXELS = 4096 * 4096


def skip_to_magic(buf: bytearray, magic: bytes) -> tuple[int, bool]:
    """Drop the bytes of a receive buffer before the next `magic`, keeping a tail that may be the
    start of one cut by the read: (bytes dropped, whether `buf` now starts with the magic). The
    resynchronisation of every framed stream here (camera frames, the ground link)."""
    i = buf.find(magic)
    if i < 0:
        n = max(0, len(buf) - (len(magic) - 1))
        del buf[:n]
        return n, False
    del buf[:i]
    return i, True


class FrameLinkError(SflyError):
    """A frame that cannot be sent (wrong type or size)."""


@dataclass(frozen=True)
class WireFrame:
    t_ns: int
    camera_id: int
    encoding: int
    data: np.ndarray            # (height, width) uint8 or float32


def encode(frame: WireFrame) -> bytes:
    enc = frame.encoding
    if enc not in _DTYPE:
        raise FrameLinkError(f"frame encoding {enc} unknown (0 mono8, 1 depth32f)")
    a = np.ascontiguousarray(frame.data, dtype=_DTYPE[enc])
    if a.ndim != 2 or a.size > MAX_PIXELS:
        raise FrameLinkError(f"frame of shape {a.shape}: expected a 2-D image of at most {MAX_PIXELS} px")
    h, w = a.shape
    payload = a.tobytes()
    head = _HEADER.pack(MAGIC, VERSION, enc, frame.camera_id, frame.t_ns, w, h, len(payload))
    crc = zlib.crc32(payload, zlib.crc32(head))
    return head + _CRC.pack(crc) + payload


class FrameSender:
    """Queues frames and writes them to a link without blocking; drops the oldest when full.
    Thread-safe: a free-running bridge sends from its render thread and flushes from its loop."""

    def __init__(self, link: Link, max_queued: int = 4, frame_bytes_hint: int = 752 * 480 * 4, *,
                 lossless: bool = False):
        self.link = link
        if hasattr(link, "tx_queue_max_bytes"):           # a stream link: let it hold a frame or two in flight
            link.tx_queue_max_bytes = max(link.tx_queue_max_bytes, 2 * (frame_bytes_hint + HEADER_BYTES))
        self._queue: deque[bytes] = deque()
        # lossless: a companion in lockstep reads every frame before the simulation moves on, so the
        # queue is bounded by the lockstep; frames are dropped only once its reader has gone
        self.lossless = lossless
        self._max = max_queued
        self._partial = b""
        self.sent = 0
        self.dropped = 0
        self._lock = threading.RLock()

    def send(self, frame: WireFrame) -> None:
        data = encode(frame)
        with self._lock:
            if len(self._queue) >= self._max and not self.lossless:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(data)
            self.flush()
        if self.lossless:
            self._drain()

    def _drain(self) -> None:
        """Lossless: block until every queued frame is out (the reader drains the link whenever it
        waits), or its reader has gone."""
        import select
        while True:
            self.flush()
            if not self._queue and (not hasattr(self.link, "flush_pending") or self.link.flush_pending()):
                return
            if not self.link.connected:
                self.flush()                                # counts what is lost once the reader has gone
                if not self.link.connected:
                    return
            fd = self.link.fileno()
            if fd is None:
                return
            try:
                select.select([], [fd], [], 0.05)
            except (OSError, ValueError):
                return

    def flush(self) -> None:
        """Hand whole frames to the link while it takes them; links buffer and count their own drops."""
        with self._lock:
            self._flush()

    def _flush(self) -> None:
        if self.lossless and not self.link.connected:
            if self.link.peer_left:                        # the reader has gone: nobody to keep them for
                self.dropped += len(self._queue)
                self._queue.clear()
            return                                         # (not yet come: the frames wait for it)
        if hasattr(self.link, "flush_pending") and not self.link.flush_pending():
            return                                         # the previous frame is still going out
        while self._queue:
            before = self.link.tx_dropped_bytes
            data = self._queue.popleft()
            self.link.write(data)
            if self.link.tx_dropped_bytes > before:      # the link was full: the frame is lost, counted
                self.dropped += 1
                break
            self.sent += 1
            if self.lossless and hasattr(self.link, "flush_pending") and not self.link.flush_pending():
                break                                      # the next waits until this one is out

    @property
    def queued(self) -> int:
        return len(self._queue)


class FrameReceiver:
    """Cuts frames out of the byte stream; garbage, bad CRCs and impossible sizes are skipped and counted."""

    def __init__(self, link: Link, max_buffer_bytes: int = 64 * 1024 * 1024):
        self.link = link
        self._buf = bytearray()
        self._max = max_buffer_bytes
        self.received = 0
        self.bad_frames = 0
        self.garbage_bytes = 0

    def receive(self) -> list[WireFrame]:
        data = self.link.read()
        if data:
            self._buf += data
        out = []
        buf = self._buf
        while True:
            skipped, found = skip_to_magic(buf, MAGIC)
            self.garbage_bytes += skipped
            if not found:
                break
            if len(buf) < HEADER_BYTES:
                break
            magic, version, enc, cam, t_ns, w, h, n = _HEADER.unpack_from(buf, 0)
            if version != VERSION or enc not in _BYTES_PER_PX or n != w * h * _BYTES_PER_PX[enc] or w * h > MAX_PIXELS:
                self.bad_frames += 1
                del buf[:1]                                 # not a frame start: resynchronise after it
                continue
            if len(buf) < HEADER_BYTES + n:
                if len(buf) > self._max:
                    self.bad_frames += 1
                    del buf[:1]
                    continue
                break
            (crc,) = _CRC.unpack_from(buf, _HEADER.size)
            payload = bytes(buf[HEADER_BYTES:HEADER_BYTES + n])
            if zlib.crc32(payload, zlib.crc32(bytes(buf[:_HEADER.size]))) != crc:
                self.bad_frames += 1
                del buf[:1]
                continue
            del buf[:HEADER_BYTES + n]
            img = np.frombuffer(payload, dtype=_DTYPE[enc]).reshape(h, w)
            out.append(WireFrame(t_ns, cam, enc, img))
            self.received += 1
        return out
