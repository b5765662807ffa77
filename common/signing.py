"""MAVLink 2 message signing: configuration, verification with the spec's
timestamp rules, per-vehicle key storage, and key parsing.

Spec: https://mavlink.io/en/guide/message_signing.html. A signed frame has bit
0x01 of incompat_flags set and 13 more bytes after the CRC::

    link_id (1) | timestamp (6, little endian, 10 us units since 2015-01-01 GMT) | signature (6)
    signature = SHA-256(secret_key + header + payload + CRC + link_id + timestamp)[:6]

Outgoing frames are signed by pymavlink's own implementation (``MAVLink.signing``:
``secret_key``, ``link_id``, ``sign_outgoing``, ``timestamp``; ``_pack`` sets the
flag and ``sign_packet`` appends the block). ``SigningState`` *is* pymavlink's
``MAVLinkSigning`` object, with ``timestamp`` made a property that never falls
behind the wall clock, so ``ep.mav.xxx_send()`` signs correctly too.

Incoming frames are verified here, not by pymavlink's ``MAVLink.check_signature``,
because that one does not fit an endpoint that cuts its own frames:
  * it records the stream's timestamp *before* it checks the signature, so one
    forged frame with a far-future timestamp locks the real sender's stream out
    (the spec: "the link timestamp must never be updated with the timestamp from
    an incorrectly signed packet"); the C library checks the signature first;
  * every rejection is the same ``MAVError("Invalid signature")`` raised from
    ``decode``, which the endpoint's cutter would take for a corrupt frame
    (counted as a bad CRC); here each rejection is counted by its reason, and the
    frame is skipped whole (for a badly signed one the cutter looks for a frame
    starting inside its signature block: it may have been cut short there);
  * its local timestamp only follows sent and received frames, not the clock.

Rules kept (the spec's "Timestamp Handling" and "Accepting Signed Packets"):
  * the local timestamp is max(wall clock, last sent + 1, greatest accepted);
  * a signed frame is checked signature first, then timestamp, per stream
    (sysid, compid, link_id): a known stream must increase strictly; a new stream
    is accepted only if its timestamp is not more than one minute (6,000,000) behind
    the local timestamp; only a correctly signed, accepted frame updates a stream
    or the local timestamp;
  * unsigned frames (and MAVLink 1 frames, which cannot be signed) are accepted
    only for the message types in ``SigningConfig.accept_unsigned``; as in the C
    library and pymavlink, a badly signed frame of such a type is delivered too
    (as unsigned: ``msg.get_signed()`` is False) and counted in rx_bad_signature.

Which unsigned messages are accepted (``DEFAULT_ACCEPT_UNSIGNED``), and why:
  * RADIO_STATUS: the spec says always (telemetry radios inject it unsigned).
  * HEARTBEAT: a GCS that has no key yet must still be able to connect and be
    seen as connected; PX4's current mavlink_sign_control.cpp accepts unsigned
    HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE and COLLISION. A HEARTBEAT changes no
    vehicle state here. ADSB_VEHICLE / COLLISION are not accepted: this FCU does
    not consume them, and traffic reports would feed avoidance logic if it did.
  * COMMAND_ACK is *not* accepted (PX4 does not either): it completes a command
    transaction the vehicle started, so a spoofed one changes protocol state.
  * Discovery needs nothing else from the GCS: a GCS without the key reads the
    vehicle's signed frames (pymavlink, and the C library under MAVSDK and QGC,
    deliver signed frames unverified when no key is set), sees the vehicle in its
    HEARTBEATs, and learns
    that signing is required from the 0x01 flag on every frame. Read-only requests
    (PARAM_REQUEST_LIST, REQUEST_MESSAGE, MISSION_REQUEST_LIST) are *not*
    accepted unsigned: they change no state, but they would hand the vehicle's
    configuration to anyone and cost bandwidth; a keyless GCS sees them time out.
  * SETUP_SIGNING is never on the list: when signing is on it must be signed
    with the current key (autopilot/signing_service.py).
"""
from __future__ import annotations

import binascii
import hashlib
import hmac
import logging
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pymavlink.dialects.v20 import development as mavlink

from common.errors import SflyError
from common.files import atomic_write, fsync_dir

