"""Parameters: the store (types, ranges, persistence), the MAVLink parameter protocol against
real pymavlink peers (memory links and UDP on 127.0.0.1), and `sfly params` with
QGroundControl's .params format. Every loop is bounded by a deadline."""
from __future__ import annotations

import json
import logging
import math
import struct
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import development as mavlink

from autopilot.attitude import AttitudeControlGains
from autopilot.commander import CommanderConfig
from autopilot.param_service import ParamService, decode_param_value, encode_param_value
from autopilot.params import (DEFINITIONS, INT32, REAL32, STREAM_RATE_PARAMS, ParamDef, ParamError, ParamStore,
                              ParamValueError, UnknownParamError, attitude_gains_from_params,
                              commander_config_from_params, position_gains_from_params, stream_rates_from_params,
                              with_defaults)
from autopilot.position import PositionControlGains
from autopilot.telemetry import DEFAULT_RATES_HZ
from common.links import memory_pair, open_link
from common.mavlink_io import MavEndpoint
from tools import params_cli
from tools.params_cli import ParamClient, ParamsFileError, ParamRow, read_params_file, write_params_file

N = len(DEFINITIONS)
LONG_NAME = next(d.name for d in DEFINITIONS if len(d.name) == 16)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def int_bits(raw: float) -> int:
    return struct.unpack("<i", struct.pack("<f", raw))[0]


