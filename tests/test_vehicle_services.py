"""The vehicle link's micro-services in simulation time: a GCS endpoint on a memory link,
real pymavlink encoding both ways, the full closed loop underneath."""
import dataclasses
import math
import struct

import pytest
from pymavlink.dialects.v20 import development as mavlink

from autopilot.modes import FlightMode
from common.config import Scenario
from common.links import memory_pair
from common.mavlink_extra import MAVLINK_MSG_ID_PROTOCOL_VERSION
from common.mavlink_io import MavEndpoint
from tools.sim import Simulation

NAN = math.nan


class Gcs:
    """A ground station on its own link to vehicle 1, stepping the simulation itself."""

    def __init__(self, scenario=None):
        sc = scenario or dataclasses.replace(Scenario(), plan=())
        self.sim = Simulation(sc, gcs_url=None, speed=0)
        a, b = memory_pair("gcs")
        self.fcu = self.sim.vehicles[0].fcu
        self.fcu_ep = MavEndpoint(b, sysid=1, compid=1)
        self.fcu.add_link(self.fcu_ep)
        self.ep = MavEndpoint(a, sysid=255, compid=190)
        self.mav = self.ep.mav
        self.inbox: list = []

    @property
    def t_s(self) -> float:
        return self.sim.t_us * 1e-6

    def step(self, dt_s: float):
        self.sim.run(self.t_s + dt_s)
        self.inbox.extend(self.ep.receive())

    def take(self, kind: str) -> list:
        got = [m for m in self.inbox if m.get_type() == kind]
        self.inbox = [m for m in self.inbox if m.get_type() != kind]
        return got

    def command(self, cmd, *params, confirmation=0):
        params = list(params) + [0.0] * (7 - len(params))
        self.ep.send(self.mav.command_long_encode(1, 1, cmd, confirmation, *params))
        self.step(0.02)
        acks = [m for m in self.take("COMMAND_ACK") if m.command == cmd]
        assert len(acks) == 1, acks
        return acks[0].result

    def texts(self) -> list[str]:
        return [m.text for m in self.take("STATUSTEXT")]

    def heartbeat(self):
        self.take("HEARTBEAT")
        self.step(1.05)
        return self.take("HEARTBEAT")[-1]

    def takeoff(self, height=2.0):
        self.step(1.0)
        assert self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        alt = self.sim.vehicles[0].home.alt_amsl_m + height
        assert self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, alt) == mavlink.MAV_RESULT_ACCEPTED
        self.step(height / 0.8 + 4.0)

    @property
    def p_true(self):
        return self.sim.vehicles[0].bridge.state.p_ned_m

    def stream_position_target(self, seconds, rate_hz, frame, mask, *vals):
        x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate = (list(vals) + [0.0] * 11)[:11]
        for _ in range(int(seconds * rate_hz)):
            self.ep.send(self.mav.set_position_target_local_ned_encode(
                self.fcu.time_boot_ms, 1, 1, frame, mask, x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate))
            self.step(1.0 / rate_hz)


POS_ONLY = 0b0000_1101_1111_1000 & ~0x400       # position + yaw: ignore velocity, accel, yaw rate
VEL_ONLY = 0b0000_1101_1100_0111 & ~0x400       # velocity + yaw


def test_heartbeat_identity_and_px4_mode_encoding():
    g = Gcs()
    hb = g.heartbeat()
    assert hb.type == mavlink.MAV_TYPE_HEXAROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
    assert hb.get_srcComponent() == 1
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert (hb.custom_mode >> 16) & 0xFF == 4 and (hb.custom_mode >> 24) & 0xFF == 3      # AUTO.LOITER
    assert hb.system_status == mavlink.MAV_STATE_STANDBY


def test_autopilot_version_and_protocol_version_on_request():
    g = Gcs()
    g.step(0.5)
    assert g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    av = g.take("AUTOPILOT_VERSION")
    assert len(av) == 1
    caps = av[0].capabilities
    for bit in ("MAVLINK2", "MISSION_INT", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET",
                "PARAM_ENCODE_BYTEWISE"):
        assert caps & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    assert av[0].flight_sw_version >> 24 == 0 and av[0].flight_sw_version & 0xFF == 255
    # PROTOCOL_VERSION is not in pymavlink's dialect: read the raw frame off the link
    g.ep.send(g.mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, MAVLINK_MSG_ID_PROTOCOL_VERSION,
                                        0, 0, 0, 0, 0, 0))
    g.sim.run(g.t_s + 0.02)
    raw = g.ep.link.read()
    frame = None
    i = raw.find(b"\xfd")
    while i >= 0 and i + 12 <= len(raw):
        length = raw[i + 1]
        if int.from_bytes(raw[i + 7:i + 10], "little") == MAVLINK_MSG_ID_PROTOCOL_VERSION:
            frame = raw[i:i + 12 + length]
            break
        i = raw.find(b"\xfd", i + 1)
    assert frame is not None, "no PROTOCOL_VERSION frame"
    payload = frame[10:-2] + bytes(22 - (len(frame) - 12))        # MAVLink 2 trims trailing zeros
    version, vmin, vmax = struct.unpack("<HHH", payload[:6])
    assert (version, vmin, vmax) == (200, 100, 200)
    from pymavlink.generator.mavcrc import x25crc
    crc = x25crc(frame[1:-2])
    crc.accumulate(bytes([217]))                                    # CRC_EXTRA of PROTOCOL_VERSION
    assert crc.crc == int.from_bytes(frame[-2:], "little")