log = logging.getLogger(__name__)

KEY_LEN = 32
EPOCH_2015_UNIX_S = 1_420_070_400          # 2015-01-01 00:00:00 UTC
TICKS_PER_S = 100_000                      # timestamp unit: 10 us
NEW_STREAM_MAX_LAG = 6_000_000             # one minute in 10 us units
TIMESTAMP_MASK = (1 << 48) - 1
DEFAULT_ACCEPT_UNSIGNED = frozenset({"HEARTBEAT", "RADIO_STATUS"})
DEFAULT_STATE_ROOT = Path("~/.local/share/sfly-hil")

_MAGIC_V2 = mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SETUP_SIGNING_ID = mavlink.MAVLINK_MSG_ID_SETUP_SIGNING
_SETUP_SIGNING_CRC_EXTRA = mavlink.MAVLink_setup_signing_message.crc_extra
_SETUP_SIGNING_LEN = 42                    # uint64 timestamp, 2 x uint8 target, key[32]
_SETUP_SIGNING_KEY_AT = 10
_MSG_IDS = {cls.msgname: msgid for msgid, cls in mavlink.mavlink_map.items()}

# SigningState.check() verdicts: bit flags
DELIVER = 1                   # hand the message on
VERIFIED = 2                  # correctly signed, timestamp accepted
BAD_SIGNATURE = 4             # the signature did not verify: maybe no real frame (see check())
DROP = 0
ACCEPT_UNSIGNED = DELIVER
ACCEPT_SIGNED = DELIVER | VERIFIED


def signing_timestamp(unix_time_s: float) -> int:
    """The signing timestamp (10 us units since 2015-01-01 GMT) of a Unix time."""
    return max(0, int((unix_time_s - EPOCH_2015_UNIX_S) * TICKS_PER_S)) & TIMESTAMP_MASK


def fingerprint(key: bytes) -> str:
    """SHA-256 of the key, hex: identifies a key without revealing it."""
    return hashlib.sha256(key).hexdigest()


@dataclass(frozen=True)
class SigningConfig:
    """Signing on one link. ``accept_unsigned``: message names delivered even when
    unsigned, because they change no state (see the module docstring)."""

    secret_key: bytes = field(repr=False)
    link_id: int
    sign_outgoing: bool = True
    accept_unsigned: frozenset[str] = DEFAULT_ACCEPT_UNSIGNED
    accept_unsigned_ids: frozenset[int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        key = bytes(self.secret_key)
        if len(key) != KEY_LEN:
            raise SflyError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")
        if not 0 <= self.link_id <= 255:
            raise SflyError(f"signing link_id {self.link_id} is outside 0..255")
        names = frozenset(self.accept_unsigned)
        unknown = sorted(n for n in names if n not in _MSG_IDS)
        if unknown:
            raise SflyError(f"accept_unsigned: unknown MAVLink message {unknown[0]!r}")
        if "SETUP_SIGNING" in names:
            raise SflyError("accept_unsigned must not contain SETUP_SIGNING")
        object.__setattr__(self, "secret_key", key)
        object.__setattr__(self, "accept_unsigned", names)
        object.__setattr__(self, "accept_unsigned_ids", frozenset(_MSG_IDS[n] for n in names))

    def __repr__(self) -> str:
        return (f"SigningConfig(key sha256:{fingerprint(self.secret_key)[:16]}, link_id={self.link_id}, "
                f"sign_outgoing={self.sign_outgoing}, accept_unsigned={sorted(self.accept_unsigned)})")


class SigningCounters:
    """What verification dropped (and accepted), per endpoint, kept across key changes."""

    __slots__ = ("rx_signed", "rx_unsigned_accepted", "rx_unsigned_dropped", "rx_bad_signature", "rx_old_timestamp")

    def __init__(self) -> None:
        self.rx_signed = 0              # correctly signed, timestamp accepted
        self.rx_unsigned_accepted = 0   # unsigned (or badly signed) but of an accept_unsigned type
        self.rx_unsigned_dropped = 0    # unsigned, not of an accept_unsigned type: dropped
        self.rx_bad_signature = 0       # signature did not verify (dropped unless accept_unsigned)
        self.rx_old_timestamp = 0       # replayed / not increasing / new stream > 1 min old (likewise)

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}