def float_bits(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", i))[0]


# --------------------------------------------------------------------------- definitions
def test_definitions_px4_names_units_and_defaults_from_the_controllers():
    names = [d.name for d in DEFINITIONS]
    assert len(names) == len(set(names))
    assert all(1 <= len(n) <= 16 for n in names)
    required = """MC_ROLL_P MC_PITCH_P MC_YAW_P MC_ROLLRATE_P MC_ROLLRATE_I MC_ROLLRATE_D MC_PITCHRATE_P
        MC_PITCHRATE_I MC_PITCHRATE_D MC_YAWRATE_P MC_YAWRATE_I MC_ROLLRATE_MAX MC_YAWRATE_MAX MPC_XY_P MPC_Z_P
        MPC_XY_VEL_P_ACC MPC_XY_VEL_I_ACC MPC_XY_VEL_D_ACC MPC_Z_VEL_P_ACC MPC_Z_VEL_I_ACC MPC_XY_VEL_MAX
        MPC_Z_VEL_MAX_UP MPC_Z_VEL_MAX_DN MPC_TILTMAX_AIR MPC_THR_MIN MPC_THR_MAX MPC_TKO_SPEED MPC_LAND_SPEED
        MIS_TAKEOFF_ALT NAV_ACC_RAD COM_DISARM_LAND COM_DISARM_PRFLT COM_OF_LOSS_T COM_OBL_ACT RTL_RETURN_ALT
        RTL_DESCEND_ALT BAT_LOW_THR BAT_CRIT_THR BAT_EMERGEN_THR COM_LOW_BAT_ACT COM_ARM_BAT_MIN SYS_FAILURE_EN
        MAV_SYS_ID EKF2_GYR_NOISE EKF2_ACC_NOISE""".split()
    assert not set(required) - set(names)
    store = ParamStore()
    att, pos, cmd = AttitudeControlGains(), PositionControlGains(), CommanderConfig()
    assert store.get("MC_ROLL_P") == att.kp_roll_pitch
    assert store.get("MC_ROLLRATE_MAX") == pytest.approx(math.degrees(att.rate_max_rp_rps))   # deg/s, as PX4
    assert store.get("MC_YAWRATE_MAX") == pytest.approx(math.degrees(att.rate_max_yaw_rps))
    assert store.get("MPC_TILTMAX_AIR") == pytest.approx(math.degrees(pos.tilt_max_rad))     # deg, as PX4
    assert store.get("MPC_XY_VEL_P_ACC") == pos.kp_vel_xy
    assert store.get("MPC_LAND_SPEED") == cmd.land_speed_mps
    assert store.get("COM_OF_LOSS_T") == 1.0                                               # PX4's default
    for name in ("SYS_FAILURE_EN", "MAV_SYS_ID", "COM_OBL_ACT", "COM_LOW_BAT_ACT"):
        assert store.definition(name).type == INT32 and isinstance(store.get(name), int)
    assert store.get("SYS_FAILURE_EN") == 0 and store.definition("SYS_FAILURE_EN").max == 1
    for d in DEFINITIONS:
        if d.name.endswith("_P") or d.name.endswith("_P_ACC"):
            assert d.min > 0, d.name                                                       # P gains > 0
        assert d.type in (REAL32, INT32) and d.min <= d.default <= d.max
    # one stream-rate parameter per default telemetry stream, in Hz, 0..100
    assert set(STREAM_RATE_PARAMS) == set(DEFAULT_RATES_HZ)
    for msg, p in STREAM_RATE_PARAMS.items():
        d = store.definition(p)
        assert p.startswith("SR_") and d.unit == "Hz" and (d.min, d.max) == (0.0, 100.0)
        assert d.default == DEFAULT_RATES_HZ[msg]
    assert stream_rates_from_params(store) == pytest.approx(DEFAULT_RATES_HZ)


def test_the_store_feeds_the_controllers_in_si_units():
    store = ParamStore()
    assert attitude_gains_from_params(store) == AttitudeControlGains()
    assert position_gains_from_params(store) == PositionControlGains()
    store.set("MPC_TILTMAX_AIR", 20.0)
    store.set("MC_ROLLRATE_MAX", 180.0)
    store.set("MPC_LAND_SPEED", 0.5)
    assert position_gains_from_params(store).tilt_max_rad == pytest.approx(math.radians(20.0))
    assert attitude_gains_from_params(store).rate_max_rp_rps == pytest.approx(math.radians(180.0))
    assert commander_config_from_params(store).land_speed_mps == 0.5


def test_bad_definitions_are_refused():
    with pytest.raises(ParamError, match="1..16"):
        ParamDef("SEVENTEEN_CHARS_X", REAL32, 1.0, 0.0, 2.0, "", "")
    with pytest.raises(ParamError, match="outside"):
        ParamDef("X", REAL32, 3.0, 0.0, 2.0, "", "")
    with pytest.raises(ParamError, match="bytewise"):
        ParamDef("X", INT32, 0, 0, 0x7fbfffff, "", "")        # a signalling-NaN bit pattern in range
    with pytest.raises(ParamError, match="twice"):
        ParamStore(DEFINITIONS + DEFINITIONS[:1])
    assert with_defaults(DEFINITIONS, MAV_SYS_ID=3)[[d.name for d in DEFINITIONS].index("MAV_SYS_ID")].default == 3
    with pytest.raises(ParamError):
        with_defaults(DEFINITIONS, MAV_SYS_ID=300)


# --------------------------------------------------------------------------- the store
def test_set_returns_the_value_in_force_and_refuses_with_one_line():
    store = ParamStore()
    seen = []
    store.on_change(lambda name, value: seen.append((name, value)))
    assert store.set("MC_ROLL_P", 6.5) == 6.5 and store.get("MC_ROLL_P") == 6.5
    v = store.set("SYS_FAILURE_EN", 1.0)                   # integral float: accepted as an int
    assert v == 1 and isinstance(v, int) and store.get("SYS_FAILURE_EN") == 1
    assert store.set("SYS_FAILURE_EN", False) == 0
    assert seen == [("MC_ROLL_P", 6.5), ("SYS_FAILURE_EN", 1), ("SYS_FAILURE_EN", 0)]
    for name, value, match in (("MC_ROLL_P", 99.0, "outside 0.1..30"), ("MC_ROLL_P", math.nan, "finite"),
                               ("MC_ROLL_P", math.inf, "finite"), ("MC_ROLL_P", "7", "not a number"),
                               ("MC_ROLL_P", None, "not a number"), ("SYS_FAILURE_EN", 0.5, "integer"),
                               ("SYS_FAILURE_EN", 2, "outside 0..1"), ("COM_OBL_ACT", -1, "outside")):
        with pytest.raises(ParamValueError, match=match) as exc:
            store.set(name, value)
        assert "\n" not in str(exc.value) and name in str(exc.value)
    with pytest.raises(UnknownParamError, match="NO_SUCH_PARAM"):
        store.set("NO_SUCH_PARAM", 1.0)
    assert store.get("MC_ROLL_P") == 6.5 and len(seen) == 3        # refusals change nothing
    # a bound sent as float32 is a hair outside the double bound: accepted, clamped
    assert store.set("MPC_THR_MAX", f32(0.95)) == pytest.approx(0.95)
    assert store.set("MPC_XY_VEL_D_ACC", f32(5.0)) == 5.0
    assert store.index_of("MC_ROLL_P") == 0 and store.by_index(0).name == "MC_ROLL_P"
    with pytest.raises(UnknownParamError):
        store.by_index(N)


def test_persisted_per_vehicle_and_restored(tmp_path):
    path = tmp_path / "vehicle1" / "params.json"
    store = ParamStore(DEFINITIONS, path)
    assert not path.exists()                                 # nothing to keep yet
    store.set("MC_ROLL_P", 6.0)
    store.set("SYS_FAILURE_EN", 1)
    assert json.loads(path.read_text()) == {"MC_ROLL_P": 6.0, "SYS_FAILURE_EN": 1}   # changed values only
    assert [p.name for p in path.parent.iterdir()] == ["params.json"]                # no temporary left
    again = ParamStore(DEFINITIONS, path)
    assert again.get("MC_ROLL_P") == 6.0 and again.get("SYS_FAILURE_EN") == 1
    assert again.as_dict() == store.as_dict()
    again.set("MC_ROLL_P", again.definition("MC_ROLL_P").default)       # back to the default: dropped
    assert json.loads(path.read_text()) == {"SYS_FAILURE_EN": 1}


def test_bad_entries_in_the_file_are_skipped_with_warnings(tmp_path, caplog):
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"MC_ROLL_P": 5.0, "NOT_OURS": 3, "MC_YAW_P": 1e6, "MPC_XY_P": "fast",
                                "SYS_FAILURE_EN": 0.5, "COM_OBL_ACT": 2}))
    with caplog.at_level(logging.WARNING):
        store = ParamStore(DEFINITIONS, path)
    assert store.get("MC_ROLL_P") == 5.0 and store.get("COM_OBL_ACT") == 2
    assert store.get("MC_YAW_P") == AttitudeControlGains().kp_yaw
    text = caplog.text
    for name in ("NOT_OURS", "MC_YAW_P", "MPC_XY_P", "SYS_FAILURE_EN"):
        assert name in text
    store.set("MC_ROLL_P", 4.0)
    assert json.loads(path.read_text())["NOT_OURS"] == 3     # kept for the software that knows it


