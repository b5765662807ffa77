"""Faster MAVLink 2 packing and decoding, byte for byte and field for field pymavlink's.

pymavlink's generic ``MAVLink_message._pack`` and ``MAVLink.decode`` work out each message's
layout (field order, arrays, strings) on every call and build helper objects on the way; at the
1 kHz HIL rate that was about 25 us of every tick. Here the layout of each message type is
worked out once (`_layout`), from the same class attributes pymavlink's own code reads, and a
frame is packed or decoded with one precompiled struct and fastcrc's CRC, as pymavlink does.

Only the plain case is taken: an unsigned MAVLink 2 frame, without a send callback. Anything
else (signing, MAVLink 1, a malformed frame, a bad CRC, a field that does not pack) returns
None and the caller uses pymavlink itself, so errors and counters stay pymavlink's.
`tests/test_mavcodec.py` checks every message type of the dialect against pymavlink.
"""
from __future__ import annotations

import inspect
import struct

from pymavlink.dialects.v20 import development as mavlink

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_MAGIC_V2 = mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_crc16 = mavlink.mcrf4xx
_Header = mavlink.MAVLink_header


class _Layout:
    """One message type's wire layout: the struct, the fields in wire order (for packing) and
    in declaration order with their positions in the unpacked tuple (for decoding)."""

    __slots__ = ("cls", "msgid", "crc_extra", "crc_extra_b", "unpacker", "size", "wire", "wire_args", "fields",
                 "plain", "plain_names", "base")

    def __init__(self, cls) -> None:
        self.cls = cls
        self.msgid = cls.id
        self.crc_extra = cls.crc_extra
        self.crc_extra_b = bytes((cls.crc_extra,))
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        if not _standard_init(cls):
            raise ValueError("a constructor that does more than store its fields")
        lengths, arrays = cls.lengths, cls.array_lengths
        zero = cls.unpacker.unpack(bytes(self.size))
        # packing: (name, n) in wire order; n = 0 for one item (a number or a char array's bytes)
        self.wire = []
        starts = []
        k = 0
        for name, n, a in zip(cls.ordered_fieldnames, lengths, arrays):
            starts.append(k)
            if n == 1 and a == 1:
                raise ValueError("a one-element array")          # pymavlink's own handling is ambiguous
            self.wire.append((name, n if n > 1 else 0))
            k += n
        # the same, by position among the constructor's arguments (declaration order)
        self.wire_args = [(cls.fieldnames.index(name), n) for name, n in self.wire]
        # decoding: (name, start, n, is_bytes) in declaration order, as MAVLink.decode assembles them
        self.fields = []
        for i, order in enumerate(cls.orders):
            start, n = starts[order], lengths[order]
            is_bytes = isinstance(zero[start], bytes)
            self.fields.append((cls.fieldnames[i], start, 1 if is_bytes else n, is_bytes))
        self.plain = all(n == 1 and not b for _, _, n, b in self.fields)
        # plain: every field one item, so the unpacked tuple is the fields in wire order
        self.plain_names = tuple(name for name, _ in self.wire) if self.plain else ()
        self.base = {"_fieldnames": cls.fieldnames, "_type": cls.msgname, "_signed": False, "_link_id": None,
                     "_instances": None, "_instance_field": cls.instance_field,
                     "_instance_offset": cls.instance_offset}


def _standard_init(cls) -> bool:
    """Whether cls.__init__ only stores its arguments as fields, as the generator writes most
    of them (some turn a char array into text and keep the raw bytes beside it)."""
    try:
        lines = inspect.getsource(cls.__init__).splitlines()
    except (OSError, TypeError):
        return False
    allowed = {"MAVLink_message.__init__(self, %s.id, %s.msgname)" % (cls.__name__, cls.__name__)}
    allowed |= {"self.%s = %s.%s" % (a, cls.__name__, a[1:]) for a in ("_fieldnames", "_instance_field",
                                                                       "_instance_offset")}
    allowed |= {"self.%s = %s" % (f, f) for f in cls.fieldnames}
    body = [ln.strip() for ln in lines[1:] if ln.strip()]
    if not lines or not lines[0].strip().startswith("def __init__("):
        return False
    return all(ln in allowed for ln in body)


_by_class: dict[type, _Layout | None] = {}
_by_id: dict[int, _Layout | None] = {}


def _layout(cls) -> _Layout | None:
    try:
        return _by_class[cls]
    except KeyError:
        pass
    try:
        lay = _Layout(cls)
    except Exception:
        lay = None
    _by_class[cls] = lay
    if lay is not None:
        _by_id[lay.msgid] = lay
    return lay


def _layout_for_id(msgid: int) -> _Layout | None:
    try:
        return _by_id[msgid]
    except KeyError:
        cls = mavlink.mavlink_map.get(msgid)
        lay = _layout(cls) if cls is not None else None
        _by_id[msgid] = lay
        return lay