class SigningState(mavlink.MAVLinkSigning):
    """pymavlink's signing state for one link (assign it to ``MAVLink.signing``)
    plus the verification of incoming frames. Not thread-safe beyond what the GIL
    gives: one reader thread, senders under the endpoint's lock."""

    def __init__(self, cfg: SigningConfig, *, initial_timestamp: int = 0,
                 unix_time_s: Callable[[], float] = time.time,
                 counters: SigningCounters | None = None) -> None:
        super().__init__()                     # sets self.timestamp = 0 through the property
        self.cfg = cfg
        self.secret_key = cfg.secret_key
        self.link_id = cfg.link_id
        self.sign_outgoing = cfg.sign_outgoing
        self.counters = counters if counters is not None else SigningCounters()
        self._clock = unix_time_s
        self._timestamp = int(initial_timestamp) & TIMESTAMP_MASK
        self._key = cfg.secret_key
        self._accept_ids = cfg.accept_unsigned_ids

    # pymavlink's sign_packet() reads ``timestamp`` and then does ``timestamp += 1``
    @property
    def timestamp(self) -> int:
        """The local timestamp: max(wall clock, last sent + 1, greatest accepted)."""
        now = signing_timestamp(self._clock())
        return now if now > self._timestamp else self._timestamp

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._timestamp = value

    def check(self, frame, msgid: int) -> int:
        """Verify one whole frame (CRC already checked): DROP, ACCEPT_UNSIGNED or
        ACCEPT_SIGNED, with BAD_SIGNATURE added when the signature did not verify.
        The CRC does not cover the signature block, so a frame cut short inside its
        signature passes its CRC with the next frame's first bytes as signature: the
        caller should look for the next frame inside a BAD_SIGNATURE frame's block."""
        c = self.counters
        if frame[0] != _MAGIC_V2 or not frame[2] & _SIGNED:
            if msgid in self._accept_ids:
                c.rx_unsigned_accepted += 1
                return ACCEPT_UNSIGNED
            c.rx_unsigned_dropped += 1
            return DROP
        if not hmac.compare_digest(hashlib.sha256(self._key + frame[:-6]).digest()[:6], bytes(frame[-6:])):
            c.rx_bad_signature += 1
            return self._unsigned_fallback(msgid) | BAD_SIGNATURE
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], frame[5], frame[6])          # link_id, sysid, compid (pymavlink's order)
        last = self.stream_timestamps.get(stream)
        if last is None:
            if ts + NEW_STREAM_MAX_LAG < self.timestamp:
                c.rx_old_timestamp += 1
                return self._unsigned_fallback(msgid)
        elif ts <= last:
            c.rx_old_timestamp += 1
            return self._unsigned_fallback(msgid)
        self.stream_timestamps[stream] = ts
        if ts > self._timestamp:
            self._timestamp = ts
        c.rx_signed += 1
        return ACCEPT_SIGNED

    def _unsigned_fallback(self, msgid: int) -> int:
        if msgid in self._accept_ids:
            self.counters.rx_unsigned_accepted += 1
            return ACCEPT_UNSIGNED
        return DROP


# --------------------------------------------------------------------------- logs

def frame_for_log(frame: bytes) -> bytes:
    """The frame as it may go into a .tlog (spec, "Logging"): a signed frame loses
    its signature block and flag, a SETUP_SIGNING has its key replaced by 32 0xFF
    bytes; the CRC is recomputed. Everything else is returned unchanged."""
    if frame[0] != _MAGIC_V2 or len(frame) < 12:
        return frame
    signed = frame[2] & _SIGNED
    setup = frame[7] == (_SETUP_SIGNING_ID & 0xFF) and frame[8] == _SETUP_SIGNING_ID >> 8 and frame[9] == 0
    if not (signed or setup):
        return frame
    n = frame[1]
    header = bytearray(frame[:10])
    payload = bytearray(frame[10:10 + n])
    if signed:
        header[2] &= ~_SIGNED & 0xFF
    if setup:
        payload = payload.ljust(_SETUP_SIGNING_LEN, b"\0")
        payload[_SETUP_SIGNING_KEY_AT:_SETUP_SIGNING_KEY_AT + KEY_LEN] = b"\xff" * KEY_LEN
        header[1] = len(payload)
        crc_extra = _SETUP_SIGNING_CRC_EXTRA
    else:
        cls = mavlink.mavlink_map.get(header[7] | header[8] << 8 | header[9] << 16)
        if cls is None:                  # its CRC cannot be redone; the endpoint never logs such frames
            return frame
        crc_extra = cls.crc_extra
    crc = mavlink.x25crc(bytes(header[1:]) + bytes(payload) + bytes([crc_extra])).crc
    return bytes(header) + bytes(payload) + crc.to_bytes(2, "little")