@pytest.mark.parametrize("content", [b"{not json", b"[1, 2]", b"\xff\xfe\x00garbage", b""])
def test_a_corrupt_file_gives_one_warning_and_the_defaults(tmp_path, caplog, content):
    path = tmp_path / "p.json"
    path.write_bytes(content)
    with caplog.at_level(logging.WARNING):
        store = ParamStore(DEFINITIONS, path)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "p.json" in warnings[0].getMessage()
    assert store.as_dict() == ParamStore().as_dict()
    assert path.read_bytes() == content                      # untouched until a successful set
    with pytest.raises(ParamError):
        store.set("MC_ROLL_P", -1.0)
    assert path.read_bytes() == content
    store.set("MC_ROLL_P", 6.0)
    assert json.loads(path.read_text()) == {"MC_ROLL_P": 6.0}
    assert (tmp_path / "p.json.corrupt").read_bytes() == content


def test_a_file_that_cannot_be_written_is_logged_and_the_set_still_holds(tmp_path, caplog):
    path = tmp_path / "a_directory"
    path.mkdir()
    with caplog.at_level(logging.WARNING):
        store = ParamStore(DEFINITIONS, path)
        assert store.set("MC_ROLL_P", 6.0) == 6.0
    assert store.get("MC_ROLL_P") == 6.0
    assert any(r.levelno == logging.ERROR and "cannot write parameter file" in r.getMessage() for r in caplog.records)
    with pytest.raises(ParamError, match="cannot write"):
        store.persist()


