"""MAVSDK (the real library, its C core in-process) flies the simulated vehicle unchanged."""
import dataclasses
import math
import time
from contextlib import contextmanager

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

from common.config import Scenario  # noqa: E402
from conftest import running_sim  # noqa: E402


def flying_sim(port: int, vehicles: int = 1, speed: float = 3.0):
    sc = dataclasses.replace(Scenario(), plan=(), vehicles=vehicles)
    return running_sim(sc, f"udpout:127.0.0.1:{port}", speed=speed)


@contextmanager
def mavsdk_on(port: int):
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    m.add_any_connection(f"udpin://127.0.0.1:{port}")
    try:
        yield m
    finally:
        m.destroy()


def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_mavsdk_arm_takeoff_telemetry_land(udp_port):
    with flying_sim(udp_port), mavsdk_on(udp_port) as m:
        system = m.first_autopilot(10.0)
        assert system is not None
        tel, act = Telemetry(system), Action(system)
        wait_for(lambda: tel.health().is_armable, 10, "is_armable")
        h = tel.health()
        assert h.is_local_position_ok and h.is_home_position_ok and h.is_accelerometer_calibration_ok
        home = tel.home()
        assert home.latitude_deg == pytest.approx(47.397742, abs=1e-6)
        assert tel.flight_mode() == FlightMode.HOLD
        act.arm()
        wait_for(lambda: tel.armed(), 5, "armed")
        act.set_takeoff_altitude(3.0)
        act.takeoff()
        wait_for(lambda: tel.position().relative_altitude_m > 2.9, 20, "3 m")
        wait_for(lambda: tel.landed_state() == LandedState.IN_AIR and tel.flight_mode() == FlightMode.HOLD, 10,
                 "holding in the air")
        pos = tel.position()
        assert pos.absolute_altitude_m == pytest.approx(home.absolute_altitude_m + 3.0, abs=0.2)
        q = tel.attitude_quaternion()
        assert math.sqrt(q.w ** 2 + q.x ** 2 + q.y ** 2 + q.z ** 2) == pytest.approx(1.0, abs=1e-3)
        b = tel.battery()
        assert 10.0 < b.voltage_v < 12.7 and 0.9 < b.remaining_percent / 100 <= 1.0 or 90 < b.remaining_percent <= 100
        act.land()
        wait_for(lambda: not tel.armed(), 30, "disarm after landing")
        assert tel.landed_state() == LandedState.ON_GROUND


def test_mavsdk_offboard_position_and_velocity(udp_port):
    with flying_sim(udp_port) as sim, mavsdk_on(udp_port) as m:
        system = m.first_autopilot(10.0)
        tel, act, off = Telemetry(system), Action(system), Offboard(system)
        wait_for(lambda: tel.health().is_armable, 10, "is_armable")
        act.arm()
        act.set_takeoff_altitude(2.0)
        act.takeoff()
        wait_for(lambda: tel.position().relative_altitude_m > 1.9, 20, "2 m")
        off.set_position_ned(PositionNedYaw(0.0, 0.0, -2.0, 0.0))
        off.start()
        wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 5, "offboard mode")
        off.set_position_ned(PositionNedYaw(3.0, -2.0, -4.0, 90.0))
        v = sim.vehicles[0]
        wait_for(lambda: abs(v.bridge.state.p_ned_m[0] - 3.0) < 0.1 and abs(v.bridge.state.p_ned_m[1] + 2.0) < 0.1
                 and abs(v.bridge.state.p_ned_m[2] + 4.0) < 0.1, 20, "offboard position (3, -2, -4)")
        wait_for(lambda: abs(tel.attitude_euler().yaw_deg - 90.0) < 3.0, 10, "yaw 90 deg")
        off.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 90.0))
        time.sleep(2.0)
        vel = tel.velocity_ned()
        assert vel.east_m_s == pytest.approx(1.0, abs=0.2)
        off.stop()                         # MAVSDK switches to Hold
        wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 5, "hold after offboard stop")
        act.land()
        wait_for(lambda: not tel.armed(), 40, "disarm after landing")


def test_two_vehicles_share_one_gcs_port(udp_port):
    with flying_sim(udp_port, vehicles=2), mavsdk_on(udp_port) as m:
        wait_for(lambda: m.system_count() >= 2, 10, "two systems")
        ids = sorted(s.get_system_id() for s in m.get_systems())
        assert ids == [1, 2]