# --------------------------------------------------------------------------- keys

def parse_hex_key(text: str) -> bytes:
    """A key written as 64 hex characters (surrounding whitespace ignored)."""
    s = text.strip()
    if len(s) != 2 * KEY_LEN:
        raise SflyError(f"signing key must be {2 * KEY_LEN} hex characters ({KEY_LEN} bytes), got {len(s)}")
    bad = next((i for i, ch in enumerate(s) if ch not in "0123456789abcdefABCDEF"), None)
    if bad is not None:
        raise SflyError(f"signing key is not hexadecimal (character {bad + 1} of {len(s)})")
    return binascii.unhexlify(s)


def passphrase_to_key(passphrase: str) -> bytes:
    """The key MAVProxy derives in ``signing setup PASSPHRASE`` / ``signing key PASSPHRASE``:
    SHA-256 of the passphrase encoded as ASCII (MAVProxy fails on non-ASCII text)."""
    if not passphrase:
        raise SflyError("signing passphrase is empty")
    try:
        raw = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise SflyError("signing passphrase must be ASCII (MAVProxy hashes it as ASCII)") from None
    return hashlib.sha256(raw).digest()


def check_sysid(sysid: int) -> int:
    if not 1 <= sysid <= 255:
        raise SflyError(f"MAVLink sysid {sysid} is outside 1..255")
    return sysid


class KeyStore:
    """Per-vehicle secret keys: ``<root>/vehicle<N>/signing.key`` holding 64 hex
    characters and a newline, mode 0600 in a 0700 folder, replaced atomically."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = Path(root if root is not None else DEFAULT_STATE_ROOT).expanduser()

    def path_for(self, sysid: int) -> Path:
        return self.root / f"vehicle{check_sysid(sysid)}" / "signing.key"

    def load(self, sysid: int) -> bytes | None:
        path = self.path_for(sysid)
        try:
            with open(path, "rb") as f:
                mode = os.fstat(f.fileno()).st_mode
                data = f.read(4 * KEY_LEN)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise SflyError(f"cannot read signing key {path}: {exc.strerror or exc}") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            log.warning("signing key %s is accessible by other users (mode %o); chmod 600 it",
                        path, stat.S_IMODE(mode))
        try:
            return parse_hex_key(data.decode("ascii"))
        except (UnicodeDecodeError, SflyError):
            raise SflyError(f"signing key file {path} is malformed "
                            f"(expected {2 * KEY_LEN} hex characters)") from None

    def save(self, sysid: int, key: bytes) -> Path:
        key = bytes(key)
        if len(key) != KEY_LEN:
            raise SflyError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")
        path = self.path_for(sysid)
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise SflyError(f"cannot write signing key {path}: {exc.strerror or exc}") from None
        try:
            atomic_write(path, key.hex().encode("ascii") + b"\n", mode=0o600)       # never readable by others
        except SflyError as exc:
            raise SflyError(f"signing key: {exc}") from None
        return path

    def generate(self, sysid: int) -> bytes:
        key = os.urandom(KEY_LEN)
        self.save(sysid, key)
        return key

    def clear(self, sysid: int) -> bool:
        """Remove the vehicle's key; False if it had none."""
        path = self.path_for(sysid)
        try:
            path.unlink()
        except FileNotFoundError:
            return False
        except OSError as exc:
            raise SflyError(f"cannot remove signing key {path}: {exc.strerror or exc}") from None
        fsync_dir(path.parent)
        return True