# --------------------------------------------------------------------------- encoding
def test_int32_bytewise_encoding_round_trip():
    for v in (0, 1, 2, 255, 1000, -1, -(1 << 22), 0x7f800000, 21196, 123456789):
        raw = encode_param_value(v, INT32)
        assert int_bits(raw) == v                            # the int32's bytes, read as a float32
        assert decode_param_value(raw, INT32) == v
    assert encode_param_value(1, INT32) == pytest.approx(1.4e-45, rel=0.01)     # what MAVProxy/mavutil show
    assert decode_param_value(encode_param_value(200, mavlink.MAV_PARAM_TYPE_UINT8), mavlink.MAV_PARAM_TYPE_UINT8) == 200
    assert decode_param_value(encode_param_value(-5, mavlink.MAV_PARAM_TYPE_INT16), mavlink.MAV_PARAM_TYPE_INT16) == -5
    assert decode_param_value(0.25, REAL32) == 0.25
    with pytest.raises(ParamValueError):
        decode_param_value(1.0, mavlink.MAV_PARAM_TYPE_REAL64)
    with pytest.raises(ParamValueError):
        encode_param_value(300, mavlink.MAV_PARAM_TYPE_UINT8)


# --------------------------------------------------------------------------- the protocol, memory link
class Bench:
    """A GCS MavEndpoint (pymavlink encoder/decoder) and the vehicle's ParamService on a memory pair."""

    def __init__(self, store=None, clock=None, **kw):
        gcs_link, fcu_link = memory_pair("params")
        self.gcs = MavEndpoint(gcs_link, sysid=255, compid=190)
        self.fcu = MavEndpoint(fcu_link, sysid=1, compid=1)
        self.store = store or ParamStore()
        self.now = [0.0]
        self.svc = ParamService(self.store, 1, 1, clock_s=clock or (lambda: self.now[0]), **kw)
        self.handled = []

    def pump(self, service_calls: int = 1) -> list:
        for m in self.fcu.receive():
            self.handled.append(self.svc.handle(self.fcu, m))
        for _ in range(service_calls):
            self.svc.service(0)
        return self.gcs.receive()

    def request(self, msg, service_calls: int = 1) -> list:
        self.gcs.send(msg)
        return self.pump(service_calls)


def test_request_list_streams_every_parameter_once_with_count_and_index():
    b = Bench(burst=10, rate_hz=500.0)
    first = b.request(b.gcs.mav.param_request_list_encode(1, 1))
    assert b.handled == [True]
    assert len(first) == 10                                   # paced: one burst per service() call
    got = list(first)
    for _ in range(200):                                      # 10 ms of wall clock per call
        if len(got) >= N:
            break
        b.now[0] += 0.01
        got += b.pump()
    assert not b.svc.streaming
    assert [m.get_type() for m in got] == ["PARAM_VALUE"] * N
    assert [m.param_index for m in got] == list(range(N))     # no duplicates, none missing
    assert {m.param_count for m in got} == {N}
    assert [m.param_id for m in got] == list(b.store.names())
    for m in got:
        d = b.store.definition(m.param_id)
        assert m.param_type == d.type
        assert decode_param_value(m.param_value, m.param_type) == pytest.approx(d.default, rel=1e-7)
    assert b.svc.last_stream_s == pytest.approx((N - 10) / 500.0, abs=0.02)
    b.now[0] += 1.0
    assert b.pump() == []                                     # done: nothing more


def test_a_new_request_list_restarts_the_stream_and_hash_check_stops_it():
    b = Bench(burst=5)
    b.request(b.gcs.mav.param_request_list_encode(0, 0))      # broadcast target
    b.now[0] += 0.01
    b.pump()
    again = b.request(b.gcs.mav.param_request_list_encode(1, 0))
    assert [m.param_index for m in again] == [0, 1, 2, 3, 4]
    b.request(b.gcs.mav.param_set_encode(1, 1, b"_HASH_CHECK", 0.0, mavlink.MAV_PARAM_TYPE_UINT32))
    b.now[0] += 1.0
    assert b.pump() == [] and not b.svc.streaming


def test_messages_for_another_vehicle_are_not_ours():
    b = Bench()
    for msg in (b.gcs.mav.param_request_list_encode(2, 1), b.gcs.mav.param_request_read_encode(1, 50, b"MC_ROLL_P", -1),
                b.gcs.mav.param_set_encode(7, 0, b"MC_ROLL_P", 1.0, REAL32), b.gcs.mav.heartbeat_encode(6, 8, 0, 0, 0)):
        b.gcs.send(msg)
    b.now[0] += 1.0
    assert b.pump() == [] and b.handled == [False] * 4
    assert b.store.get("MC_ROLL_P") == AttitudeControlGains().kp_roll_pitch