def _frame(mav: mavlink.MAVLink, lay: _Layout, payload: bytes) -> tuple[bytes, bytes, int]:
    """(frame, trimmed payload, CRC) of a MAVLink 2 frame with mav's sequence number and ids."""
    payload = payload.rstrip(b"\x00") or payload[:1]        # MAVLink 2 trims trailing zeros, keeps one byte
    msgid = lay.msgid
    body = _HEADER.pack(_MAGIC_V2, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                        msgid & 0xFFFF, msgid >> 16) + payload
    crc = _crc16(bytes((lay.crc_extra,)), _crc16(body[1:], 0xFFFF))
    return body + _CRC.pack(crc), payload, crc


def pack(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes | None:
    """The frame ``mav.send(msg)`` would write (with mav's sequence number and ids), with the
    same side effects on msg (_payload, _header, _msgbuf, _crc); None when pymavlink must do it.
    The caller advances mav.seq and the counters as MAVLink.send does."""
    if mav.signing.sign_outgoing or mav.send_callback is not None:
        return None
    lay = _layout(type(msg))
    if lay is None:
        return None
    d = msg.__dict__
    payload = _payload(lay, lay.wire, d)
    if payload is None:
        return None
    frame, payload, crc = _frame(mav, lay, payload)
    d["_payload"] = payload
    h = _new(_Header)
    h.__dict__.update(mlen=len(payload), seq=mav.seq, srcSystem=mav.srcSystem, srcComponent=mav.srcComponent,
                      msgId=lay.msgid, incompat_flags=0, compat_flags=0)
    d["_header"] = h
    d["_msgbuf"] = bytearray(frame)
    d["_crc"] = crc
    return frame


def pack_args(mav: mavlink.MAVLink, cls, args) -> bytes | None:
    """The frame ``mav.send(cls(*args))`` would write, without making the message: for the few
    messages sent at every HIL exchange. None when pymavlink must do it (as `pack`)."""
    if mav.signing.sign_outgoing or mav.send_callback is not None:
        return None
    lay = _layout(cls)
    if lay is None:
        return None
    payload = _payload(lay, lay.wire_args, args)
    return None if payload is None else _frame(mav, lay, payload)[0]


def _payload(lay: _Layout, wire, source) -> bytes | None:
    """The untrimmed payload of the fields `source[key]` for (key, n) in `wire` (the wire order;
    n items of an array, 0 for one value); None if a field does not pack."""
    values = []
    try:
        for key, n in wire:
            v = source[key]
            if n:
                part = v[:n]
                if len(part) != n:
                    return None
                values.extend(part)
            else:
                values.append(v)
        return lay.unpacker.pack(*values)
    except Exception:
        return None


def crc_ok(frame: bytearray) -> bool:
    """Whether a whole MAVLink 1 or 2 frame (signed or not) passes its CRC, CRC_EXTRA included (so
    its message id is known): what ``MAVLink.decode`` checks first, at a fraction of the cost."""
    v2 = frame[0] == _MAGIC_V2
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16 if v2 else frame[5]
    cls = mavlink.mavlink_map.get(msgid)
    end = (10 if v2 else 6) + frame[1]
    if cls is None or len(frame) < end + 2:
        return False
    return _crc16(bytes((cls.crc_extra,)), _crc16(bytes(frame[1:end]), 0xFFFF)) == frame[end] | frame[end + 1] << 8


def decode(frame: bytearray) -> mavlink.MAVLink_message | None:
    """The message ``MAVLink.decode(frame)`` returns for a whole unsigned MAVLink 2 frame whose
    CRC checks; None for anything else (pymavlink then decodes it, or says why not)."""
    n = len(frame)
    if n < 12 or frame[0] != _MAGIC_V2 or frame[2] or frame[3]:
        return None
    mlen = frame[1]
    if mlen != n - 12:
        return None
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    lay = _by_id.get(msgid) if msgid in _by_id else _layout_for_id(msgid)
    if lay is None:
        return None
    crc = frame[-2] | frame[-1] << 8
    if _crc16(lay.crc_extra_b, _crc16(frame[1:-2], 0xFFFF)) != crc:
        return None
    size = lay.size
    try:
        if mlen < size:                                        # trimmed trailing zeros put back
            t = lay.unpacker.unpack(frame[10:-2] + bytes(size - mlen))
        else:                                                  # (bytes beyond the layout are not read)
            t = lay.unpacker.unpack_from(frame, 10)
    except struct.error:
        return None
    cls = lay.cls
    m = cls.__new__(cls)
    d = m.__dict__
    d.update(lay.base)
    if lay.plain:
        d.update(zip(lay.plain_names, t))
    else:
        for name, start, n, is_bytes in lay.fields:
            if is_bytes:
                d[name] = t[start].rstrip(b"\x00")
            elif n == 1:
                d[name] = t[start]
            else:
                d[name] = list(t[start:start + n])
    d["_msgbuf"] = frame
    d["_payload"] = frame[6:-2]             # sic: pymavlink's decode slices from 6 for MAVLink 2 too
    d["_crc"] = crc
    h = _new(_Header)                       # (MAVLink_header.__init__'s seven attributes, without the call)
    h.__dict__.update(mlen=mlen, seq=frame[4], srcSystem=frame[5], srcComponent=frame[6], msgId=msgid,
                      incompat_flags=0, compat_flags=0)
    d["_header"] = h
    return m


_new = object.__new__