def test_standard_modes_offered_and_set():
    g = Gcs()
    g.step(0.5)
    assert g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AVAILABLE_MODES, 0) == 0
    modes = g.take("AVAILABLE_MODES")
    assert len(modes) == len(FlightMode) and [m.mode_index for m in modes] == list(range(1, len(FlightMode) + 1))
    assert {m.standard_mode for m in modes} >= {mavlink.MAV_STANDARD_MODE_POSITION_HOLD, mavlink.MAV_STANDARD_MODE_LAND,
                                                mavlink.MAV_STANDARD_MODE_MISSION, mavlink.MAV_STANDARD_MODE_TAKEOFF}
    assert all(m.number_modes == len(FlightMode) for m in modes)
    assert g.command(mavlink.MAV_CMD_DO_SET_STANDARD_MODE, mavlink.MAV_STANDARD_MODE_POSITION_HOLD) == 0
    g.step(2.1)
    cur = g.take("CURRENT_MODE")[-1]
    assert cur.standard_mode == mavlink.MAV_STANDARD_MODE_POSITION_HOLD
    assert cur.custom_mode == FlightMode.POSCTL.custom_mode
    # DO_SET_MODE with PX4's main/sub encoding
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3) == 0
    assert g.heartbeat().custom_mode == FlightMode.HOLD.custom_mode
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9, 9) == \
        mavlink.MAV_RESULT_DENIED
    assert any("unknown mode" in t for t in g.texts())


def test_arming_checks_force_and_duplicates():
    g = Gcs(dataclasses.replace(Scenario(), plan=(), sensors=dataclasses.replace(Scenario().sensors, mocap=False)))
    g.step(0.5)
    # no position source at all: pre-arm check refuses, with the reason
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_DENIED
    assert any("estimator not ready" in t for t in g.texts())
    sys_status = (g.step(1.1), g.take("SYS_STATUS")[-1])[1]
    assert not sys_status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    # force arm (magic 21196), sent twice as a retransmission: carried out once, answered twice
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == 0
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196, confirmation=1) == 0
    texts = g.texts()
    assert texts.count("Armed (forced)") == 1, texts
    assert g.fcu.commands.duplicates == 1
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0
    assert not g.fcu.commander.armed
    # a NaN in an unused parameter (as MAVSDK sends) is fine
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, NAN) == mavlink.MAV_RESULT_DENIED


def test_a_retransmission_is_a_duplicate_only_inside_its_window():
    """COMMAND_LONG with confirmation > 0 and the same parameters within DUPLICATE_WINDOW_S of the
    first is answered again, not carried out again; after the window it is a new command, and the
    remembered commands are forgotten (on the service's clock, here a test's)."""
    from autopilot.commands import DUPLICATE_WINDOW_S
    g = Gcs(dataclasses.replace(Scenario(), plan=()))
    now = [100.0]
    g.fcu.commands.clock_s = lambda: now[0]
    g.step(1.0)
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    now[0] += 0.5 * DUPLICATE_WINDOW_S
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1) == 0
    assert g.fcu.commands.duplicates == 1 and g.texts().count("Armed") <= 1
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0 and not g.fcu.commander.armed
    now[0] += 2.0 * DUPLICATE_WINDOW_S                       # the disarm and the arm both old now
    g.step(0.1)
    assert g.fcu.commands._recent == {}
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1) == 0
    assert g.fcu.commands.duplicates == 1 and g.fcu.commander.armed     # carried out: not a duplicate