def test_read_by_name_and_by_index_including_a_16_character_name():
    b = Bench()
    (m,) = b.request(b.gcs.mav.param_request_read_encode(1, 1, b"MPC_TILTMAX_AIR", -1))
    assert (m.param_id, m.param_index, m.param_count, m.param_type) == ("MPC_TILTMAX_AIR", b.store.index_of(
        "MPC_TILTMAX_AIR"), N, REAL32)
    assert m.param_value == pytest.approx(35.0)
    (m,) = b.request(b.gcs.mav.param_request_read_encode(1, 1, LONG_NAME.encode(), -1))
    assert m.param_id == LONG_NAME and m.param_index == b.store.index_of(LONG_NAME)
    raw = m.get_msgbuf()
    assert LONG_NAME.encode() in raw and LONG_NAME.encode() + b"\0" not in raw    # 16 chars, no NUL on the wire
    i = b.store.index_of("MAV_SYS_ID")
    (m,) = b.request(b.gcs.mav.param_request_read_encode(1, 1, b"ignored", i))
    assert m.param_id == "MAV_SYS_ID" and m.param_type == INT32 and int_bits(m.param_value) == 1


def test_unknown_name_or_index_gives_param_error_and_nothing_else():
    b = Bench()
    (m,) = b.request(b.gcs.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    assert m.get_type() == "PARAM_ERROR"
    assert (m.target_system, m.target_component, m.param_id, m.param_index, m.error) == (
        255, 190, "NO_SUCH_PARAM", -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
    (m,) = b.request(b.gcs.mav.param_request_read_encode(1, 1, b"", N))
    assert m.get_type() == "PARAM_ERROR" and m.param_index == N and m.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    (m,) = b.request(b.gcs.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, REAL32))
    assert m.get_type() == "PARAM_ERROR" and m.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST


def test_set_in_range_echoes_the_value_in_force_and_persists(tmp_path):
    path = tmp_path / "v1.json"
    b = Bench(ParamStore(DEFINITIONS, path))
    (m,) = b.request(b.gcs.mav.param_set_encode(1, 1, b"MC_ROLL_P", 6.3, REAL32))
    assert m.get_type() == "PARAM_VALUE" and m.param_id == "MC_ROLL_P"
    assert (m.param_index, m.param_count, m.param_type) == (0, N, REAL32)
    assert m.param_value == f32(6.3) == f32(b.store.get("MC_ROLL_P"))
    restored = ParamStore(DEFINITIONS, path)                  # a restart
    assert f32(restored.get("MC_ROLL_P")) == f32(6.3)
    # INT32 sent bytewise, as QGroundControl and MAVSDK send it
    (m,) = b.request(b.gcs.mav.param_set_encode(1, 1, b"SYS_FAILURE_EN", float_bits(1), INT32))
    assert m.param_type == INT32 and int_bits(m.param_value) == 1 and b.store.get("SYS_FAILURE_EN") == 1
    # ... and as pymavlink's param_set_send sends it by default: a plain float tagged REAL32
    (m,) = b.request(b.gcs.mav.param_set_encode(1, 1, b"COM_OBL_ACT", 2.0, REAL32))
    assert m.param_type == INT32 and int_bits(m.param_value) == 2 and b.store.get("COM_OBL_ACT") == 2
    assert ParamStore(DEFINITIONS, path).get("COM_OBL_ACT") == 2


def test_set_out_of_range_gives_param_error_and_the_unchanged_value_and_is_logged(caplog):
    b = Bench()
    before = b.store.get("MPC_XY_VEL_MAX")
    with caplog.at_level(logging.WARNING, logger="autopilot.param_service"):
        msgs = b.request(b.gcs.mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 250.0, REAL32))
    assert [m.get_type() for m in msgs] == ["PARAM_ERROR", "PARAM_VALUE"]
    err, val = msgs
    assert (err.param_id, err.error, err.target_system) == ("MPC_XY_VEL_MAX", mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE, 255)
    assert val.param_id == "MPC_XY_VEL_MAX" and val.param_value == f32(before) and b.store.get("MPC_XY_VEL_MAX") == before
    (rec,) = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert "MPC_XY_VEL_MAX" in rec.getMessage() and "250" in rec.getMessage() and "outside" in rec.getMessage()
    # NaN, a non-integral INT32, a cast-encoded int (7 -> bits of 7.0f: huge) and a 64-bit type: all refused
    for name, raw, ptype in ((b"MC_YAW_P", math.nan, REAL32), (b"COM_OBL_ACT", 1.5, REAL32),
                             (b"COM_OBL_ACT", 7.0, INT32), (b"MC_YAW_P", 1.0, mavlink.MAV_PARAM_TYPE_REAL64)):
        msgs = b.request(b.gcs.mav.param_set_encode(1, 1, name, raw, ptype))
        assert [m.get_type() for m in msgs] == ["PARAM_ERROR", "PARAM_VALUE"], name
    assert b.store.get("COM_OBL_ACT") == 1 and b.svc.refused == 5     # unchanged: hold (PX4 numbering)


