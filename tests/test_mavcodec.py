"""common/mavcodec.py against pymavlink itself: every message type of the dialect, packed and
decoded, with random values, zeros (MAVLink 2's trimmed payloads) and broken frames."""
from __future__ import annotations

import random
import struct

import pytest
from pymavlink.dialects.v20 import development as mavlink

from common import mavcodec
from common.links import memory_pair
from common.mavlink_io import MavEndpoint

_INT = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
        "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
        "int64_t": (-2**63, 2**63 - 1)}


def _value(rng: random.Random, ftype: str, n: int, zero: bool):
    if ftype == "char":
        if zero:
            return b""
        return bytes(rng.randrange(1, 128) for _ in range(rng.randrange(0, n + 1)))
    def one():
        if zero:
            return 0.0 if ftype in ("float", "double") else 0
        if ftype == "float":
            return struct.unpack("<f", struct.pack("<f", rng.uniform(-1e4, 1e4)))[0]
        if ftype == "double":
            return rng.uniform(-1e9, 1e9)
        lo, hi = _INT[ftype]
        return rng.randint(lo, hi)
    return [one() for _ in range(n)] if n else one()


def _message(cls, rng: random.Random, zero_share: float):
    args = [_value(rng, ftype, n, rng.random() < zero_share)
            for ftype, n in zip(cls.fieldtypes, _declared_array_lengths(cls))]
    return cls(*args)


def _declared_array_lengths(cls):
    """array_lengths is in wire order; the constructor takes the fields in declaration order."""
    return [cls.array_lengths[o] for o in cls.orders]


def _state(msg) -> dict:
    d = dict(msg.__dict__)
    d["_header"] = dict(msg._header.__dict__)
    return d


CLASSES = sorted(mavlink.mavlink_map.values(), key=lambda c: c.id)


def test_every_message_type_packs_and_decodes_as_pymavlink_does():
    rng = random.Random(7)
    ref_mav = mavlink.MAVLink(None, srcSystem=17, srcComponent=190)
    our_mav = mavlink.MAVLink(None, srcSystem=17, srcComponent=190)
    decoder = mavlink.MAVLink(None)
    fast = 0
    for cls in CLASSES:
        for trial, zero_share in enumerate((0.0, 0.5, 1.0, 0.2)):
            state = rng.getstate()
            ref_msg = _message(cls, rng, zero_share)
            rng.setstate(state)
            our_msg = _message(cls, rng, zero_share)
            ref_mav.seq = our_mav.seq = rng.randrange(256)
            ref = ref_msg.pack(ref_mav)
            ours = mavcodec.pack(our_mav, our_msg)
            if ours is not None:
                fast += 1
                assert ours == ref, cls.msgname
                assert _state(our_msg) == _state(ref_msg), cls.msgname
            expected = decoder.decode(bytearray(ref))
            got = mavcodec.decode(bytearray(ref))
            if got is None:
                assert ours is None, cls.msgname      # one layout serves both ways
                continue
            assert type(got) is type(expected)
            assert _state(got) == _state(expected), cls.msgname
            assert got.to_dict() == expected.to_dict()
    # all but the types whose constructors turn char arrays into text (31 of 217 in pymavlink 2.4.50)
    assert fast >= 0.8 * 4 * len(CLASSES)
    for name in ("HIL_SENSOR", "HIL_ACTUATOR_CONTROLS", "HIL_STATE_QUATERNION", "ODOMETRY", "HIL_GPS",
                 "HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "COMMAND_LONG", "MISSION_ITEM_INT"):
        assert mavcodec._layout(getattr(mavlink, f"MAVLink_{name.lower()}_message")) is not None, name


def test_what_it_does_not_take_goes_to_pymavlink():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytearray(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav))
    assert mavcodec.decode(frame) is not None
    bad = bytearray(frame)
    bad[-1] ^= 0xFF                                  # CRC
    assert mavcodec.decode(bad) is None
    assert mavcodec.decode(frame[:-1]) is None       # cut short
    assert mavcodec.decode(bytearray(b"\xfd\x01")) is None
    unknown = bytearray(frame)
    unknown[7] = 0xFE                                # no such message id: pymavlink says MAVLink_unknown
    assert mavcodec.decode(unknown) is None
    v1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    assert mavcodec.decode(bytearray(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav, force_mavlink1=True))) is None
    signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signed.signing.secret_key = bytes(32)
    signed.signing.sign_outgoing = True
    msg = signed.heartbeat_encode(2, 3, 0, 0, 4)
    assert mavcodec.pack(signed, msg) is None        # signing: pymavlink signs
    assert mavcodec.decode(bytearray(msg.pack(signed))) is None
    short = mav.hil_actuator_controls_encode(1, [0.0] * 4, 0, 0)     # fewer controls than the 16 it packs
    assert mavcodec.pack(mav, short) is None
    with pytest.raises(IndexError):
        short.pack(mav)                              # and pymavlink says why