def test_message_intervals_per_link():
    g = Gcs()
    g.step(0.5)
    assert g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 20_000) == 0
    g.take("ATTITUDE")
    g.step(2.0)
    assert len(g.take("ATTITUDE")) == pytest.approx(100, abs=2)
    assert g.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE) == 0
    assert g.take("MESSAGE_INTERVAL")[-1].interval_us == 20_000
    assert g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1) == 0
    g.take("ATTITUDE")
    g.step(1.0)
    assert g.take("ATTITUDE") == []
    assert g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0) == 0   # default: 15 Hz
    g.step(2.0)
    assert len(g.take("ATTITUDE")) == pytest.approx(30, abs=2)
    # the other links kept their own rates
    api = g.sim.vehicles[0].fcu.streams[0]
    assert api.interval_us(mavlink.MAVLINK_MSG_ID_ATTITUDE) == 10_000
    assert g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, 1000) == mavlink.MAV_RESULT_UNSUPPORTED
    assert g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == 0
    assert len(g.take("HOME_POSITION")) >= 1


def test_gcs_telemetry_set():
    g = Gcs()
    g.step(3.0)
    kinds = {m.get_type() for m in g.inbox}
    assert {"HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
            "GLOBAL_POSITION_INT", "HOME_POSITION", "VFR_HUD", "BATTERY_STATUS", "SYSTEM_TIME",
            "CURRENT_MODE", "HIGHRES_IMU"} <= kinds, kinds
    st = g.take("SYS_STATUS")[-1]
    for bit in ("3D_GYRO", "3D_ACCEL", "3D_MAG", "ABSOLUTE_PRESSURE", "VISION_POSITION"):
        b = getattr(mavlink, f"MAV_SYS_STATUS_SENSOR_{bit}")
        assert st.onboard_control_sensors_present & b and st.onboard_control_sensors_health & b, bit
    assert st.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    g.ep.send(g.mav.timesync_encode(0, 123456789))
    g.step(0.01)
    ts = g.take("TIMESYNC")
    assert ts and ts[-1].ts1 == 123456789 and ts[-1].tc1 > 0


def test_offboard_needs_a_stream_flies_it_and_falls_back_to_hold():
    g = Gcs()
    g.takeoff(2.0)
    mode_offboard = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, *mode_offboard) == mavlink.MAV_RESULT_DENIED
    assert any("no setpoint stream" in t for t in g.texts())
    g.stream_position_target(0.5, 10, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY, 1.5, -1.0, -3.0, 0, 0, 0, 0, 0, 0, 0.0)
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, *mode_offboard) == 0
    g.stream_position_target(8.0, 10, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY, 1.5, -1.0, -3.0, 0, 0, 0, 0, 0, 0, 0.0)
    p = g.p_true
    assert p[0] == pytest.approx(1.5, abs=0.05) and p[1] == pytest.approx(-1.0, abs=0.05)
    assert p[2] == pytest.approx(-3.0, abs=0.05)
    # velocity in the body frame while facing east (yaw 90 deg): body forward is east
    g.stream_position_target(3.0, 10, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY, 1.5, -1.0, -3.0, 0, 0, 0, 0, 0, 0,
                             math.pi / 2)
    e0 = g.p_true[1]
    g.stream_position_target(2.0, 10, mavlink.MAV_FRAME_BODY_NED, VEL_ONLY, 0, 0, 0, 1.0, 0.0, 0.0, 0, 0, 0,
                             math.pi / 2)
    assert g.p_true[1] - e0 > 1.2 and abs(g.p_true[0] - 1.5) < 0.2
    # the stream stops: after COM_OF_LOSS_T (1 s) the vehicle holds where it is
    g.take("STATUSTEXT")
    g.step(0.8)
    assert g.fcu.commander.mode is FlightMode.OFFBOARD
    g.step(0.5)
    assert g.fcu.commander.mode is FlightMode.HOLD
    assert any("Offboard setpoints lost" in t for t in g.texts())
    held = g.p_true.copy()
    g.step(3.0)
    assert abs(g.p_true[1] - held[1]) < 0.6


