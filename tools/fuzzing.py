"""Fuzzing the parsers of outside bytes (issue 21): inputs made from valid ones by mutation, and
one check per parser of what must hold for every input.

Each check takes a `random.Random` and how many inputs to run: tests/test_fuzz.py passes
hypothesis' `st.randoms()` (every draw a choice hypothesis can shrink, the run derandomised; the
vehicle link, at its volume, a Random seeded by hypothesis), tools/bench/fuzz.py a seeded Random,
for long runs. A check returns a Tally (inputs run, inputs
refused or counted, the parser's counters, the slowest call); a property that does not hold
raises PropertyFailed; an exception a parser lets out (anything but its documented error)
propagates as it is, with its traceback.

The properties. Every call returns within CALL_LIMIT_S and grows the process's peak memory by
less than MEMORY_LIMIT_MB; every error a parser raises is its own (an SflyError) in one line.

- Streams: MAVLink (`MavEndpoint.receive` over a memory link, signing off and on), the frame link
  (`FrameReceiver`) and the ground link (`groundstation.link.Parser`), fed intact, damaged,
  replayed and garbage frames cut into chunks of any size. Out come exactly the intact frames (with
  signing: those correctly signed with a fresh timestamp, and the types accepted unsigned), in
  order; the receive buffer never holds more than one incomplete frame (the frame link: its
  max_buffer_bytes); a stream that left every counter at zero lost no byte; one that held anything
  but intact frames left a count.
- Ground-link payloads (Hello, PoseUpdate, ImageFrame, Plan, KeyframeRecord): a value or LinkError /
  KeyframeError; a decoded HELLO is usable (its cameras build, its vehicle name is a plain folder
  name); a keyframe record allocates at most a few times its own size while it is read.
- Files (scenario TOML, EuRoC folders, QGroundControl .params, the persisted parameter JSON,
  .plan / .waypoints / .csv references): a value or the loader's SflyError. The parameter store
  never raises and holds only values within their ranges; rows read from a .params file are
  well-typed; a reference that loads becomes a trajectory or a TrajectoryError.
- The vehicle link: an Fcu fed fuzzed frames on a GCS link ends in the same state (armed, mode,
  parameters, missions, signing key) as a second Fcu fed only the messages that were well-formed,
  addressed to vehicle 1 (or broadcast) and, with signing on, correctly signed with a fresh
  timestamp, judged independently of the endpoint (pymavlink's decoder, the signature recomputed).
  Both vehicles' protocol clocks are frozen, so neither times out a transaction the other keeps.
"""
from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import re
import resource
import shutil
import struct
import time
import tracemalloc
import zipfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from random import Random

import numpy as np
from pymavlink.dialects.v20 import development as mavlink

from common.errors import SflyError

CALL_LIMIT_S = 5.0           # any one call: the slowest seen, 0.8 s on a loaded core, is PyYAML reaching its recursion limit
MEMORY_LIMIT_MB = 256        # growth of the process's peak RSS in one call (a 4 MiB payload may take a few times that)
KEY = bytes(range(1, 33))    # the vehicle's signing key
WRONG_KEY = bytes(range(101, 133))
T0_UNIX_S = 1_700_000_000.0  # every signing clock, so signatures and timestamps repeat
SYSID, COMPID = 1, 1         # the vehicle
GCS_SYSID, GCS_COMPID = 255, 190
MAVLINK_MAX_FRAME = 255 + 12 + 13
_EXTREMES = (0x00, 0x01, 0x7F, 0x80, 0xFD, 0xFE, 0xFF)


class PropertyFailed(AssertionError):
    """A property of a parser does not hold for an input; the message says which and how."""


@dataclass
class Tally:
    """What a check ran: inputs (frames of a stream, payloads, files), how many were refused (an
    error raised, or a frame counted and dropped), the parser's counters summed, the slowest call."""
    name: str
    inputs: int = 0
    refused: int = 0
    counters: dict[str, int] = field(default_factory=dict)
    worst_call_s: float = 0.0

    def count(self, counts: dict[str, int]) -> None:
        for k, v in counts.items():
            self.counters[k] = self.counters.get(k, 0) + int(v)

    def merge(self, other: Tally) -> None:
        self.inputs += other.inputs
        self.refused += other.refused
        self.count(other.counters)
        self.worst_call_s = max(self.worst_call_s, other.worst_call_s)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0        # KiB -> MiB (Linux)


def call(tally: Tally, what: str, fn: Callable, *args, refuse: tuple[type[BaseException], ...] = ()):
    """fn(*args), timed and its memory watched: its value, or None when it raised one of `refuse`
    with a one-line message (counted as refused). Any other exception propagates."""
    rss0, t0 = _peak_rss_mb(), time.perf_counter()
    try:
        out = fn(*args)
    except refuse as exc:
        one_line(exc, what)
        tally.refused += 1
        out = None
    dt = time.perf_counter() - t0
    tally.worst_call_s = max(tally.worst_call_s, dt)
    if dt > CALL_LIMIT_S:
        raise PropertyFailed(f"{what}: one call took {dt:.2f} s (limit {CALL_LIMIT_S} s)")
    grew = _peak_rss_mb() - rss0
    if grew > MEMORY_LIMIT_MB:
        raise PropertyFailed(f"{what}: one call grew the peak memory by {grew:.0f} MB")
    return out


def one_line(exc: BaseException, what: str) -> None:
    msg = str(exc)
    if not msg or "\n" in msg or "\r" in msg:
        raise PropertyFailed(f"{what}: {type(exc).__name__} without a one-line message: {msg[:300]!r}")


# ----------------------------------------------------------------------------------------- mutation