def test_a_change_reaches_every_link():
    b = Bench()
    other_gcs, other_fcu = memory_pair("second")
    other = MavEndpoint(other_gcs, sysid=255, compid=191)
    other_ep = MavEndpoint(other_fcu, sysid=1, compid=1)
    other.send(other.mav.heartbeat_encode(6, 8, 0, 0, 0))     # the service learns links from their traffic
    for m in other_ep.receive():
        b.svc.handle(other_ep, m)
    b.request(b.gcs.mav.param_set_encode(1, 1, b"MPC_Z_P", 1.1, REAL32))
    (m,) = other.receive()
    assert m.get_type() == "PARAM_VALUE" and m.param_id == "MPC_Z_P" and m.param_value == f32(1.1)
    # with an explicit broadcast the FCU decides where it goes
    sent = []
    b.svc.broadcast = lambda build: sent.append(build(other_ep.mav))        # Fcu.broadcast's signature
    assert b.request(b.gcs.mav.param_set_encode(1, 1, b"MPC_Z_P", 1.2, REAL32)) == []
    assert sent[0].param_id == "MPC_Z_P"


def test_garbage_never_crashes_the_service():
    b = Bench()
    for name in (b"\xff\xfe\xfd", b"", b"A" * 16, b"MC_ROLL_P\x00junk"):
        b.request(b.gcs.mav.param_set_encode(1, 1, name, 1.0, REAL32))
        b.request(b.gcs.mav.param_request_read_encode(1, 1, name, -1))
    b.request(b.gcs.mav.param_request_read_encode(1, 1, b"", 32767))
    b.request(b.gcs.mav.param_set_encode(1, 1, b"MC_ROLL_P", 1.0, 200))       # no such MAV_PARAM_TYPE
    assert b.store.get("MC_ROLL_P") == 1.0                 # "MC_ROLL_P\0junk" is MC_ROLL_P


# --------------------------------------------------------------------------- the .params format
def test_params_file_round_trip_and_qgc_header(tmp_path):
    store = ParamStore()
    store.set("MC_ROLL_P", 6.3)
    rows = [ParamRow(1, 1, d.name, store.get(d.name), d.type) for d in store]
    path = tmp_path / "v.params"
    write_params_file(path, rows, sysid=1)
    lines = path.read_text().splitlines()
    assert lines[0] == "# Onboard parameters for Vehicle 1"
    assert "# Vehicle-Id Component-Id Name Value Type" in lines
    body = [ln for ln in lines if not ln.startswith("#")]
    assert len(body) == N and all(len(ln.split("\t")) == 5 for ln in body)
    assert "1\t1\tSYS_FAILURE_EN\t0\t6" in body
    assert "1\t1\tMC_ROLLRATE_MAX\t220.000000000000000000\t9" in body          # QGC's 18 decimals
    back = {r.name: r for r in read_params_file(path)}
    assert {n: r.value for n, r in back.items()} == store.as_dict()            # exact
    assert back["SYS_FAILURE_EN"].type == 6 and isinstance(back["SYS_FAILURE_EN"].value, int)