def test_offboard_attitude_and_rate_targets():
    g = Gcs()
    g.takeoff(3.0)
    hover = g.fcu.airframe.hover_thrust_fraction
    q_level = [1.0, 0.0, 0.0, 0.0]

    def stream_att(seconds, mask, q, rates, thrust):
        for _ in range(int(seconds * 20)):
            g.ep.send(g.mav.set_attitude_target_encode(g.fcu.time_boot_ms, 1, 1, mask, q, *rates, thrust))
            g.step(0.05)

    att_only = 0b0000_0111                      # ignore body rates
    stream_att(0.3, att_only, q_level, (0, 0, 0), hover)
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == 0
    z0 = g.p_true[2]
    stream_att(2.0, att_only, q_level, (0, 0, 0), hover)
    assert abs(g.p_true[2] - z0) < 0.5                            # hover thrust holds height roughly
    # 5 deg roll to the right: the vehicle accelerates east
    c, s = math.cos(math.radians(2.5)), math.sin(math.radians(2.5))
    e0 = g.p_true[1]
    stream_att(2.0, att_only, [c, s, 0.0, 0.0], (0, 0, 0), hover * 1.004)
    assert g.p_true[1] - e0 > 0.5
    from common.rotations import quat_to_euler
    assert quat_to_euler(g.sim.vehicles[0].bridge.state.q_wxyz)[0] == pytest.approx(math.radians(5), abs=0.02)
    # body-rate mode: a yaw rate of 0.5 rad/s turns the vehicle
    yaw0 = quat_to_euler(g.sim.vehicles[0].bridge.state.q_wxyz)[2]
    stream_att(1.0, 0b1000_0000, [1, 0, 0, 0], (0.0, 0.0, 0.5), hover)
    yaw1 = quat_to_euler(g.sim.vehicles[0].bridge.state.q_wxyz)[2]
    assert (yaw1 - yaw0) % (2 * math.pi) == pytest.approx(0.5, abs=0.15)


def upload_mission(g: Gcs, items: list[tuple]) -> int:
    """The GCS side of the mission upload protocol; items are (frame, command, p1..p4, x, y, z)."""
    g.ep.send(g.mav.mission_count_encode(1, 1, len(items), mavlink.MAV_MISSION_TYPE_MISSION))
    for _ in range(200):
        g.step(0.01)
        for m in g.take("MISSION_REQUEST_INT") + g.take("MISSION_REQUEST"):
            frame, cmd, p1, p2, p3, p4, x, y, z = items[m.seq]
            g.ep.send(g.mav.mission_item_int_encode(1, 1, m.seq, frame, cmd, 0, 1, p1, p2, p3, p4, x, y, z,
                                                    mavlink.MAV_MISSION_TYPE_MISSION))
        acks = g.take("MISSION_ACK")
        if acks:
            return acks[-1].type
    raise AssertionError("no MISSION_ACK")


def test_mission_flown_by_the_hlp_with_reached_and_current_reports():
    from common import geodesy
    g = Gcs()
    g.step(1.0)
    home = g.sim.vehicles[0].home
    rel = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT

    def wp(n, e, alt, hold=0.0, radius=0.0, cmd=mavlink.MAV_CMD_NAV_WAYPOINT):
        lat, lon, _ = geodesy.ned_to_geodetic((n, e, 0.0), home.lat_deg, home.lon_deg, home.alt_amsl_m)
        return (rel, cmd, hold, radius, 0.0, NAN, int(round(lat * 1e7)), int(round(lon * 1e7)), alt)

    items = [(rel, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, 4.0),
             wp(6.0, 0.0, 4.0, hold=2.0, radius=0.5),
             wp(6.0, 6.0, 5.0),
             wp(0.0, 6.0, 5.0, cmd=mavlink.MAV_CMD_NAV_LOITER_TIME),
             (rel, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0)]
    items[3] = (rel, mavlink.MAV_CMD_NAV_LOITER_TIME, 3.0, 0, 0, NAN, items[3][6], items[3][7], 5.0)
    assert upload_mission(g, items) == mavlink.MAV_MISSION_ACCEPTED
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert g.command(mavlink.MAV_CMD_MISSION_START, 0, 0) == 0
    reached, currents, track = [], set(), []
    for _ in range(120):
        g.step(0.5)
        reached += [m.seq for m in g.take("MISSION_ITEM_REACHED")]
        currents |= {m.seq for m in g.take("MISSION_CURRENT")}
        track.append(g.p_true.copy())
        if not g.fcu.commander.armed:
            break
    assert reached == [0, 1, 2, 3, 4], reached
    assert currents >= {1, 2, 3, 4}
    assert not g.fcu.commander.armed                                  # RTL landed and disarmed
    p = g.p_true
    assert math.hypot(p[0], p[1]) < 0.5 and p[2] == pytest.approx(-0.12, abs=0.03)
    import numpy as np
    track = np.array(track)
    for n, e in ((6.0, 0.0), (6.0, 6.0), (0.0, 6.0)):                # every waypoint visited
        assert np.min(np.hypot(track[:, 0] - n, track[:, 1] - e)) < 0.6
    assert -track[:, 2].max() < 0.2 and -track[:, 2].min() > 9.5      # RTL climbed to RTL_RETURN_ALT (10 m)


