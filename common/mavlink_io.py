"""MAVLink 2 endpoint over a byte Link.

Encoding uses pymavlink's generated ``development`` dialect (common + standard
+ in-development messages). Decoding uses that dialect's ``MAVLink.decode`` on
frames this module cuts out of the byte stream itself, because pymavlink's own
stream parser resynchronises badly: after a truncated frame it consumes the
following good frame as the truncated one's tail and loses it. Here a frame
that fails its CRC (or cannot be decoded) gives up only its first byte and the
scan restarts right after that byte, so the next good frame is always found.

MAVLink 2 signing (common/signing.py) is off until enable_signing(cfg): then
outgoing frames are signed by pymavlink (its MAVLink.signing is our
SigningState), and incoming frames that pass their CRC are verified here before
they are returned. Unsigned frames of types outside cfg.accept_unsigned and
replayed / too old ones are dropped and counted; they are real frames, skipped
whole. A frame whose signature does not verify is counted and dropped (unless
its type is accepted unsigned).
A verified message has get_signed() True and get_link_id() set. A SETUP_SIGNING
ends a receive() batch, so the frames behind it are verified with the key it may
set. Without signing, signed frames are delivered unverified, as pymavlink and
the C library do without a key. The tlog never gets signature blocks or
SETUP_SIGNING keys (signing.frame_for_log).

The CRC does not cover a signed frame's signature block, so a frame cut short
inside that block passes its CRC with the next frame's first bytes as its
signature (and verifies, if the bytes it lost are the ones the next frame begins
with): unless a whole frame follows right after a signed frame, signing on or
off, the scan resumes at the first magic byte inside its signature block.

Counters:
    rx_messages       good messages returned by receive()
    rx_bad_crc        candidate frames rejected: bad CRC, unknown message id
                      (its CRC cannot be checked), bad signature, undecodable
    rx_garbage_bytes  bytes skipped while looking for a magic byte, not
                      counting the bytes of frames already counted as bad
    tx_messages       messages handed to the link
  and, once signing has been enabled (kept when it is disabled again):
    rx_signed, rx_unsigned_accepted, rx_unsigned_dropped, rx_bad_signature,
    rx_old_timestamp  (see signing.SigningCounters)
"""
from __future__ import annotations

import logging
import re
import threading
import time
from typing import Callable

from pymavlink.dialects.v20 import development as mavlink

from common import mavcodec
from common.errors import SflyError
from common.links import Link
from common.signing import DELIVER, VERIFIED, SigningConfig, SigningCounters, SigningState, frame_for_log
from common.tlog import TlogWriter

log = logging.getLogger(__name__)

MAGIC_V2 = mavlink.PROTOCOL_MARKER_V2   # 0xFD
MAGIC_V1 = mavlink.PROTOCOL_MARKER_V1   # 0xFE
_MAGIC = re.compile(b"[\xfd\xfe]")
_MAGICS = (MAGIC_V2, MAGIC_V1)
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_V2_OVERHEAD = mavlink.HEADER_LEN_V2 + 2     # 10-byte header + CRC
_V1_OVERHEAD = mavlink.HEADER_LEN_V1 + 2     # 6-byte header + CRC
_NOT_YET = 0                                 # _frame_size: the header is not all there yet
_NOISE = -1                                  # _frame_size: no such frame, the magic byte was noise
_SETUP_SIGNING = mavlink.MAVLINK_MSG_ID_SETUP_SIGNING


def _frame_size(buf: bytearray, k: int) -> int:
    """Length of the frame whose magic byte is buf[k], from its header; _NOT_YET or _NOISE."""
    n = len(buf) - k
    if buf[k] == MAGIC_V2:
        if n < 3:
            return _NOT_YET
        flags = buf[k + 2]
        if flags & ~_SIGNED:
            return _NOISE
        return buf[k + 1] + _V2_OVERHEAD + (_SIGNATURE_LEN if flags & _SIGNED else 0)
    if n < 2:
        return _NOT_YET
    return buf[k + 1] + _V1_OVERHEAD