def test_endpoint_sequence_counters_and_bytes_unchanged():
    """Through MavEndpoint: the sequence number, pymavlink's counters and the bytes on the link
    are what pymavlink's MAVLink.send gives."""
    a, b = memory_pair()
    ep = MavEndpoint(a, sysid=3, compid=1)
    ref = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    expected = b""
    for i in range(300):
        msg = ep.mav.hil_sensor_encode(i, 0.1 * i, 0.0, -9.8, 0.01, 0.0, 0.0, 0.2, 0.0, 0.4, 1013.0, 0.0, 12.0,
                                       20.0, 0x1FFF, 0)
        ep.send(msg)
        expected += ref.hil_sensor_encode(i, 0.1 * i, 0.0, -9.8, 0.01, 0.0, 0.0, 0.2, 0.0, 0.4, 1013.0, 0.0, 12.0,
                                          20.0, 0x1FFF, 0).pack(ref)
        ref.seq = (ref.seq + 1) % 256
    assert b.read() == expected
    assert ep.mav.seq == 300 % 256 and ep.mav.total_packets_sent == 300
    assert ep.mav.total_bytes_sent == len(expected)
    rx = MavEndpoint(b, sysid=4, compid=1)
    a.write(expected)
    msgs = rx.receive()
    assert [m.time_usec for m in msgs] == list(range(300))
    assert rx.rx_bad_crc == 0


def test_pack_args_gives_the_bytes_of_the_message_it_does_not_make():
    """mavcodec.pack_args (MavEndpoint.send_args, the HIL exchange's messages) against pymavlink
    packing cls(*args), on every message type of the dialect."""
    rng = random.Random(11)
    ref_mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    our_mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    fast = 0
    for cls in CLASSES:
        for zero_share in (0.0, 0.5, 1.0):
            args = [_value(rng, ftype, n, rng.random() < zero_share)
                    for ftype, n in zip(cls.fieldtypes, _declared_array_lengths(cls))]
            ref_mav.seq = our_mav.seq = rng.randrange(256)
            ref = bytes(cls(*args).pack(ref_mav))
            got = mavcodec.pack_args(our_mav, cls, args)
            if got is not None:
                fast += 1
                assert got == ref, cls.msgname
            elif cls.msgname in ("HIL_SENSOR", "HIL_ACTUATOR_CONTROLS"):
                raise AssertionError(f"{cls.msgname}: not packed by pack_args")
    assert fast >= 0.8 * 3 * len(CLASSES)              # as pack: not the types whose constructors make text


def test_send_args_writes_what_send_writes(tmp_path):
    """Over a real memory link, with a tlog: the same frames, sequence numbers and counters."""
    from common.tlog import TlogWriter
    from pymavlink import mavutil
    got = {}
    for way in ("send", "send_args"):
        a, b = memory_pair(way)
        tlog = TlogWriter(tmp_path / f"{way}.tlog")
        ep = MavEndpoint(a, sysid=1, compid=1, tlog=tlog, clock_us=lambda: 1_000_000)
        for k in range(300):
            args = (k * 1000, [0.001 * k] * 16, 129, 1)
            if way == "send":
                ep.send(mavlink.MAVLink_hil_actuator_controls_message(*args))
            else:
                ep.send_args(mavlink.MAVLink_hil_actuator_controls_message, *args)
        tlog.close()
        got[way] = (b.read(), ep.mav.seq, ep.mav.total_packets_sent, ep.mav.total_bytes_sent, ep.tx_messages)
        m = mavutil.mavlink_connection(str(tmp_path / f"{way}.tlog"))
        n = 0
        while m.recv_match() is not None:
            n += 1
        assert n == 300
    assert got["send"] == got["send_args"]
    assert (tmp_path / "send.tlog").read_bytes() == (tmp_path / "send_args.tlog").read_bytes()