@pytest.mark.parametrize("line, match", [
    ("1\t1\tMC_ROLL_P\t7.0", "expected 5 tab-separated fields"),
    ("1\t1\tMC_ROLL_P\tseven\t9", "not a number"),
    ("1\t1\tMC_ROLL_P\tnan\t9", "finite"),
    ("x\t1\tMC_ROLL_P\t7\t9", "Vehicle-Id 'x' is not an integer"),
    ("1\t1\tA_VERY_LONG_PARAMETER\t7\t9", "1..16"),
    ("1\t1\tSYS_FAILURE_EN\t0.5\t6", "not an integer"),
    ("1\t1\tMC_ROLL_P\t7\t11", "outside 1..10"),
    ("1\t1\tMC_ROLL_P\t7\t8", "not supported"),
    ("1\t1\tMPC_Z_P\t1\t9", "appears again"),
])
def test_a_malformed_params_line_is_named(tmp_path, line, match):
    path = tmp_path / "bad.params"
    path.write_text("# Onboard parameters for Vehicle 1\n#\n\n1\t1\tMPC_Z_P\t1.5\t9\n" + line + "\n")
    with pytest.raises(ParamsFileError, match=match) as exc:
        read_params_file(path)
    assert f"bad.params:5:" in str(exc.value) and "\n" not in str(exc.value)


