"""Telemetry logs in QGroundControl's .tlog format.

A .tlog is a flat sequence of records, each an 8-byte big-endian unsigned
count of microseconds since the Unix epoch followed by one raw MAVLink packet
(v1 or v2, exactly as it crossed the wire). pymavlink reads it with
``mavutil.mavlink_connection("file.tlog")`` and mavlogdump.py / MAVExplorer /
QGroundControl replay it.

Records are buffered and go to the file at least once a second of the log's own clock (the
stamps), so a process killed at any moment loses at most the last second; pymavlink reads a
tlog cut inside its last record up to the record before.
"""
from __future__ import annotations

import logging
import os
import struct
import threading

from common.errors import SflyError

log = logging.getLogger(__name__)

_TIMESTAMP = struct.Struct(">Q")
BUFFER_BYTES = 256 * 1024
FLUSH_US = 1_000_000           # the buffer goes to the file once this much of the log's time has passed


class TlogWriter:
    """Buffered .tlog writer; safe to share between a sender and a receiver thread."""

    def __init__(self, path: str | os.PathLike, *, buffer_bytes: int = BUFFER_BYTES) -> None:
        self.path = os.fspath(path)
        try:
            self._file = open(self.path, "wb", buffering=buffer_bytes)
        except OSError as exc:
            raise SflyError(f"cannot open tlog {self.path}: {exc.strerror or exc}") from None
        self._lock = threading.Lock()
        self.records = 0
        self._flushed_us: int | None = None
        log.info("logging MAVLink to %s", self.path)

    def write(self, t_us: int, packet: bytes) -> None:
        """Append one packet stamped t_us (microseconds since the Unix epoch)."""
        if not 0 <= t_us < 1 << 64:
            raise SflyError(f"tlog {self.path}: timestamp {t_us} us is outside 0..2^64-1")
        record = _TIMESTAMP.pack(t_us) + packet
        with self._lock:
            if self._file.closed:
                raise SflyError(f"tlog {self.path} is closed")
            self._file.write(record)
            self.records += 1
            if self._flushed_us is None or t_us - self._flushed_us >= FLUSH_US:   # the first at once
                self._file.flush()
                self._flushed_us = t_us

    def flush(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.flush()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