def test_mavsdk_params_and_mission(udp_port):
    from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan
    from mavsdk.plugins.param import Param, ParamError

    from common import geodesy
    with flying_sim(udp_port) as sim, mavsdk_on(udp_port) as m:
        system = m.first_autopilot(10.0)
        tel, act, par, mis = Telemetry(system), Action(system), Param(system), Mission(system)
        wait_for(lambda: tel.health().is_armable, 10, "is_armable")
        # parameters: float and int, types as declared, out-of-range refused
        assert par.get_param_float("MPC_XY_VEL_MAX") == pytest.approx(5.0)
        par.set_param_float("MPC_XY_CRUISE", 2.0)
        assert par.get_param_float("MPC_XY_CRUISE") == pytest.approx(2.0)
        assert par.get_param_int("SYS_FAILURE_EN") == 0
        par.set_param_int("COM_OBL_ACT", 2)
        assert sim.vehicles[0].fcu.params.get("COM_OBL_ACT") == 2
        with pytest.raises(ParamError):
            par.set_param_float("MPC_XY_VEL_MAX", 500.0)
        assert sim.vehicles[0].fcu.params.get("MPC_XY_VEL_MAX") == pytest.approx(5.0)
        names = {p.name for p in par.get_all_params().float_params} | {p.name for p in par.get_all_params().int_params}
        assert {"MC_ROLL_P", "MPC_XY_P", "COM_OF_LOSS_T", "SYS_FAILURE_EN", "SR_ATTITUDE"} <= names
        # a mission: two waypoints at 4 m, then return to launch
        home = sim.vehicles[0].home

        def item(n, e):
            lat, lon, _ = geodesy.ned_to_geodetic((n, e, 0.0), home.lat_deg, home.lon_deg, home.alt_amsl_m)
            return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=4.0, speed_m_s=2.0,
                               is_fly_through=False, acceptance_radius_m=0.5, yaw_deg=float("nan"))

        mis.set_return_to_launch_after_mission(True)
        mis.upload_mission(MissionPlan([item(5.0, 0.0), item(5.0, 5.0)]))
        act.arm()
        mis.start_mission()
        wait_for(lambda: tel.flight_mode() == FlightMode.MISSION, 5, "mission mode")
        track = []

        def finished():
            track.append(tuple(sim.vehicles[0].bridge.state.p_ned_m))
            return mis.is_mission_finished()

        wait_for(finished, 90, "mission finished (MAVSDK counts the return as its last item)")
        assert min(math.hypot(n - 5.0, e - 5.0) for n, e, _ in track) < 0.6      # the second waypoint was flown
        assert min(math.hypot(n - 5.0, e) for n, e, _ in track) < 0.6
        wait_for(lambda: not tel.armed(), 30, "landed and disarmed at home")
        p = sim.vehicles[0].bridge.state.p_ned_m
        assert math.hypot(p[0], p[1]) < 0.7


def test_mavsdk_failure_plugin_cuts_a_motor_and_the_vehicle_flies_on(udp_port):
    from mavsdk.plugins.failure import Failure, FailureError, FailureType, FailureUnit
    from mavsdk.plugins.param import Param
    with flying_sim(udp_port) as sim, mavsdk_on(udp_port) as m:
        system = m.first_autopilot(10.0)
        tel, act, par, fail = Telemetry(system), Action(system), Param(system), Failure(system)
        wait_for(lambda: tel.health().is_armable, 10, "is_armable")
        act.arm()
        act.set_takeoff_altitude(3.0)
        act.takeoff()
        wait_for(lambda: tel.position().relative_altitude_m > 2.9, 20, "3 m")
        with pytest.raises(FailureError):                       # refused unless SYS_FAILURE_EN
            fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 5)
        par.set_param_int("SYS_FAILURE_EN", 1)
        fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 5)
        v = sim.vehicles[0]
        wait_for(lambda: v.fcu.detected_rotor == 4, 5, "motor 5 detected")
        time.sleep(3.0)
        e = tel.attitude_euler()
        assert abs(e.roll_deg) < 3.0 and abs(e.pitch_deg) < 3.0
        assert tel.position().relative_altitude_m == pytest.approx(3.0, abs=0.3)
        act.land()
        wait_for(lambda: not tel.armed(), 40, "landed on five rotors and disarmed")