def mutate(rng: Random, data: bytes) -> bytes:
    """`data` after one to three edits: a bit flipped, a byte set to an extreme, a cut, bytes
    inserted, a span deleted or repeated, a 1/2/4/8-byte field set to an extreme integer. Never
    `data` itself."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        if not b:
            b += rng.randbytes(rng.randint(1, 8))
            continue
        i = rng.randrange(len(b))
        kind = rng.randrange(7)
        if kind == 0:
            b[i] ^= 1 << rng.randrange(8)
        elif kind == 1:
            b[i] = rng.choice(_EXTREMES)
        elif kind == 2:
            del b[i:]
        elif kind == 3:
            b[i:i] = rng.randbytes(rng.randint(1, 8))
        elif kind == 4:
            del b[i:i + rng.randint(1, 16)]
        elif kind == 5:
            b[i:i] = b[i:i + rng.randint(1, 32)]
        else:
            w = rng.choice((1, 2, 4, 8))
            v = rng.choice((0, 1, (1 << 8 * w) - 1, 1 << (8 * w - 1), (1 << (8 * w - 1)) - 1))
            b[i:i + w] = v.to_bytes(w, "little")
    if b == data:
        b = bytearray(data[:-1]) if data else bytearray(b"\x00")
    return bytes(b)


def garbage(rng: Random, magic: bytes) -> bytes:
    """Random bytes, half the time with a magic (or the start of one) among them."""
    g = bytearray(rng.randbytes(rng.randint(1, 48)))
    if rng.random() < 0.5:
        i = rng.randrange(len(g) + 1)
        g[i:i] = magic[:rng.randint(1, len(magic))]
    return bytes(g)


def chunks(rng: Random, data: bytes, max_len: int) -> Iterator[bytes]:
    """`data` cut into pieces: often a few bytes, often up to max_len."""
    pos = 0
    while pos < len(data):
        n = rng.randint(1, 8) if rng.random() < 0.3 else rng.randint(1, max_len)
        yield data[pos:pos + n]
        pos += n


@dataclass(frozen=True)
class Unit:
    """One piece of a fuzzed stream and the frame it was made from (None: garbage, or a frame to be refused whole)."""
    data: bytes
    original: bytes | None = None


def frames_in(units: list[Unit], stream: bytes, covered: Callable[[bytes], int] = len) -> list[bytes]:
    """The frames a parser must cut out of `stream` (the units' data, and what follows them): each
    unit's original wherever its first covered(original) bytes (what its checksum covers) stand
    whole over the unit. An edit outside them leaves the frame whole, a cut may be made good by the
    bytes around it, and MAVLink's signature block is not covered. Where a cut was made good by the
    next frame's first bytes, the two overlap and only the first can be cut, unless the overlap lies
    in what the checksum does not cover (the parser looks for a frame there)."""
    out, start, free_from = [], 0, 0
    for u in units:
        if u.original is not None:
            n = covered(u.original)
            i = stream.find(u.original[:n], max(free_from, start - n + 1))
            while 0 <= i < start + len(u.data):
                out.append(stream[i:i + len(u.original)])
                free_from = i + n
                i = stream.find(u.original[:n], free_from)
        start += len(u.data)
    return out


def stream_units(rng: Random, n: int, make: Callable[[Random], bytes], magic: bytes,
                 extra: Callable[[Random], Unit] | None = None, intact: float = 0.4,
                 covered: Callable[[bytes], int] | None = None) -> list[Unit]:
    """n units: intact frames from make(rng) (a share `intact` of them), damaged ones, garbage,
    replays of earlier units, and what `extra` adds (frames a parser must refuse whole). With
    `covered`, every damaged frame is damaged within its first covered(frame) bytes (what its
    checksum covers), so that none stands whole."""
    units: list[Unit] = []
    for _ in range(n):
        k = rng.random()
        if k < intact:
            f = make(rng)
            units.append(Unit(f, f))
        elif k < 0.75:
            units.append(_damage(rng, make(rng), magic, covered))
        elif k < 0.85:
            units.append(Unit(garbage(rng, magic)))
        elif k < 0.92 and units:
            units.append(rng.choice(units))
        elif extra is not None:
            units.append(extra(rng))
        else:
            units.append(Unit(garbage(rng, magic)))
    return units


def _damage(rng: Random, frame: bytes, magic: bytes, covered: Callable[[bytes], int] | None) -> Unit:
    """The frame mutated; with `covered`, mutated again until an edit fell within its covered
    bytes (garbage after four tries)."""
    d = mutate(rng, frame)
    if covered is None:
        return Unit(d, frame)
    for _ in range(4):
        if frame[:covered(frame)] not in d:
            return Unit(d, frame)
        d = mutate(rng, d)
    return Unit(garbage(rng, magic))


def _f32(rng: Random) -> float:
    """A float32 value, often an edge (NaN, infinities, the largest, the smallest, zero)."""
    if rng.random() < 0.3:
        return rng.choice((0.0, -0.0, 1.0, -1.0, math.nan, math.inf, -math.inf, 3.4e38, 1e-45))
    return struct.unpack("<f", rng.randbytes(4))[0]


def _uint(rng: Random, bits: int) -> int:
    return rng.choice((0, 0, 1, (1 << bits) - 1, rng.getrandbits(bits)))


def _text(rng: Random, n_max: int) -> bytes:
    return bytes(rng.choice(b"abcXYZ_019 \x00\xff\xfd") for _ in range(rng.randint(0, n_max)))


# ----------------------------------------------------------------------------------------- MAVLink

def mav_peer(key: bytes | None, *, sysid: int = GCS_SYSID, compid: int = GCS_COMPID, link_id: int = 0):
    """A pymavlink MAVLink object that signs with `key` (None: unsigned) from T0_UNIX_S on."""
    from common.signing import signing_timestamp
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp(T0_UNIX_S)
    return mav


def any_message(rng: Random, mav):
    """A message of one of a dozen types with random fields (zeros often: MAVLink 2 trims them)."""
    ts, tc = _uint(rng, 8), _uint(rng, 8)
    kind = rng.randrange(9)
    if kind == 0:
        return mav.heartbeat_encode(_uint(rng, 8), _uint(rng, 8), _uint(rng, 8), _uint(rng, 32), _uint(rng, 8))
    if kind == 1:
        return mav.command_long_encode(ts, tc, _uint(rng, 16), _uint(rng, 8), *(_f32(rng) for _ in range(7)))
    if kind == 2:
        return mav.param_set_encode(ts, tc, _text(rng, 16), _f32(rng), _uint(rng, 8))
    if kind == 3:
        return mav.statustext_encode(_uint(rng, 8), _text(rng, 50))
    if kind == 4:
        return mav.hil_sensor_encode(_uint(rng, 64), *(_f32(rng) for _ in range(13)), _uint(rng, 32))
    if kind == 5:
        return mav.mission_item_int_encode(ts, tc, _uint(rng, 16), _uint(rng, 8), _uint(rng, 16), _uint(rng, 8),
                                           _uint(rng, 8), *(_f32(rng) for _ in range(4)), _uint(rng, 31),
                                           _uint(rng, 31), _f32(rng), _uint(rng, 8))
    if kind == 6:
        return mav.radio_status_encode(*(_uint(rng, 8) for _ in range(5)), _uint(rng, 16), _uint(rng, 16))
    if kind == 7:
        return mav.setup_signing_encode(ts, tc, list(rng.randbytes(32)), _uint(rng, 64))
    return mav.timesync_encode(_uint(rng, 63), _uint(rng, 63))


def pack(mav, msg, *, v1: bool = False) -> bytes:
    """msg's frame (MAVLink 1 if asked and its id fits in a byte), the sender's sequence counted."""
    data = bytes(msg.pack(mav, force_mavlink1=v1 and msg.id < 256))
    mav.seq = (mav.seq + 1) % 256
    return data


class MavSenders:
    """The senders of a fuzzed MAVLink stream: a ground station unsigned (MAVLink 2 and 1), one
    signing with the vehicle's key and one with another key."""

    def __init__(self, signing: bool):
        self.signing = signing
        self.plain = mav_peer(None)
        self.signed = mav_peer(KEY)
        self.wrong = mav_peer(WRONG_KEY, sysid=GCS_SYSID - 1)

    def frame(self, rng: Random, build: Callable = any_message) -> bytes:
        k = rng.random()
        if k < 0.15:
            mav, v1 = self.plain, True
        elif k < 0.4 or not self.signing and k < 0.8:
            mav, v1 = self.plain, False
        elif k < 0.9:
            mav, v1 = self.signed, False
        else:
            mav, v1 = self.wrong, False
        return pack(mav, build(rng, mav), v1=v1)


def _msgid(frame: bytes) -> int:
    return frame[7] | frame[8] << 8 | frame[9] << 16 if frame[0] == mavlink.PROTOCOL_MARKER_V2 else frame[5]


def _signed(frame: bytes) -> bool:
    return frame[0] == mavlink.PROTOCOL_MARKER_V2 and bool(frame[2] & mavlink.MAVLINK_IFLAG_SIGNED)


def _signature_ok(frame: bytes, key: bytes) -> bool:
    return _signed(frame) and hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


class SigningOracle:
    """The spec's rules for incoming frames (common/signing.py), kept apart from the endpoint: a
    frame correctly signed with a timestamp newer than its stream's goes through; unsigned,
    badly signed and replayed ones only for the types accepted unsigned."""

    def __init__(self, key: bytes = KEY):
        from common.signing import DEFAULT_ACCEPT_UNSIGNED, NEW_STREAM_MAX_LAG, signing_timestamp
        self.key = key
        self.accept_ids = {getattr(mavlink, f"MAVLINK_MSG_ID_{n}") for n in DEFAULT_ACCEPT_UNSIGNED}
        self.lag = NEW_STREAM_MAX_LAG
        self.local = signing_timestamp(T0_UNIX_S)
        self.streams: dict[tuple[int, int, int], int] = {}
        self.verdicts = {"rx_signed": 0, "rx_unsigned_dropped": 0, "rx_bad_signature": 0, "rx_old_timestamp": 0}

    def fresh(self, frame: bytes) -> bool:
        """A correctly signed frame's timestamp is acceptable (and is recorded as its stream's)."""
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], frame[5], frame[6])
        last = self.streams.get(stream)
        if (last is not None and ts <= last) or (last is None and ts + self.lag < self.local):
            return False
        self.streams[stream] = ts
        self.local = max(self.local, ts)
        return True

    def passes(self, frame: bytes) -> bool:
        if _signature_ok(frame, self.key):
            if self.fresh(frame):
                self.verdicts["rx_signed"] += 1
                return True
            self.verdicts["rx_old_timestamp"] += 1
        elif _signed(frame):
            self.verdicts["rx_bad_signature"] += 1
        elif _msgid(frame) not in self.accept_ids:
            self.verdicts["rx_unsigned_dropped"] += 1
        return _msgid(frame) in self.accept_ids


def _drain(tally: Tally, ep, what: str) -> list:
    """Everything the endpoint has for us now (a SETUP_SIGNING ends a batch), its buffer checked."""
    out = []
    for _ in range(MAVLINK_MAX_FRAME * 4):                    # more batches than a chunk can hold frames
        got = call(tally, what, ep.receive)
        out += got
        if not got and not ep._rx_pending:
            break
    if len(ep._rxbuf) >= MAVLINK_MAX_FRAME:
        raise PropertyFailed(f"{what}: {len(ep._rxbuf)} bytes held, more than one incomplete frame")
    return out


def _compare(what: str, got: list[bytes], expected: list[bytes]) -> None:
    if got == expected:
        return
    i = next((k for k, (a, b) in enumerate(zip(got, expected)) if a != b), min(len(got), len(expected)))
    g = got[i].hex() if i < len(got) else "nothing"
    e = expected[i].hex() if i < len(expected) else "nothing"
    raise PropertyFailed(f"{what}: {len(got)} frames out, {len(expected)} expected; the first difference is "
                         f"frame {i}: got {g}, expected {e}")