# --------------------------------------------------------------------------- sfly params, offline
def test_cli_export_and_import_on_a_state_file(tmp_path, capsys):
    state = tmp_path / "vehicle1.json"
    ParamStore(DEFINITIONS, state).set("MPC_XY_P", 0.9)
    out = tmp_path / "v.params"
    assert params_cli.main(["export", str(out), "--state", str(state)]) == 0
    rows = {r.name: r for r in read_params_file(out)}
    assert rows["MPC_XY_P"].value == 0.9 and len(rows) == N
    # edit two values, import into a fresh vehicle's state
    text = out.read_text().replace("MPC_XY_P\t0.900000000000000022", "MPC_XY_P\t1.1")
    text = text.replace("SYS_FAILURE_EN\t0\t", "SYS_FAILURE_EN\t1\t")
    out.write_text(text)
    fresh = tmp_path / "vehicle2.json"
    assert params_cli.main(["import", str(out), "--state", str(fresh)]) == 0
    restored = ParamStore(DEFINITIONS, fresh)
    assert restored.get("MPC_XY_P") == 1.1 and restored.get("SYS_FAILURE_EN") == 1
    assert json.loads(fresh.read_text()) == {"MPC_XY_P": 1.1, "SYS_FAILURE_EN": 1}   # defaults stay implicit
    # refused values: reported with their reasons, exit status 1, the rest applied
    out.write_text(text.replace("MPC_XY_P\t1.1", "MPC_XY_P\t99") + "1\t1\tNO_SUCH_PARAM\t1\t9\n")
    capsys.readouterr()
    assert params_cli.main(["import", str(out), "--state", str(fresh)]) == 1
    err = capsys.readouterr().err
    assert "MPC_XY_P: 99 outside" in err and "NO_SUCH_PARAM" in err
    assert ParamStore(DEFINITIONS, fresh).get("MPC_XY_P") == 1.1


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.params"
    bad.write_text("1\t1\tMC_ROLL_P\n")
    assert params_cli.main(["import", str(bad), "--state", str(tmp_path / "s.json")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.params:1:" in err
    assert params_cli.main(["export", str(tmp_path / "x.params"), "--state", str(tmp_path / "none.json")]) == 1
    assert "no such parameter state file" in capsys.readouterr().err
    assert params_cli.main(["import", str(tmp_path / "missing.params"), "--link", "bogus:1"]) == 1
    assert "missing.params" in capsys.readouterr().err


# --------------------------------------------------------------------------- live links
class ServedVehicle:
    """A ParamService behind a link, serviced by a small loop in a thread (as the FCU would)."""

    def __init__(self, link, store=None, sysid=1):
        self.ep = MavEndpoint(link, sysid=sysid, compid=1)
        self.store = store or ParamStore()
        self.svc = ParamService(self.store, sysid, 1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.ep.wait(0.002)
            for m in self.ep.receive():
                self.svc.handle(self.ep, m)
            self.svc.service(0)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=2.0)
        assert not self._thread.is_alive()
        self.ep.close()


class LossyLink:
    """Drops the n-th, 2n-th, ... write of the first pass over the list (PARAM_VALUE frames)."""

    def __init__(self, link, every: int, budget: int):
        self._link, self.every, self.budget, self.count, self.dropped = link, every, budget, 0, 0

    def write(self, data: bytes) -> None:
        self.count += 1
        if self.count <= self.budget and self.count % self.every == 0:
            self.dropped += 1
            return
        self._link.write(data)

    def __getattr__(self, name):
        return getattr(self._link, name)


def test_fetch_all_retries_the_indices_that_were_lost():
    gcs_link, fcu_link = memory_pair("lossy")
    lossy = LossyLink(fcu_link, every=4, budget=N)
    with ServedVehicle(lossy) as v:
        v.store.set("MC_YAW_P", 2.5)
        client = ParamClient(MavEndpoint(gcs_link, sysid=255, compid=190))
        rows = client.fetch_all(timeout_s=5.0)
    assert lossy.dropped == N // 4
    assert [r.name for r in rows] == list(v.store.names())
    assert rows[v.store.index_of("MC_YAW_P")].value == 2.5 and client.target_sysid == 1


def test_fetch_all_names_a_silent_vehicle():
    gcs_link, _fcu_link = memory_pair("silent")
    client = ParamClient(MavEndpoint(gcs_link, sysid=255, compid=190), target_sysid=3)
    t0 = time.monotonic()
    with pytest.raises(params_cli.SflyError, match="no answer to PARAM_REQUEST_LIST from vehicle 3"):
        client.fetch_all(timeout_s=0.3)
    assert time.monotonic() - t0 < 2.0


def test_cli_export_and_import_over_udp(tmp_path, udp_port, capsys):
    with ServedVehicle(open_link(f"udpin:127.0.0.1:{udp_port}")) as v:
        v.store.set("MC_PITCH_P", 6.0)
        out = tmp_path / "live.params"
        t0 = time.monotonic()
        assert params_cli.main(["export", str(out), "--link", f"udpout:127.0.0.1:{udp_port}", "--timeout", "5"]) == 0
        assert time.monotonic() - t0 < 5.0
        rows = {r.name: r for r in read_params_file(out)}
        assert len(rows) == N and rows["MC_PITCH_P"].value == 6.0 and rows["MC_PITCH_P"].type == REAL32
        assert rows["SYS_FAILURE_EN"].value == 0 and rows["SYS_FAILURE_EN"].type == INT32
        assert {r.sysid for r in rows.values()} == {1} and {r.compid for r in rows.values()} == {1}
        # change two, break one, and import back
        text = out.read_text().replace("SYS_FAILURE_EN\t0\t", "SYS_FAILURE_EN\t1\t")
        text = text.replace("MPC_Z_P\t1.5", "MPC_Z_P\t1.25").replace("MC_YAW_P\t3.0", "MC_YAW_P\t300.0")
        out.write_text(text + "1\t1\tNOT_ON_VEHICLE\t1\t6\n")
        capsys.readouterr()
        rc = params_cli.main(["import", str(out), "--link", f"udpout:127.0.0.1:{udp_port}"])
        cap = capsys.readouterr()
        assert rc == 1
        assert "MC_YAW_P: VALUE_OUT_OF_RANGE, value in force 3" in cap.err
        assert "NOT_ON_VEHICLE: the vehicle has no such parameter" in cap.err
        assert cap.err.count("refused") == 2 and f"set {N - 1} of {N + 1} parameters on vehicle 1, 2 refused" in cap.out
        assert v.store.get("SYS_FAILURE_EN") == 1 and v.store.get("MPC_Z_P") == 1.25 and v.store.get("MC_YAW_P") == 3.0


def test_pymavlink_param_fetch_all_fills_its_cache_over_udp(udp_port):
    with ServedVehicle(open_link(f"udpin:127.0.0.1:{udp_port}")) as v:
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udp_port}", source_system=255, source_component=190)
        try:
            conn.param_fetch_all()                                   # target 0/0: any vehicle
            deadline = time.monotonic() + 5.0
            cache = {}
            while time.monotonic() < deadline and len(cache) < N:
                conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                cache = conn.param_state.get((1, 1), None)
                cache = cache.params if cache is not None else {}
            assert set(cache) == set(v.store.names())
            for name, raw in cache.items():
                d = v.store.definition(name)
                if d.type == INT32:
                    assert int_bits(raw) == v.store.get(name)        # mavutil keeps the raw bytewise float
                else:
                    assert raw == f32(v.store.get(name))
            # and a set the way a pymavlink script does it
            conn.param_set_send("MPC_XY_VEL_MAX", 4.0)
            echo = None
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and echo is None:
                m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                if m is not None and m.param_id == "MPC_XY_VEL_MAX":
                    echo = m
            assert echo is not None and echo.param_value == 4.0 and v.store.get("MPC_XY_VEL_MAX") == 4.0
        finally:
            conn.close()