def test_return_to_launch_mode_and_reposition():
    g = Gcs()
    g.takeoff(3.0)
    home = g.sim.vehicles[0].home
    from common import geodesy
    lat, lon, _ = geodesy.ned_to_geodetic((8.0, -4.0, 0.0), home.lat_deg, home.lon_deg, home.alt_amsl_m)
    assert g.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 0, 0, NAN, lat, lon, home.alt_amsl_m + 3.0) == 0
    g.step(10.0)
    assert g.p_true[0] == pytest.approx(8.0, abs=0.3) and g.p_true[1] == pytest.approx(-4.0, abs=0.3)
    assert g.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == 0
    assert g.heartbeat().custom_mode == FlightMode.RTL.custom_mode
    for _ in range(60):
        g.step(1.0)
        if not g.fcu.commander.armed:
            break
    assert not g.fcu.commander.armed
    assert math.hypot(g.p_true[0], g.p_true[1]) < 0.5
    # on the ground, RTL and LOITER are refused with a reason
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert g.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mavlink.MAV_RESULT_DENIED
    assert any("Return denied" in t for t in g.texts())


def test_parameters_persist_per_vehicle_across_restarts(tmp_path):
    sc = dataclasses.replace(Scenario(), plan=(), vehicles=2)
    sim = Simulation(sc, gcs_url=None, speed=0, state_root=tmp_path)
    fcu1, fcu2 = (v.fcu for v in sim.vehicles)
    a, b = memory_pair("p")
    fcu1.add_link(MavEndpoint(b, sysid=1, compid=1))
    gcs = MavEndpoint(a, sysid=255, compid=190)
    gcs.send(gcs.mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 3.5, mavlink.MAV_PARAM_TYPE_REAL32))
    sim.run(0.1)
    echo = [m for m in gcs.receive() if m.get_type() == "PARAM_VALUE"]
    assert echo and echo[-1].param_value == pytest.approx(3.5)
    assert fcu1.pos_ctl.g.v_max_xy_mps == pytest.approx(3.5)           # the controller uses it at once
    assert (tmp_path / "vehicle1" / "params.json").exists()
    again = Simulation(sc, gcs_url=None, speed=0, state_root=tmp_path)
    assert again.vehicles[0].fcu.params.get("MPC_XY_VEL_MAX") == pytest.approx(3.5)
    assert again.vehicles[0].fcu.pos_ctl.g.v_max_xy_mps == pytest.approx(3.5)
    assert again.vehicles[1].fcu.params.get("MPC_XY_VEL_MAX") == pytest.approx(5.0)   # per vehicle
    assert again.vehicles[1].fcu.params.get("MAV_SYS_ID") == 2


def test_signed_gcs_link(tmp_path):
    from common.signing import KeyStore, SigningConfig, passphrase_to_key
    from tools import keys
    assert keys.main(["set", "--sysid", "1", "--passphrase", "sfly secret", "--state-root", str(tmp_path)]) == 0
    key = KeyStore(tmp_path).load(1)
    assert key == passphrase_to_key("sfly secret")
    sc = dataclasses.replace(Scenario(), plan=())
    sim = Simulation(sc, gcs_url=None, speed=0, state_root=tmp_path)
    fcu = sim.vehicles[0].fcu
    a, b = memory_pair("signed")
    fcu_ep = MavEndpoint(b, sysid=1, compid=1)
    fcu.add_link(fcu_ep)
    gcs = MavEndpoint(a, sysid=255, compid=190)
    gcs.enable_signing(SigningConfig(key, link_id=1))
    sim.run(1.5)
    seen = gcs.receive()
    assert seen and all(m.get_signed() for m in seen)                 # the vehicle signs what it sends
    gcs.enable_signing(None)
    arm = lambda: gcs.send(gcs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    arm()                                                             # unsigned: dropped and counted
    sim.run(1.6)
    assert not [m for m in gcs.receive() if m.get_type() == "COMMAND_ACK"]
    assert fcu_ep.stats()["rx_unsigned_dropped"] == 1 and not fcu.commander.armed
    gcs.enable_signing(SigningConfig(passphrase_to_key("wrong"), link_id=1))
    arm()                                                             # wrong key: dropped and counted
    sim.run(1.7)
    assert fcu_ep.stats()["rx_bad_signature"] == 1 and not fcu.commander.armed
    gcs.enable_signing(SigningConfig(key, link_id=1))
    arm()
    sim.run(1.8)
    acks = [m for m in gcs.receive() if m.get_type() == "COMMAND_ACK"]
    assert acks and acks[-1].result == mavlink.MAV_RESULT_ACCEPTED and fcu.commander.armed
    # the internal scripted-pilot link is a secure channel and stays unsigned
    assert sim.vehicles[0].pilot.ep.signing is None