def check_mavlink(rng: Random, n_frames: int, *, signing: bool) -> Tally:
    """MavEndpoint.receive on a fuzzed stream (see the module docstring)."""
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    from common.signing import SigningConfig
    what = f"MAVLink signing {'on' if signing else 'off'}"
    tally = Tally(what)
    a, b = memory_pair("fuzz", max_bytes=1 << 24)
    ep = MavEndpoint(b, sysid=SYSID, compid=COMPID)
    if signing:
        ep.enable_signing(SigningConfig(KEY, link_id=1), unix_time_s=lambda: T0_UNIX_S)
    senders = MavSenders(signing)
    units = stream_units(rng, n_frames, senders.frame, b"\xfd\xfe"[rng.randrange(2):])
    stream = b"".join(u.data for u in units)
    got = []
    for piece in chunks(rng, stream, 600):
        a.write(piece)
        got += _drain(tally, ep, what)
    _no_silent_loss(what, stream, [m.get_msgbuf() for m in got], bytes(ep._rxbuf), _mavlink_dropped(ep))
    sender = senders.signed if signing else senders.plain      # flush: heartbeats enough to end any frame held
    flushed = [Unit(f, f) for f in (pack(sender, sender.heartbeat_encode(6, 8, 0, 0, 4))
                                    for _ in range(MAVLINK_MAX_FRAME // 21 + 1))]
    flush = b"".join(u.data for u in flushed)
    a.write(flush)
    got += _drain(tally, ep, what)
    frames = frames_in(units + flushed, stream + flush, _crc_covered)
    oracle = SigningOracle() if signing else None
    expected = [f for f in frames if oracle is None or oracle.passes(f)]
    out = [bytes(m.get_msgbuf()) for m in got]
    collisions = _crc_collisions(stream + flush, out, expected) if out != expected else 0
    if collisions is None:
        _compare(what, out, expected)
    counts = _mavlink_counts(ep)
    if oracle is not None and not collisions:            # (a frame a coincidence took had its verdict counted)
        for k, v in oracle.verdicts.items():
            if counts.get(k, 0) < v:
                raise PropertyFailed(f"{what}: {k} = {counts.get(k, 0)}, yet {v} intact frames had that verdict")
    if _gap(stream + flush, expected) and _mavlink_dropped(ep) == 0:
        raise PropertyFailed(f"{what}: the stream held damaged frames or garbage, and nothing was counted")
    tally.inputs += len(units)
    tally.refused += len(units) + len(flushed) - len(expected)
    tally.count({**counts, "crc_coincidence_frames": collisions})
    return tally


def _crc_collisions(stream: bytes, out: list[bytes], expected: list[bytes]) -> int | None:
    """How many frames came out or were lost through 16-bit CRC coincidences (1 in 65,536 of the
    candidate frames tried: damaged bytes that make a valid frame, which MAVLink cannot tell from a
    real one), if they explain every difference between the frames that came out and those
    expected; None if they do not. A coincidence comes out as an extra frame, or (dropped by
    signing) unseen, and it may take the bytes of an expected frame with it."""
    decoder = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)

    def valid(frame: bytes) -> bool:
        try:
            return not isinstance(decoder.decode(bytearray(frame)), (mavlink.MAVLink_unknown, mavlink.MAVLink_bad_data))
        except Exception:                                 # noqa: BLE001 (pymavlink refuses with several types)
            return False

    def spans(frames):
        at, lo = [], 0
        for f in frames:
            k = stream.find(f, lo)
            at.append((k, f))
            lo = k + 1
        return at

    got, want = spans(out), spans(expected)
    extra = [(k, f) for k, f in got if (k, f) not in want]
    if any(k < 0 or not valid(f) for k, f in extra):
        return None
    for k, f in (x for x in want if x not in got):        # an expected frame lost: inside a coincidence
        starts = [q for q in range(max(0, k - MAVLINK_MAX_FRAME), k) if stream[q] in (0xFD, 0xFE)]
        if not any(q + len(c) > k for q in starts for c in [stream[q:q + _frame_len(stream, q)]] if valid(c)):
            return None
    return len(extra) + sum(1 for x in want if x not in got)


def _frame_len(stream: bytes, q: int) -> int:
    """The length of the MAVLink frame whose magic byte is stream[q], from its header."""
    if q + 3 > len(stream):
        return 0
    if stream[q] == mavlink.PROTOCOL_MARKER_V1:
        return stream[q + 1] + 8
    return stream[q + 1] + 12 + (13 if stream[q + 2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)


def _crc_covered(frame: bytes) -> int:
    """The bytes of a MAVLink frame its CRC covers (all but a signature block)."""
    return len(frame) - (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if _signed(frame) else 0)


def _mavlink_dropped(ep) -> int:
    """Frames and bytes an endpoint counted as dropped."""
    c = _mavlink_counts(ep)
    return sum(c.get(k, 0) for k in ("rx_bad_crc", "rx_garbage_bytes", "rx_unsigned_dropped", "rx_bad_signature",
                                     "rx_old_timestamp"))


def _mavlink_counts(ep) -> dict[str, int]:
    keys = ("rx_messages", "rx_bad_crc", "rx_garbage_bytes", "rx_signed", "rx_unsigned_dropped", "rx_bad_signature",
            "rx_old_timestamp", "rx_unsigned_accepted")
    return {k: v for k, v in ep.stats().items() if k in keys}


def _no_silent_loss(what: str, stream: bytes, frames: list, held: bytes, counted: int) -> None:
    """Nothing counted: the frames that came out and the bytes still held cover the stream."""
    if not counted and (not stream.endswith(held) or _gap(stream, frames, len(stream) - len(held))):
        raise PropertyFailed(f"{what}: bytes were lost and nothing was counted")


def _gap(stream: bytes, frames: list, end: int | None = None) -> bool:
    """Whether the frames, found in the stream in order (MAVLink's may share a borrowed signature
    block), leave a byte of it out (of its first `end` bytes)."""
    covered, lo = 0, 0
    for f in frames:
        k = stream.find(bytes(f), lo)
        if k < 0 or k > covered:
            return True
        covered, lo = max(covered, k + len(f)), k + 1
    return covered < (len(stream) if end is None else end)


# ----------------------------------------------------------------------------------------- the frame link

FRAME_BUFFER_BYTES = 16 * 1024      # the receiver under test holds at most this much


def _wire_frame(rng: Random) -> bytes:
    from common.framelink import DEPTH32F, MONO8, WireFrame, encode
    h, w = rng.randint(1, 12), rng.randint(1, 12)
    if rng.random() < 0.5:
        data = np.frombuffer(rng.randbytes(h * w), np.uint8).reshape(h, w)
        return encode(WireFrame(_uint(rng, 63), _uint(rng, 16), MONO8, data))
    data = np.frombuffer(rng.randbytes(4 * h * w), np.float32).reshape(h, w)
    return encode(WireFrame(_uint(rng, 63), _uint(rng, 16), DEPTH32F, data))


def _frame_claim(rng: Random) -> Unit:
    """A header that declares a big frame (up to the largest allowed, or beyond) and a wrong CRC."""
    from common.framelink import _HEADER, MAGIC, VERSION
    w, h = rng.choice((rng.randint(1, 4096), 65535)), rng.randint(1, 4096)     # 65535 wide: beyond MAX_PIXELS
    enc = rng.randrange(2)
    head = _HEADER.pack(MAGIC, VERSION, enc, 0, 0, w, h, w * h * (1, 4)[enc])
    return Unit(head + rng.randbytes(4 + rng.randint(0, 64)))


def check_framelink(rng: Random, n_frames: int) -> Tally:
    """FrameReceiver.receive on a fuzzed stream, with a small max_buffer_bytes (see the module docstring)."""
    from common.framelink import MAGIC, MONO8, FrameReceiver, WireFrame, encode
    from common.links import memory_pair
    what = "frame link"
    tally = Tally(what)
    a, b = memory_pair("frames", max_bytes=1 << 24)
    rx = FrameReceiver(b, max_buffer_bytes=FRAME_BUFFER_BYTES)
    units = stream_units(rng, n_frames, _wire_frame, MAGIC, _frame_claim)
    stream = b"".join(u.data for u in units)
    got = []

    def receive():
        out = call(tally, what, rx.receive)
        if len(rx._buf) > FRAME_BUFFER_BYTES:
            raise PropertyFailed(f"{what}: {len(rx._buf)} bytes held, more than max_buffer_bytes")
        return out

    for piece in chunks(rng, stream, 2048):
        a.write(piece)
        got += receive()
    _no_silent_loss(what, stream, [encode(f) for f in got], bytes(rx._buf), rx.bad_frames + rx.garbage_bytes)
    flush = []
    for i in range(len(units) + FRAME_BUFFER_BYTES // 4096 + 2):    # flush: frames enough to end any claim held
        flush.append(encode(WireFrame(i, 0, MONO8, np.full((64, 64), i % 256, np.uint8))))
        a.write(flush[-1])
        got += receive()
        if not rx._buf:
            break
    expected = frames_in(units, stream) + flush
    _compare(what, [encode(f) for f in got], expected)
    if _gap(stream + b"".join(flush), expected) and rx.bad_frames + rx.garbage_bytes == 0:
        raise PropertyFailed(f"{what}: the stream held damaged frames or garbage, and nothing was counted")
    tally.inputs += len(units)
    tally.refused += len(units) + len(flush) - len(expected)
    tally.count({"received": rx.received, "bad_frames": rx.bad_frames, "garbage_bytes": rx.garbage_bytes})
    return tally


# ----------------------------------------------------------------------------------------- the ground link

def hello_camera(name: str = "cam0") -> dict:
    return {"name": name, "width": 752, "height": 480, "intrinsics": [450.0, 451.0, 376.0, 240.0],
            "distortion": [-0.28, 0.07, 0.0002, 1.8e-05], "T_body_cam": list(np.eye(4).reshape(16)), "rate_hz": 20.0}


def keyframe_record(rng: Random | None = None):
    from companion.keyframes import KeyframeRecord
    m, k = 6, 3
    r = rng or Random(0)
    return KeyframeRecord(vehicle="mav1", id=r.randint(0, 10**6), t_ns=r.randint(0, 10**12), camera="cam0",
                          T_world_cam=np.eye(4), cov=np.full((6, 6), np.nan),
                          px=np.arange(2 * m, dtype=np.float32).reshape(m, 2),
                          desc=np.frombuffer(r.randbytes(32 * m), np.uint8).reshape(m, 32).copy(),
                          point_ids=np.array([0, 1, 2, -1, -1, -1]), points_id=np.arange(k),
                          points_X=np.arange(3.0 * k).reshape(k, 3), prev_id=0, R_cam_prev=np.eye(3), gyro_dt_s=0.1,
                          accel_body_mps2=np.array([0.0, 0.0, -9.81]))


def _png(rng: Random) -> bytes:
    from companion.euroc import encode_png
    h, w = rng.randint(1, 8), rng.randint(1, 8)
    return encode_png(np.frombuffer(rng.randbytes(h * w), np.uint8).reshape(h, w))


def ground_payload(rng: Random, type_: int) -> bytes:
    """A valid payload of a ground-link message type."""
    from groundstation.link import (MSG_HELLO, MSG_IMAGE, MSG_KEYFRAME, MSG_PLAN, MSG_POSE, POSE_ACCEPTED, Hello,
                                    ImageFrame, Plan, PoseUpdate)
    if type_ == MSG_HELLO:
        stereo = (hello_camera("cam1"), hello_camera("cam2")) if rng.random() < 0.5 else ()
        return Hello(f"mav{rng.randint(1, 9)}", rng.randint(1, 9), hello_camera(), stereo).to_bytes()
    if type_ == MSG_KEYFRAME:
        return keyframe_record(rng).to_bytes()
    if type_ == MSG_POSE:
        return PoseUpdate(rng.randint(0, 99), 0, POSE_ACCEPTED, 40, np.eye(4), np.eye(6), np.eye(4)).to_bytes()
    if type_ == MSG_IMAGE:
        T = np.eye(4) if rng.random() < 0.5 else None
        return ImageFrame(rng.choice(("cam0", "cam1", "cam2")), rng.randint(0, 10**12), _png(rng), T).to_bytes()
    if type_ == MSG_PLAN:
        w = [[rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-8, -1)] for _ in range(rng.randint(1, 4))]
        return Plan(rng.randint(0, 9), "cao", rng.randint(0, 10**11), np.array(w), rng.uniform(-3, 3),
                    rng.uniform(0.5, 3), climb_mps=rng.choice((None, 1.0))).to_bytes()
    return b""


def _ground_frame(rng: Random) -> bytes:
    from groundstation.link import MSG_NAMES, encode
    type_ = rng.choice(sorted(MSG_NAMES))
    return encode(type_, ground_payload(rng, type_), seq=_uint(rng, 32), t_ns=rng.randint(0, 10**13))


def _alien_frame(rng: Random) -> Unit:
    """A frame of a type nobody knows, or a header declaring a big payload (up to the most allowed)."""
    from groundstation.link import CRC, HEADER, MAGIC, MAX_PAYLOAD, MSG_NAMES, VERSION
    if rng.random() < 0.5:
        head = HEADER.pack(MAGIC, VERSION, rng.randint(max(MSG_NAMES) + 1, 255), 0, 0, 0, rng.randint(0, 16))
        payload = rng.randbytes(struct.unpack_from("<I", head, 20)[0])
        return Unit(head + payload + CRC.pack(zlib.crc32(payload, zlib.crc32(head[4:]))))
    head = HEADER.pack(MAGIC, VERSION, rng.choice(sorted(MSG_NAMES)), 0, 0, 0, rng.randint(0, MAX_PAYLOAD))
    return Unit(head + rng.randbytes(rng.randint(0, 32)))


def check_groundlink(rng: Random, n_frames: int) -> Tally:
    """groundstation.link.Parser.feed on a fuzzed stream (see the module docstring)."""
    from groundstation.link import CRC, HEADER, MAGIC, MAX_PAYLOAD, MSG_IMAGE, Parser, encode
    what = "ground link"
    tally = Tally(what)
    parser = Parser()
    units = stream_units(rng, n_frames, _ground_frame, MAGIC, _alien_frame)
    stream = b"".join(u.data for u in units)
    got = []

    def feed(data: bytes):
        out = call(tally, what, parser.feed, data)
        buf = parser._buf
        if len(buf) >= HEADER.size and (buf[:4] != MAGIC or len(buf) >= HEADER.size + HEADER.unpack_from(buf)[6]
                                        + CRC.size):
            raise PropertyFailed(f"{what}: {len(buf)} bytes held, more than one incomplete frame")
        return out

    for piece in chunks(rng, stream, 4096):
        got += feed(piece)
    _no_silent_loss(what, stream, [encode(m.type, m.payload, seq=m.seq, t_ns=m.t_ns) for m in got],
                    bytes(parser._buf), sum(parser.drops.values()))
    flush = []
    for i in range(len(units) + 2):                     # flush: frames enough to end any claim held
        buf = parser._buf
        need = HEADER.size + HEADER.unpack_from(buf)[6] + CRC.size - len(buf) if len(buf) >= HEADER.size else 0
        flush.append(encode(MSG_IMAGE, bytes(min(max(need, 1), MAX_PAYLOAD)), seq=i))
        got += feed(flush[-1])
        if not parser._buf:
            break
    expected = frames_in(units, stream) + flush
    _compare(what, [encode(m.type, m.payload, seq=m.seq, t_ns=m.t_ns) for m in got], expected)
    if _gap(stream + b"".join(flush), expected) and not sum(parser.drops.values()):
        raise PropertyFailed(f"{what}: the stream held damaged frames or garbage, and nothing was counted")
    tally.inputs += len(units)
    tally.refused += len(units) + len(flush) - len(expected)
    tally.count({"messages": parser.messages, **{f"drops_{k}": v for k, v in parser.drops.items()}})
    return tally


# ----------------------------------------------------------------------------------------- JSON values

def json_value(rng: Random, depth: int = 0):
    """Any JSON value, often an edge: huge integers, non-finite floats, wrong types, nesting."""
    kind = rng.randrange(10 if depth < 3 else 7)
    if kind == 0:
        return None
    if kind == 1:
        return rng.random() < 0.5
    if kind == 2:
        return rng.choice((0, -1, 1, 2**31, -2**63, 2**64, 10**400, rng.randint(-10**6, 10**6)))
    if kind == 3:
        return rng.choice((math.nan, math.inf, -math.inf, 1e308, -0.0, 5e-324, 0.5, rng.uniform(-1e3, 1e3)))
    if kind == 4:
        return "".join(rng.choice("ab\n\t\"\\/..\x00\u00e9\u2028\ud800\U0001f600") for _ in range(rng.randint(0, 12)))
    if kind == 5:
        return rng.choice(("", "cam0", "cam1", "mav1", "map", "cao", "../x", "/tmp", "Infinity"))
    if kind == 6:
        return rng.choice(([], {}, [0, 0, 0], [[0, 0, 0]], list(range(16))))
    if kind == 7:
        return [json_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    if kind == 8:
        return {rng.choice(("name", "x", "", "waypoints_ned_m", "camera")): json_value(rng, depth + 1)
                for _ in range(rng.randint(0, 3))}
    return [json_value(rng, depth + 1)]


def mutate_json(rng: Random, obj):
    """A copy of obj with one node replaced by any JSON value, deleted, or given a sibling."""
    root = {"": copy.deepcopy(obj)}
    node, key = root, ""
    for _ in range(rng.randint(0, 6)):
        child = node[key]
        keys = list(child) if isinstance(child, dict) else list(range(len(child))) if isinstance(child, list) else []
        if not keys:
            break
        node, key = child, rng.choice(keys)
    k = rng.random()
    if k < 0.6 or node is root:
        node[key] = json_value(rng)
    elif k < 0.8:
        del node[key]
    elif isinstance(node, dict):
        node[rng.choice(("extra", "stereo", "climb_mps", "land_ns", "rate_hz"))] = json_value(rng)
    else:
        node.insert(key, json_value(rng))
    return root[""]


def json_text(rng: Random, obj) -> bytes:
    """obj mutated as JSON, as text (NaN and Infinity spelled as Python writes them); sometimes
    the bytes mutated too, or an array nested beyond any recursion limit."""
    k = rng.random()
    if k < 0.05:
        n = rng.choice((100, 1000, 100_000))
        return b"[" * n + b"]" * n
    text = json.dumps(mutate_json(rng, obj) if k < 0.8 else obj).encode("utf-8", "surrogatepass")
    return mutate(rng, text) if k >= 0.6 else text


# ----------------------------------------------------------------------------------------- ground-link payloads

MAX_KEYFRAME_ALLOC_FACTOR = 4       # reading a keyframe record allocates at most this times its size (+ 1 MiB)
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")


def _npz_mutation(rng: Random, data: bytes) -> bytes:
    """A keyframe record with one array replaced, dropped, re-typed or re-shaped, an array header
    that claims more than it holds, or a record whose features inflate far beyond its size (a zip bomb)."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    name = rng.choice(sorted(arrays))
    k = rng.random()
    if k < 0.1:
        return inflating_record(rng.choice((1 << 22, 1 << 26)))
    if k < 0.25:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
            for n, a in arrays.items():
                claim = (rng.choice((1 << 33, 1 << 40)),) + a.shape[1:] if n == name else a.shape
                zf.writestr(f"{n}.npy", npy_header(a.dtype, claim) + a.tobytes())
        return buf.getvalue()
    if k < 0.45:
        del arrays[name]
    elif k < 0.7:
        arrays[name] = np.array(str(json_value(rng))) if rng.random() < 0.3 else \
            np.full(rng.choice(((), (0,), (3,), (4, 4), (2, 32))), rng.choice((np.nan, np.inf, 1e300, -1, 0)))
    elif arrays[name].dtype.kind in "iuf":
        arrays[name] = arrays[name].astype(rng.choice((np.int8, np.float16, np.uint64, np.complex64, np.bool_)))
    else:
        arrays[name] = np.array(rng.choice(("", "mav1" * 1000, "\x00")))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def npy_header(dtype: np.dtype, shape: tuple) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                                               "shape": shape})
    return buf.getvalue()


_INFLATING: dict[int, bytes] = {}


def inflating_record(n: int) -> bytes:
    """A keyframe record (np.savez_compressed) whose `px` is n zero bytes: a few kB that unpack to
    n. Made once per size."""
    if n not in _INFLATING:
        with np.load(io.BytesIO(keyframe_record().to_bytes()), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["px"] = np.zeros(n, np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        _INFLATING[n] = buf.getvalue()
    return _INFLATING[n]


def _decode_keyframe(tally: Tally, data: bytes):
    from companion.keyframes import KeyframeError, KeyframeRecord
    tracemalloc.start()
    try:
        rec = call(tally, "KEYFRAME", KeyframeRecord.from_bytes, data, refuse=(KeyframeError,))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    if peak > MAX_KEYFRAME_ALLOC_FACTOR * len(data) + (1 << 20):
        raise PropertyFailed(f"KEYFRAME: reading a record of {len(data)} bytes allocated {peak} bytes")
    return rec


def check_ground_payloads(rng: Random, n_inputs: int) -> Tally:
    """The ground link's payload decoders on mutated and random payloads (see the module docstring)."""
    from companion.vo.features import PinholeCamera
    from groundstation.link import (MSG_HELLO, MSG_IMAGE, MSG_KEYFRAME, MSG_PLAN, MSG_POSE, Hello, ImageFrame,
                                    LinkError, Message, Plan, PoseUpdate)
    tally = Tally("ground-link payloads")
    for _ in range(n_inputs):
        type_ = rng.choice((MSG_HELLO, MSG_KEYFRAME, MSG_POSE, MSG_IMAGE, MSG_PLAN))
        good = ground_payload(rng, type_)
        k = rng.random()
        if k < 0.1:
            data = rng.randbytes(rng.randint(0, 64))
        elif type_ in (MSG_HELLO, MSG_PLAN) and k < 0.7:
            data = json_text(rng, json.loads(good))
        elif type_ == MSG_IMAGE and k < 0.7:
            (n,) = struct.unpack_from("<I", good)
            head = json_text(rng, json.loads(good[4:4 + n]))
            png = good[4 + n:] if rng.random() < 0.5 else _png_claim(rng)
            data = struct.pack("<I", len(head) if rng.random() < 0.9 else _uint(rng, 32)) + head + png
        elif type_ == MSG_KEYFRAME and k < 0.7:
            data = _npz_mutation(rng, good)
        else:
            data = mutate(rng, good)
        tally.inputs += 1
        if type_ == MSG_KEYFRAME:
            _decode_keyframe(tally, data)
        elif type_ == MSG_POSE:
            call(tally, "POSE", PoseUpdate.from_message, Message(MSG_POSE, 0, 0, data), refuse=(LinkError,))
        elif type_ == MSG_PLAN:
            call(tally, "PLAN", Plan.from_bytes, data, refuse=(LinkError,))
        elif type_ == MSG_IMAGE:
            img = call(tally, "IMAGE", ImageFrame.from_bytes, data, refuse=(LinkError,))
            if img is not None:
                call(tally, "IMAGE image()", img.image, refuse=(LinkError,))
        else:
            h = call(tally, "HELLO", Hello.from_bytes, data, refuse=(LinkError,))
            if h is not None:
                if not _NAME.fullmatch(h.vehicle):
                    raise PropertyFailed(f"HELLO: vehicle name {h.vehicle!r} is no plain folder name")
                for cam in (h.camera, *h.stereo):
                    Hello.camera_info(cam)
                    fx, fy, cx, cy = cam["intrinsics"]
                    PinholeCamera(cam["width"], cam["height"], fx, fy, cx, cy, cam["distortion"]).undistort(
                        np.zeros((1, 2)))
    return tally


_PNG_BOMB: list[bytes] = []
PNG_BOMB_SIDE = (1 << 15, 1 << 14)      # 512 Mpx of zeros in ~0.5 MB


def _png_claim(rng: Random) -> bytes:
    """A grey PNG whose header claims up to 1.2 Gpx over a little deflated data, or one that holds
    PNG_BOMB_SIDE pixels of zeros (a decompression bomb, made once)."""
    if rng.random() < 0.3:
        if not _PNG_BOMB:
            w, h = PNG_BOMB_SIDE
            z = zlib.compressobj(9)
            rows = bytes((w + 1) * 256)                 # filter byte 0 and w zeros per row
            _PNG_BOMB.append(png_file(w, h, b"".join(z.compress(rows) for _ in range(h // 256)) + z.flush()))
        return _PNG_BOMB[0]
    w, h = rng.choice((1 << 15, 1 << 16, 40_000)), rng.choice((1 << 14, 1 << 15, 30_000))
    return png_file(w, h, zlib.compress(bytes(rng.randint(1, 1 << 16)), 9))


def png_file(w: int, h: int, idat: bytes) -> bytes:
    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)) + chunk(b"IDAT", idat)
            + chunk(b"IEND", b""))


# ----------------------------------------------------------------------------------------- scenario TOML

SCENARIO_TOML = """\
seed = 3
vehicles = 2
hil_rate_hz = 250
duration_s = 12.5
spacing_m = 3.0
world = ""
cameras = ["cam0"]
camera_time_offset_s = 0.001
[origin]
lat_deg = 47.4
lon_deg = 8.5
alt_amsl_m = 488.0
[sensors]
noise = false
gps = true
[params]
SYS_FAILURE_EN = 1
[[plan]]
t_s = 1.0
command = "arm"
[[plan]]
t_s = 1.5
command = "takeoff"
altitude_m = 2.0
[[failures]]
t_s = 5.0
motor = 1
type = "off"
[[faults]]
kind = "rotor"
vehicle = 1
t_s = 3.0
"""


def toml_value(rng: Random, depth: int = 0) -> str:
    """A TOML value as text, often of the wrong type or an edge (datetimes, infinities, nesting)."""
    kind = rng.randrange(11 if depth < 2 else 8)
    if kind == 0:
        return rng.choice(("0", "-1", "9223372036854775807", "-9223372036854775808", "0x7f", "1_000", "1" + "0" * 30))
    if kind == 1:
        return rng.choice(("inf", "-inf", "nan", "1e308", "1e400", "-0.0", "5e-324", "0.5", "3.0"))
    if kind == 2:
        return rng.choice(("true", "false"))
    if kind == 3:
        return json.dumps("".join(rng.choice("ab\n\t\"\\\u00e9\U0001f600") for _ in range(rng.randint(0, 8))),
                          ensure_ascii=False)
    if kind == 4:
        return rng.choice(('"arm"', '"rotor"', '"firefighter"', '"cam0"', '""', "'literal'", '"""multi\nline"""'))
    if kind == 5:
        return rng.choice(("1979-05-27", "1979-05-27T07:32:00Z", "07:32:00", "1979-05-27 07:32:00.5"))
    if kind == 6:
        n = rng.choice((10, 500, 5000))
        return "[" * n + "]" * n
    if kind == 7:
        return "{}"
    if kind == 8:
        return "[" + ", ".join(toml_value(rng, depth + 1) for _ in range(rng.randint(0, 3))) + "]"
    if kind == 9:
        return "{" + ", ".join(f"{rng.choice(('t_s', 'motor', 'x'))} = {toml_value(rng, depth + 1)}"
                               for _ in range(rng.randint(1, 2))) + "}"
    return rng.choice(("{t_s = 1.0, command = 'arm'}", "[{t_s = 1}]"))


def scenario_text(rng: Random) -> bytes:
    """The sample scenario with a line's value, key or table changed, lines dropped, repeated or
    added, or its bytes mutated."""
    lines = SCENARIO_TOML.splitlines()
    for _ in range(rng.randint(1, 3)):
        i = rng.randrange(len(lines))
        k = rng.random()
        key = lines[i].split("=")[0].strip()
        if k < 0.45 and "=" in lines[i]:
            lines[i] = f"{key} = {toml_value(rng)}"
        elif k < 0.55:
            name = rng.choice(("seeds", "plan", "origin", '"a\\nb"', "'x y'", "params.SYS", "t_s", "failures"))
            lines[i] = f"{name} = {toml_value(rng)}" if rng.random() < 0.7 else f"[{name}]"
        elif k < 0.65:
            del lines[i]
        elif k < 0.75:
            lines.insert(i, lines[i])
        elif k < 0.85:
            lines.insert(i, rng.choice(("[[plan]]", "[[faults]]", "[[failures]]", "[origin]", "[params]")))
        else:
            return mutate(rng, "\n".join(lines).encode())
        if not lines:
            break
    return "\n".join(lines).encode("utf-8", "surrogatepass")


def check_scenarios(rng: Random, n_inputs: int, folder: Path) -> Tally:
    """common.config.load_scenario on mutated scenario files (see the module docstring)."""
    from common.config import load_scenario
    tally = Tally("scenario TOML")
    path = folder / "fuzz.toml"
    for _ in range(n_inputs):
        path.write_bytes(scenario_text(rng))
        tally.inputs += 1
        call(tally, "load_scenario", load_scenario, path, refuse=(SflyError,))
    return tally


# ----------------------------------------------------------------------------------------- EuRoC folders

def euroc_template(folder: Path) -> Path:
    """A small EuRoC folder (two cameras of 8 x 6 px, three frames each, IMU, ground truth and
    groundtruth.tum) to copy and damage."""
    from companion.euroc import CameraInfo, EurocWriter, GroundTruthSample, ImuInfo, ImuSample, write_tum_ns
    root = folder / "euroc_template"
    if root.exists():
        return root
    rng = Random(1)
    with EurocWriter(root, imu=ImuInfo(200.0, 1.7e-4, 1.9e-5, 2.0e-3, 3.0e-3)) as w:
        for cam in ("cam0", "cam1"):
            w.add_camera(CameraInfo(cam, 8, 6, 20.0, (450.0, 451.0, 4.0, 3.0), (-0.28, 0.07, 2e-4, 1.8e-5), np.eye(4)))
        for i in range(3):
            for cam in ("cam0", "cam1"):
                w.write_frame(cam, 1_000_000 * (i + 1), np.frombuffer(rng.randbytes(48), np.uint8).reshape(6, 8))
        w.write_imu([ImuSample(500_000 * i, (0.01, -0.02, 0.03), (0.1, 0.2, -9.81)) for i in range(8)])
        gt = [GroundTruthSample(1_000_000 * i, (i, 2.0, -1.0), (1.0, 0.0, 0.0, 0.0), (0.1, 0.0, 0.0), (0.0,) * 3,
                                (0.0,) * 3) for i in range(4)]
        w.write_groundtruth(gt)
    write_tum_ns(root / "groundtruth.tum", gt)
    return root


_CSV_TOKENS = ("", "nan", "inf", "-inf", "1e400", "9" * 30, "-1", "0x10", "1_0", "\u0661\u0662", "1.5e-3",
               "a,b", " ", "1" * 5000, "+7", "\x00")
_YAML_VALUES = ("1" + "0" * 400, ".inf", ".nan", "-.inf", "[]", "{}", "~", "!!python/object:os.system ''",
                "[" * 2000 + "]" * 2000, "&a [*a]", "!!binary AAAA", "1979-05-27", "'cam0'", "[1, 2]",
                "{rows: 4, cols: 4, data: [1]}", "{rows: 4, cols: 4, data: " + str([1.0] * 16) + "}", "yes",
                "- 1\n- 2", "[1e400, 0, 0, 0]")


def damage_euroc(rng: Random, root: Path) -> None:
    """One to three of: a CSV field or line replaced, a line added, a file cut short, its bytes
    mutated or removed, a folder removed, a YAML value replaced, a PNG damaged or made huge."""
    files = sorted(p for p in root.rglob("*") if p.is_file())
    for _ in range(rng.randint(1, 3)):
        if not files:
            return
        p = rng.choice(files)
        if not p.exists():
            continue
        k = rng.random()
        data = p.read_bytes()
        if p.suffix in (".csv", ".tum") and k < 0.5:
            lines = data.decode(errors="replace").splitlines()
            i = rng.randrange(len(lines)) if lines else 0
            row = (lines[i] if lines else "").split("," if p.suffix == ".csv" else " ")
            row[rng.randrange(len(row))] = rng.choice(_CSV_TOKENS)
            new = ("," if p.suffix == ".csv" else " ").join(row)
            lines[i:i + (rng.random() < 0.7)] = [new]
            p.write_text("\n".join(lines) + "\n")
        elif p.suffix == ".yaml" and k < 0.5:
            lines = data.decode(errors="replace").splitlines()
            keyed = [i for i, line in enumerate(lines) if ":" in line and not line.startswith(" ")] or [0]
            i = rng.choice(keyed)
            key = lines[i].split(":")[0] if lines else "x"
            lines[i:i + 1] = [f"{key}: {rng.choice(_YAML_VALUES)}"]
            p.write_text("\n".join(lines) + "\n")
        elif p.suffix == ".png" and k < 0.3:
            p.write_bytes(_png_claim(rng))
        elif k < 0.6:
            p.write_bytes(mutate(rng, data))
        elif k < 0.7:
            p.write_bytes(data[:rng.randrange(len(data) + 1)])
        elif k < 0.8:
            p.write_bytes(data + b"\xff\xfe\x00garbage\n")
        elif k < 0.95:
            p.unlink()
        else:
            shutil.rmtree(p.parent)


def read_euroc(tally: Tally, root: Path) -> None:
    """Everything a EuRoC folder holds, read as the companion and the tools read it."""
    from companion.euroc import EurocReader, read_tum_ns
    reader = call(tally, "EurocReader", EurocReader, root, refuse=(SflyError,))
    if (root / "groundtruth.tum").exists():
        call(tally, "read_tum_ns", read_tum_ns, root / "groundtruth.tum", refuse=(SflyError,))
    if reader is None:
        return
    for cam in reader.cameras:
        call(tally, f"{cam} frames", lambda cam=cam: [reader.load(p) for _, p in reader.frames(cam)],
             refuse=(SflyError,))
    for what, fn in (("imu_info", lambda: reader.imu_info), ("imu", reader.imu), ("groundtruth", reader.groundtruth)):
        call(tally, what, fn, refuse=(SflyError,))


def check_euroc(rng: Random, n_inputs: int, folder: Path) -> Tally:
    """EurocReader on damaged copies of a small EuRoC folder (see the module docstring)."""
    tally = Tally("EuRoC folders")
    template = euroc_template(folder)
    for _ in range(n_inputs):
        root = folder / "euroc_fuzz"
        if root.exists():
            shutil.rmtree(root)
        shutil.copytree(template, root)
        damage_euroc(rng, root)
        tally.inputs += 1
        refused = tally.refused
        read_euroc(tally, root)
        tally.refused = refused + (tally.refused > refused)      # a folder refused in any of its files
    return tally


# ----------------------------------------------------------------------------------------- parameter files

_PARAM_TOKENS = ("", "nan", "inf", "1e400", "-0", "0x10", "1_0", "\u0661", "2147483648", "-2147483649", "1e300",
                 "9" * 5000, "3.5", "1e-45", "MC_ROLL_P", "A" * 17, "\u00e9", "NAME WITH SPACE", "\x00", "6", "9", "4")


def params_text(rng: Random) -> bytes:
    """A QGroundControl .params file of a few real parameters with fields, separators or lines changed."""
    from autopilot.params import DEFINITIONS
    from tools.params_cli import COLUMNS, format_value
    defs = [DEFINITIONS[i] for i in sorted(rng.sample(range(len(DEFINITIONS)), 6))]
    lines = ["# Onboard parameters for Vehicle 1", f"# {COLUMNS}"]
    lines += [f"1\t1\t{d.name}\t{format_value(d.default, d.type)}\t{d.type}" for d in defs]
    for _ in range(rng.randint(1, 3)):
        i = rng.randrange(2, len(lines))
        k = rng.random()
        if k < 0.6:
            f = lines[i].split("\t")
            f[rng.randrange(len(f))] = rng.choice(_PARAM_TOKENS)
            lines[i] = rng.choice(("\t", " ", "  ", "\t\t")).join(f) if rng.random() < 0.3 else "\t".join(f)
        elif k < 0.7:
            lines.insert(i, lines[i])
        elif k < 0.8:
            lines[i] += "\t" + rng.choice(_PARAM_TOKENS)
        else:
            return mutate(rng, "\n".join(lines).encode())
    return "\n".join(lines).encode("utf-8", "surrogatepass")


def param_json_text(rng: Random) -> bytes:
    """A persisted parameter file (JSON {name: value}) of real and unknown names and any values."""
    from autopilot.params import DEFINITIONS
    obj = {d.name: d.default for d in rng.sample(DEFINITIONS, 4)}
    obj["NOT_A_PARAM"] = 1
    for name in rng.sample(sorted(obj), rng.randint(1, 3)):
        obj[name] = json_value(rng)
    return json_text(rng, obj) if rng.random() < 0.3 else json.dumps(obj).encode("utf-8", "surrogatepass")


def _check_store(store) -> None:
    from autopilot.params import INT32
    for d in store:
        v = store.get(d.name)
        ok = isinstance(v, int) if d.type == INT32 else isinstance(v, float) and math.isfinite(v)
        if not ok or not d.min <= v <= d.max:
            raise PropertyFailed(f"parameter store: {d.name} = {v!r} is not a {d.type_name} in {d.min}..{d.max}")


def check_params(rng: Random, n_inputs: int, folder: Path) -> Tally:
    """tools.params_cli.read_params_file and the import into a store, and the persisted parameter
    file read by ParamStore (see the module docstring)."""
    from autopilot.params import DEFINITIONS, REAL32, ParamError, ParamStore
    from tools.params_cli import INT_TYPES, ParamsFileError, read_params_file
    tally = Tally("parameter files")
    qgc, persisted = folder / "fuzz.params", folder / "params.json"
    for i in range(n_inputs):
        tally.inputs += 1
        if i % 2:
            persisted.write_bytes(param_json_text(rng))
            store = call(tally, "ParamStore", ParamStore, DEFINITIONS, persisted)
            _check_store(store)
            continue
        qgc.write_bytes(params_text(rng))
        rows = call(tally, "read_params_file", read_params_file, qgc, refuse=(ParamsFileError,))
        store, refused = ParamStore(DEFINITIONS), tally.refused
        for r in rows or ():
            typed = isinstance(r.value, int) if r.type in INT_TYPES else r.type == REAL32 and isinstance(r.value, float)
            if not (typed and 1 <= r.sysid <= 255 and 0 <= r.compid <= 255 and r.name.isascii()
                    and 0 < len(r.name) <= 16 and (r.type == REAL32 or r.type in INT_TYPES)):
                raise PropertyFailed(f".params: row {r} is not a well-typed parameter")
            call(tally, "ParamStore.set", store.set, r.name, r.value, refuse=(ParamError,))
        tally.refused = min(tally.refused, refused + 1)            # a file some of whose values the store refused
        _check_store(store)
    return tally


# ----------------------------------------------------------------------------------------- missions

def plan_json(rng: Random) -> dict:
    """A QGroundControl .plan: take-off, a speed change and waypoints, relative altitudes."""
    items = [{"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, None, 47.4, 8.5, 2.5],
              "autoContinue": True, "doJumpId": 1},
             {"type": "SimpleItem", "command": 178, "frame": 2, "params": [1, 1.5, -1, 0, 0, 0, 0]}]
    for i in range(rng.randint(1, 4)):
        items.append({"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
                      "params": [0, 0.3, 0, rng.choice((None, 90.0)), 47.4 + 1e-5 * i, 8.5 + 2e-5 * i, 3.0]})
    return {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"items": items, "plannedHomePosition": [47.4, 8.5, 488.0], "version": 2}}


def mission_file(rng: Random) -> tuple[str, bytes]:
    """(suffix, bytes) of a damaged .plan, .waypoints (QGC WPL 110) or .csv reference."""
    kind = rng.choice((".plan", ".waypoints", ".csv"))
    if kind == ".plan":
        return kind, json_text(rng, plan_json(rng))
    if kind == ".waypoints":
        rows = ["QGC WPL 110", "0\t1\t0\t16\t0\t0\t0\t0\t47.4\t8.5\t488.0\t1"]
        rows += [f"{i}\t0\t3\t16\t0\t0.3\t0\t0\t{47.4 + 1e-5 * i}\t8.5\t3.0\t1" for i in range(1, 4)]
        sep = "\t"
    else:
        rows = ["north_m,east_m,down_m,yaw_deg", "0,0,-2,0", "3,1,-2.5", "5,5,-3,90"]
        sep = ","
    for _ in range(rng.randint(1, 3)):
        i = rng.randrange(len(rows))
        f = rows[i].split(sep)
        if rng.random() < 0.8:
            f[rng.randrange(len(f))] = rng.choice(_CSV_TOKENS + ("1e305", "-91", "1e38"))
            rows[i] = sep.join(f)
        else:
            del rows[i]
            if not rows:
                break
    text = ("\n".join(rows) + "\n").encode()
    return kind, mutate(rng, text) if rng.random() < 0.2 else text


def check_missions(rng: Random, n_inputs: int, folder: Path) -> Tally:
    """companion.trajectory.load_reference on damaged mission files, and the trajectory through
    what loads (see the module docstring)."""
    from companion.trajectory import TrajectoryError, Waypoints, load_reference
    tally = Tally("mission files")
    for _ in range(n_inputs):
        suffix, data = mission_file(rng)
        path = folder / f"fuzz{suffix}"
        path.write_bytes(data)
        tally.inputs += 1
        ref = call(tally, f"load_reference {suffix}", load_reference, str(path), refuse=(TrajectoryError,))
        if isinstance(ref, Waypoints):
            call(tally, f"trajectory of {suffix}", ref.trajectory, (0.0, 0.0, -2.0), refuse=(TrajectoryError,))
    return tally


# ----------------------------------------------------------------------------------------- the vehicle link

def _in_range(rng: Random, d) -> float | int:
    v = rng.uniform(d.min, d.max)
    return int(round(v)) if d.type_name == "INT32" else v


def vehicle_message(rng: Random, mav, *, setup_signing: bool = True):
    """A message a ground station might send a vehicle, addressed to it most of the time: parameter
    sets in and out of range, arming, modes, take-off, mission upload, clear and current, offboard
    setpoints, SETUP_SIGNING (unless told not to), and anything from any_message."""
    from autopilot.param_service import encode_param_value
    from autopilot.params import DEFINITIONS
    C = mavlink
    ts = rng.choice((SYSID, SYSID, SYSID, 0, 2, 255))
    tc = rng.choice((COMPID, COMPID, 0, 2, 190))
    kind = rng.randrange(11)
    if kind <= 1:
        d = rng.choice(DEFINITIONS)
        v = _in_range(rng, d) if rng.random() < 0.8 else rng.choice((d.max + 1, d.min - 1, math.nan, 1e30))
        wire = d.type if rng.random() < 0.9 else rng.choice((C.MAV_PARAM_TYPE_REAL32, C.MAV_PARAM_TYPE_INT32))
        try:
            raw = encode_param_value(v, wire)
        except SflyError:
            raw = _f32(rng)
        name = d.name.encode() if rng.random() < 0.9 else _text(rng, 16)
        return mav.param_set_encode(ts, tc, name, raw, wire)
    if kind == 2:
        force = 21196 if rng.random() < 0.8 else 0
        return mav.command_long_encode(ts, tc, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, rng.choice((0, 1)), force,
                                       0, 0, 0, 0, 0)
    if kind == 3:
        main, sub = rng.choice(((3, 0), (4, 3), (4, 2), (4, 6), (4, 4), (4, 5), (6, 0), (9, 9)))
        return mav.command_long_encode(ts, tc, C.MAV_CMD_DO_SET_MODE, 0, C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                       main, sub, 0, 0, 0, 0)
    if kind == 4:
        cmd = rng.choice((C.MAV_CMD_NAV_TAKEOFF, C.MAV_CMD_NAV_LAND, C.MAV_CMD_MISSION_START,
                          C.MAV_CMD_NAV_LOITER_UNLIM, C.MAV_CMD_DO_SET_MISSION_CURRENT, C.MAV_CMD_DO_SET_STANDARD_MODE,
                          C.MAV_CMD_NAV_RETURN_TO_LAUNCH, C.MAV_CMD_DO_CHANGE_SPEED, C.MAV_CMD_DO_REPOSITION))
        p = [rng.choice((0.0, 1.0, 2.0, math.nan, 490.0)) for _ in range(7)]
        if rng.random() < 0.5:
            return mav.command_int_encode(ts, tc, 6, cmd, 0, 0, *p[:4], _uint(rng, 31), _uint(rng, 31), p[6])
        return mav.command_long_encode(ts, tc, cmd, 0, *p)
    if kind == 5:
        return mav.mission_clear_all_encode(ts, tc, rng.choice((0, 1, 2, 255, 7)))
    if kind == 6:
        return mav.mission_count_encode(ts, tc, rng.choice((0, 1, 1, 2, 65535)), rng.choice((0, 0, 1, 2, 7)))
    if kind == 7:
        return mav.mission_item_int_encode(ts, tc, rng.choice((0, 0, 1, 5)), rng.choice((3, 6, 1, 0)),
                                           rng.choice((16, 22, 21, 5001, 9999)), 0, 1, 0, 0.5, 0,
                                           rng.choice((0.0, math.nan)), 473977420 + rng.randint(0, 999),
                                           85455940, rng.choice((2.0, 3.0, math.inf)), rng.choice((0, 0, 1, 2)))
    if kind == 8:
        return mav.mission_set_current_encode(ts, tc, rng.choice((0, 1, 9)))
    if kind == 9:
        return mav.set_position_target_local_ned_encode(0, ts, tc, 1, 0, _f32(rng), 0, -2, 0, 0, 0, 0, 0, 0, 0, 0)
    if setup_signing and rng.random() < 0.3:
        return mav.setup_signing_encode(ts, tc, list(rng.choice((WRONG_KEY, bytes(32)))), rng.choice((0, 1)))
    msg = any_message(rng, mav)
    return msg if setup_signing or msg.get_type() != "SETUP_SIGNING" else mav.heartbeat_encode(6, 8, 0, 0, 4)


def _addressed(msg) -> bool:
    """Addressed to vehicle 1's autopilot or to all; the mission protocol also takes its planner
    component (as PX4 does)."""
    tc = getattr(msg, "target_component", COMPID)
    return getattr(msg, "target_system", SYSID) in (0, SYSID) and (
        tc in (0, COMPID) or (msg.get_type().startswith("MISSION_") and tc == mavlink.MAV_COMP_ID_MISSIONPLANNER))


def vehicle_state(fcu) -> dict:
    """What the property compares: armed, mode, every parameter, every mission, signing key."""
    from autopilot.mission import TYPES
    key = fcu.signing.store.load(fcu.cfg.sysid) if fcu.signing is not None else None
    return {"armed": fcu.commander.armed, "mode": fcu.commander.mode.name, "params": fcu.params.as_dict(),
            "missions": {t: fcu.mission_store.items(t) for t in TYPES}, "current": fcu.mission_store.current,
            "key": None if key is None else hashlib.sha256(key).hexdigest()[:16]}


def make_vehicle(state_dir: Path | None):
    """An Fcu with no simulator behind it, a GCS link, frozen protocol clocks and a mission."""
    import airframes
    from autopilot.fcu import Fcu, FcuConfig
    from autopilot.mission import MISSION, MissionItem
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    _, sim = memory_pair("sim")
    fcu = Fcu(_airframe(airframes), FcuConfig(sysid=SYSID, compid=COMPID, state_dir=state_dir),
              MavEndpoint(sim, sysid=SYSID, compid=COMPID), [])
    fcu.commands.clock_s = fcu.missions.clock_s = lambda: 0.0
    if fcu.signing is not None:
        fcu.signing.unix_time_s = lambda: T0_UNIX_S
    gcs, vehicle_side = memory_pair("gcs", max_bytes=1 << 22)
    ep = MavEndpoint(vehicle_side, sysid=SYSID, compid=COMPID)
    fcu.add_link(ep)
    items = [MissionItem(seq=i, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=16,
                         x=473977420 + 100 * i, y=85455940, z=3.0) for i in range(3)]
    fcu.mission_store.replace(MISSION, items)
    return fcu, ep, gcs


_AIRFRAME = []


def _airframe(airframes):
    if not _AIRFRAME:
        _AIRFRAME.append(airframes.load("firefly", ""))
    return _AIRFRAME[0]


def check_vehicle_link(rng: Random, n_frames: int, *, signing: bool, state_root: Path, hostile: bool = False) -> Tally:
    """A vehicle on fuzzed frames against one on the good messages alone (see the module docstring).
    state_root: an empty folder for the signing vehicle's key and parameters. hostile: no intact
    frame (every frame damaged within its CRC, or garbage). Counters: forwarded (the good messages),
    changed (1 if the state is not what it was), changed_<part> (armed, mode, params, missions, ...)."""
    from autopilot.params import DEFINITIONS, ParamStore, with_defaults
    from common.mavlink_io import MavEndpoint
    from common.signing import DEFAULT_ACCEPT_UNSIGNED, KeyStore, frame_for_log
    what = f"vehicle link signing {'on' if signing else 'off'}"
    tally = Tally(what)
    state_dir = None
    if signing:
        KeyStore(state_root).save(SYSID, KEY)
        state_dir = state_root / f"vehicle{SYSID}"
    fcu, ep, gcs = make_vehicle(state_dir)
    ref, _, ref_gcs = make_vehicle(None)
    before = vehicle_state(fcu)
    delivered: list = []

    def tapped():
        msgs = MavEndpoint.receive(ep)
        delivered.extend(msgs)
        return msgs
    ep.receive = tapped
    senders = MavSenders(signing)
    oracle = SigningOracle()
    decoder = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
    units = stream_units(rng, n_frames, lambda r: senders.frame(r, lambda r2, m: vehicle_message(
        r2, m, setup_signing=m is not senders.signed)), b"\xfd", intact=0.0 if hostile else 0.4,
        covered=_crc_covered if hostile else None)
    forwarded = 0

    def step():
        nonlocal forwarded
        call(tally, what, fcu.spin)
        gcs.read()                                       # the vehicle's answers: not looked at
        for m in delivered:
            frame = bytes(m.get_msgbuf())
            try:
                same = decoder.decode(bytearray(frame))
            except Exception as exc:                      # noqa: BLE001 (pymavlink refuses with several types)
                raise PropertyFailed(f"{what}: the endpoint delivered a frame pymavlink refuses ({exc}): "
                                     f"{frame.hex()}") from None
            if same.get_type() != m.get_type():
                raise PropertyFailed(f"{what}: {m.get_type()} delivered from a {same.get_type()} frame")
            if signing and not (_signature_ok(frame, KEY) and oracle.fresh(frame)) \
                    and m.get_type() not in DEFAULT_ACCEPT_UNSIGNED:
                raise PropertyFailed(f"{what}: an unsigned, badly signed or replayed {m.get_type()} was delivered")
            if _addressed(m):
                ref_gcs.write(frame_for_log(frame) if _signed(frame) else frame)
                forwarded += 1
        delivered.clear()
        ref.spin()
        ref_gcs.read()

    for piece in chunks(rng, b"".join(u.data for u in units) + bytes(MAVLINK_MAX_FRAME), 600):
        gcs.write(piece)
        step()
    for _ in range(n_frames):                            # a SETUP_SIGNING ends a batch: the rest waits a spin
        if not ep._rx_pending:
            break
        step()
    after, expected = vehicle_state(fcu), vehicle_state(ref)
    expected["key"] = before["key"]
    for k in after:
        if after[k] != expected[k]:
            diff = after[k] if k != "params" else {n: v for n, v in after[k].items() if expected[k][n] != v}
            raise PropertyFailed(f"{what}: {k} is {diff!r:.300}, the good messages alone made it "
                                 f"{expected[k] if k != 'params' else {n: expected[k][n] for n in diff}!r:.300}")
    if fcu.handler_errors:
        raise PropertyFailed(f"{what}: {fcu.handler_errors} messages made a handler raise")
    if state_dir is not None:
        saved = ParamStore(with_defaults(DEFINITIONS, MAV_SYS_ID=SYSID), state_dir / "params.json").as_dict()
        if saved != after["params"]:
            raise PropertyFailed(f"{what}: the persisted parameters differ from those in force")
    tally.inputs += len(units)
    tally.refused += len(units) - forwarded
    changed = int(after != before)
    tally.count({**_mavlink_counts(ep), "forwarded": forwarded, "changed": changed, "hostile": int(hostile),
                 "hostile_changed": changed * hostile, **{f"changed_{k}": int(after[k] != before[k]) for k in after}})
    return tally