_fastcrc_checked = False


def check_fastcrc() -> None:
    """Raise SflyError unless pymavlink computes its CRC with fastcrc."""
    from pymavlink.generator import mavcrc

    slow = (getattr(mavcrc, "mcrf4xx", None) is None
            or "slow" in getattr(mavcrc.x25crc, "__name__", "slow")
            or ("mcrf4xx" in vars(mavlink) and mavlink.mcrf4xx is None)
            or "slow" in getattr(mavlink.x25crc, "__name__", "slow"))
    if slow:
        raise SflyError("pymavlink is running without fastcrc (3-5x slower): pip install fastcrc")


class _LinkWriter:
    """The 'file' pymavlink's MAVLink.send() writes packed packets to."""

    def __init__(self, endpoint: "MavEndpoint") -> None:
        self._endpoint = endpoint

    def write(self, packet: bytes) -> None:
        self._endpoint._write_packet(packet)


class MavEndpoint:
    """A MAVLink system/component speaking over one Link.

    ``ep.send(ep.mav.heartbeat_encode(...))`` packs with this endpoint's
    sysid/compid and sequence number; ``ep.mav.heartbeat_send(...)`` works too.
    receive() never raises on bad input: garbage, truncated frames and bad
    CRCs are skipped and counted. Both directions go to the tlog, if given,
    stamped with clock_us() (default: wall clock, microseconds since epoch).
    Each received message also gets ``_timestamp`` in seconds, as mavutil does.
    """

    def __init__(self, link: Link, *, sysid: int, compid: int,
                 tlog: TlogWriter | None = None,
                 clock_us: Callable[[], int] | None = None, tlog_received: bool = True) -> None:
        global _fastcrc_checked
        if not _fastcrc_checked:
            check_fastcrc()
            _fastcrc_checked = True
        if not 1 <= sysid <= 255:
            raise SflyError(f"MAVLink sysid {sysid} is outside 1..255")
        if not 0 <= compid <= 255:
            raise SflyError(f"MAVLink compid {compid} is outside 0..255")
        self.link = link
        self.tlog = tlog
        self.tlog_received = tlog_received     # False: only what it sends (another endpoint logs the link's input)
        self.clock_us = clock_us or _wall_clock_us
        self.mav = mavlink.MAVLink(_LinkWriter(self), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        # decoding never verifies signatures itself (that is SigningState.check's job),
        # so it uses a MAVLink object whose .signing stays pymavlink's keyless default
        self._decoder = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._signing: SigningState | None = None
        self._signing_counters: SigningCounters | None = None
        self._rx_pending = False     # rxbuf holds unparsed frames (a batch ended at a SETUP_SIGNING)
        self._rxbuf = bytearray()
        self._bad_until = 0          # rxbuf index up to which skipped bytes belong to a bad frame
        self._sig_until = 0          # rxbuf index up to which bytes are a badly signed frame's signature block
        self._tx_lock = threading.Lock()
        self.rx_messages = 0
        self.rx_bad_crc = 0
        self.rx_garbage_bytes = 0
        self.tx_messages = 0

    @property
    def sysid(self) -> int:
        return self.mav.srcSystem

    @property
    def compid(self) -> int:
        return self.mav.srcComponent

    # ------------------------------------------------------------------ signing
    @property
    def signing(self) -> SigningState | None:
        """The link's signing state (config, local timestamp, streams, counters), or None."""
        return self._signing

    def enable_signing(self, cfg: SigningConfig | None, *, initial_timestamp: int = 0,
                       unix_time_s: Callable[[], float] = time.time) -> None:
        """Sign outgoing and verify incoming frames with cfg; None turns signing off.
        A new key starts new streams; the local timestamp never goes back
        (max of the previous one, initial_timestamp and the wall clock)."""
        with self._tx_lock:
            old = self._signing
            if cfg is None:
                self._signing = None
                self.mav.signing = mavlink.MAVLinkSigning()
                return
            if self._signing_counters is None:
                self._signing_counters = SigningCounters()
            start = max(int(initial_timestamp), old.timestamp if old is not None else 0)
            state = SigningState(cfg, initial_timestamp=start, unix_time_s=unix_time_s,
                                 counters=self._signing_counters)
            self._signing = state
            self.mav.signing = state

    # ------------------------------------------------------------------ send
    def send(self, msg: mavlink.MAVLink_message) -> None:
        """Pack msg (sequence number, sysid, compid, CRC) and write it to the link."""
        with self._tx_lock:
            mav = self.mav
            packet = mavcodec.pack(mav, msg)          # pymavlink's bytes, faster; None: pymavlink packs
            if packet is None:
                mav.send(msg)
                return
            self._sent(packet)

    def send_args(self, cls, *args) -> None:
        """send(cls(*args)), the same bytes, without making the message object when the frame
        is the plain case (common.mavcodec.pack_args): the messages of every HIL exchange."""
        with self._tx_lock:
            mav = self.mav
            packet = mavcodec.pack_args(mav, cls, args)
            if packet is None:
                mav.send(cls(*args))
                return
            self._sent(packet)

    def _sent(self, packet: bytes) -> None:
        """Write a packed frame and count it as MAVLink.send does."""
        mav = self.mav
        self._write_packet(packet)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(packet)

    def _write_packet(self, packet: bytes) -> None:
        self.link.write(packet)
        self.tx_messages += 1
        if self.tlog is not None:
            self.tlog.write(self.clock_us(), frame_for_log(packet))

    # ------------------------------------------------------------------ receive
    def receive(self) -> list[mavlink.MAVLink_message]:
        """Everything that has arrived, decoded; [] if nothing. Never blocks."""
        data = self.link.read()
        if data:
            self._rxbuf += data
        elif not self._rx_pending:
            return []
        msgs = self._parse()
        if msgs:
            t_us = self.clock_us()
            t_s = t_us * 1e-6
            for m in msgs:
                m._timestamp = t_s
            if self.tlog is not None and self.tlog_received:
                for m in msgs:
                    self.tlog.write(t_us, frame_for_log(m.get_msgbuf()))
            self.rx_messages += len(msgs)
        return msgs

    def wait(self, timeout_s: float) -> bool:
        """Block until the link has data (True) or timeout_s passes (False)."""
        if self._rx_pending:
            return True
        return self.link.wait_readable(timeout_s)

    def _parse(self) -> list[mavlink.MAVLink_message]:
        buf = self._rxbuf
        n = len(buf)
        pos = 0
        bad_until = self._bad_until
        sig_until = self._sig_until
        garbage = 0
        bad = 0
        out = []
        decode = self._decoder.decode
        fast_decode = mavcodec.decode
        signing = self._signing
        search = _MAGIC.search
        self._rx_pending = False
        while pos < n:
            if buf[pos] in _MAGICS:                        # (the usual case: a frame right where the last ended)
                start = pos
            else:
                found = search(buf, pos)
                start = found.start() if found is not None else n
                garbage += max(0, start - max(pos, bad_until))     # skip to the magic byte
                pos = start
                if found is None:
                    break
            size = _frame_size(buf, start)
            if size == _NOT_YET:
                break
            if size == _NOISE:
                if start >= bad_until:
                    garbage += 1
                pos = start + 1
                continue
            if n - start < size:
                if start < sig_until:
                    # a start found inside a signed frame's signature block (see below), not complete
                    # yet: if a whole frame begins after it (inside that block or where the frame
                    # ended), the start was a byte of the signature, and waiting would hold that
                    # whole frame back
                    nxt = self._whole_frame_after(buf, start + 1, sig_until)
                    if nxt is not None:
                        garbage += max(0, nxt - max(start, bad_until))
                        pos = nxt
                        continue
                break                                      # wait for the rest
            frame = buf[start:start + size]
            try:
                msg = fast_decode(frame)                   # None: not the plain case, pymavlink decodes
                if msg is None:
                    msg = decode(frame)
            except Exception as exc:                       # MAVError, struct.error, ...
                msg, why = None, exc
            else:
                why = None
                if isinstance(msg, (mavlink.MAVLink_unknown, mavlink.MAVLink_bad_data)):
                    msgid = frame[7] | frame[8] << 8 | frame[9] << 16 if frame[0] == MAGIC_V2 else frame[5]
                    msg, why = None, f"unknown message id {msgid}"
            if msg is None:
                bad += 1
                log.debug("%s: dropped frame: %s", self.link.url, why)
                bad_until = max(bad_until, start + size)
                pos = start + 1                            # resync right after the magic byte
                continue
            pos = start + size
            msgid = msg._header.msgId
            if frame[0] == MAGIC_V2 and frame[2] & _SIGNED and not (
                    pos < n and buf[pos] in _MAGICS and self._whole_frame_at(buf, pos)):
                # a signed frame and no whole frame after it: it may have been cut short inside its
                # signature block, which the CRC does not cover (and still verify, if the bytes it
                # lost are the ones the next frame begins with), so the next frame may begin there
                inside = search(buf, pos - _SIGNATURE_LEN, pos)
                if inside is not None:
                    bad_until = max(bad_until, pos)
                    sig_until = max(sig_until, pos)
                    pos = inside.start()
            if signing is not None:
                verdict = signing.check(frame, msgid)
                if not verdict & DELIVER:                  # counted by its reason in the SigningCounters
                    log.debug("%s: dropped %s: unsigned, badly signed or old", self.link.url, msg.get_type())
                    continue
                if verdict & VERIFIED:
                    msg._signed = True
                    msg._link_id = frame[-13]
            out.append(msg)
            if msgid == _SETUP_SIGNING and pos < n:        # parse the rest after it has been handled
                self._rx_pending = True
                break
        if pos:
            del buf[:pos]
        self._bad_until = max(0, bad_until - pos)
        self._sig_until = max(0, sig_until - pos)
        self.rx_garbage_bytes += garbage
        self.rx_bad_crc += bad
        return out

    def _whole_frame_after(self, buf: bytearray, lo: int, until: int) -> int | None:
        """Where the first whole frame begins among the magic bytes of buf[lo:] up to `until`
        and the first one after it; None if none does."""
        found = _MAGIC.search(buf, lo)
        while found is not None:
            k = found.start()
            if self._whole_frame_at(buf, k):
                return k
            if k >= until:
                return None
            found = _MAGIC.search(buf, k + 1)
        return None

    def _whole_frame_at(self, buf: bytearray, k: int) -> bool:
        """Whether a complete frame whose CRC checks begins at buf[k]."""
        size = _frame_size(buf, k)
        if size in (_NOT_YET, _NOISE) or len(buf) - k < size:
            return False
        return mavcodec.crc_ok(buf[k:k + size])

    # ------------------------------------------------------------------ misc
    def stats(self) -> dict[str, int | str]:
        return {
            "url": self.link.url,
            "rx_messages": self.rx_messages,
            "rx_bad_crc": self.rx_bad_crc,
            "rx_garbage_bytes": self.rx_garbage_bytes,
            "tx_messages": self.tx_messages,
            "rx_bytes": self.link.rx_bytes,
            "tx_bytes": self.link.tx_bytes,
            "tx_dropped_bytes": self.link.tx_dropped_bytes,
            **(self._signing_counters.as_dict() if self._signing_counters is not None else {}),
        }

    def close(self) -> None:
        """Close the link. The tlog belongs to whoever opened it."""
        self.link.close()

    def __enter__(self) -> "MavEndpoint":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<MavEndpoint {self.sysid}/{self.compid} on {self.link.url!r}>"


def _wall_clock_us() -> int:
    return time.time_ns() // 1000
