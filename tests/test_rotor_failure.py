"""Single-rotor failure (paper Table 1, Fig. 2, Fig. 12): injection, detection in the LLP and the
redundancy allocation, in closed loop with JSBSim and sensor noise."""
import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import development as mavlink

from airframes import load
from autopilot.mixer import Mixer, opposite_rotor
from common.config import FailureStep, PlanStep, Scenario
from common.rotations import quat_to_euler
from tools.sim import Simulation

from test_vehicle_services import Gcs, NAN

CUT_S = 14.0
LAND_S = 24.0


def failure_flight(motor: int, redundancy: bool, until_s: float, kind: str = "off"):
    sc = dataclasses.replace(
        Scenario(), plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 3.0), PlanStep(LAND_S, "land")),
        failures=(FailureStep(CUT_S, motor, kind),), params={"CA_FAILURE_MODE": int(redundancy)})
    sim = Simulation(sc, gcs_url=None, speed=0)
    sim.run(until_s)
    v = sim.vehicles[0]
    truth = v.record.truth_array()
    rpy = np.degrees(np.array([quat_to_euler(q) for q in truth[:, 4:8]]))
    return sim, v, truth, rpy


# The hexagon's symmetry: rotors of one spin direction are images of each other under a turn by
# 120 deg, so one rotor of each direction (1 and 2) covers the code; the other four are `slow`.
BY_SYMMETRY = [1, 2] + [pytest.param(m, marks=pytest.mark.slow) for m in (3, 4, 5, 6)]


@pytest.mark.parametrize("motor", BY_SYMMETRY)
def test_hover_through_a_rotor_cut_and_land(motor):
    sim, v, truth, rpy = failure_flight(motor, redundancy=True, until_s=32.0)
    t = truth[:, 0]
    # detected in the LLP from IMU residuals, the right rotor, within 100 ms
    assert v.fcu.detected_rotor == motor - 1
    delay_s = v.fcu.rotor_failure_t_us * 1e-6 - CUT_S
    assert 0.0 < delay_s < 0.1
    texts = [s for _, s in v.pilot.statustext]
    assert f"Motor {motor} failure detected: redundancy control" in texts
    # after the transient: attitude within 3 deg, altitude within 0.3 m, position within 0.5 m
    after = (t > CUT_S + 1.5) & (t < LAND_S)
    hover = (t > CUT_S - 4.0) & (t < CUT_S)
    p0 = truth[hover, 1:4].mean(axis=0)
    assert np.abs(rpy[after, 0]).max() < 3.0 and np.abs(rpy[after, 1]).max() < 3.0
    assert np.abs(truth[after, 3] + 3.0).max() < 0.3
    assert np.hypot(truth[after, 1] - p0[0], truth[after, 2] - p0[1]).max() < 0.5
    # lands on command, upright, and disarms
    assert not v.fcu.commander.armed
    assert truth[-1, 3] == pytest.approx(-0.12, abs=0.02)
    assert np.abs(rpy[-1, :2]).max() < 5.0
    # the opposite rotor ran around zero, reversing, as the red trace of Fig. 12
    motors = np.array(v.record.motors)
    j = opposite_rotor(v.fcu.airframe, motor - 1)
    sel = (motors[:, 0] > CUT_S + 1.5) & (motors[:, 0] < LAND_S)
    u_j = motors[sel, 1 + j]
    assert abs(u_j.mean()) < 0.15 and u_j.min() < 0.0 < u_j.max()
    assert np.all(motors[sel, motor] == 0.0)


@pytest.mark.parametrize("motor", BY_SYMMETRY)
def test_the_same_cut_without_redundancy_loses_the_vehicle(motor):
    sim, v, truth, rpy = failure_flight(motor, redundancy=False, until_s=CUT_S + 4.0)
    t = truth[:, 0]
    assert v.fcu.detected_rotor == motor - 1                  # detected, but the allocation is unchanged
    after = t > CUT_S
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (truth[after, 5] ** 2 + truth[after, 6] ** 2), -1, 1)))
    yaw_rate = np.abs(np.diff(np.unwrap(np.radians(rpy[after, 2])))) / np.diff(t[after])
    lost = tilt.max() > 20.0 or yaw_rate.max() > math.radians(90) or np.abs(truth[after, 3] + 3.0).max() > 1.0
    assert lost, (tilt.max(), yaw_rate.max())


def test_table1_hexagon_keeps_two_thirds_of_its_thrust():
    af = load("firefly")
    mixer = Mixer(af)
    total = af.thrust_max_total_n
    for failed in range(6):
        mixer.set_failed_rotor(failed)
        lo, hi = 0.0, total
        for _ in range(40):                       # the largest collective the allocation gives unsaturated
            mid = 0.5 * (lo + hi)
            if mixer.allocate(0.0, 0.0, 0.0, mid).saturated:
                hi = mid
            else:
                lo = mid
        assert lo / total == pytest.approx(0.66, abs=0.01), failed            # paper Table 1: hexagon 66 %
        a = mixer.allocate(0.0, 0.0, 0.0, 0.9 * lo)
        assert a.thrust_n[failed] == 0.0
        assert a.thrust_n[opposite_rotor(af, failed)] == pytest.approx(0.0, abs=1e-9)
    mixer.set_failed_rotor(None)
    assert mixer.max_thrust_n == pytest.approx(total)


@pytest.mark.parametrize("failed", range(6))
def test_failure_allocation_reproduces_wrenches_with_the_opposite_rotor_on_yaw(failed):
    af = load("firefly")
    mixer = Mixer(af)
    mixer.set_failed_rotor(failed)
    j = opposite_rotor(af, failed)
    for yaw in (-0.02, 0.0, 0.02):
        a = mixer.allocate(0.05, -0.04, yaw, 11.0)
        assert not a.saturated
        assert np.allclose(mixer.B @ a.thrust_n, (0.05, -0.04, yaw, 11.0), atol=1e-9)
        assert a.thrust_n[failed] == 0.0
    # yaw is the opposite rotor's job, both ways: it reverses for one sign
    up = mixer.allocate(0.0, 0.0, 0.02, 11.0).thrust_n[j]
    down = mixer.allocate(0.0, 0.0, -0.02, 11.0).thrust_n[j]
    assert up * down < 0


def test_injection_over_mavlink_needs_sys_failure_en_and_is_reported():
    g = Gcs()
    g.takeoff(3.0)
    inject = (mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OFF, 2)
    assert g.command(*inject) == mavlink.MAV_RESULT_DENIED
    assert any("SYS_FAILURE_EN is 0" in t for t in g.texts())
    g.ep.send(g.mav.param_set_encode(1, 1, b"SYS_FAILURE_EN", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    g.step(0.05)
    assert g.command(mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SENSOR_GYRO, 1, 1) == \
        mavlink.MAV_RESULT_UNSUPPORTED
    assert g.command(*inject) == mavlink.MAV_RESULT_ACCEPTED
    g.step(0.2)
    bridge = g.sim.vehicles[0].bridge
    assert bridge.state.rotor_thrust_n[1] == 0.0                       # the world obeys
    assert g.fcu.detected_rotor == 1
    texts = g.texts()
    assert "Motor 2 failure detected: redundancy control" in texts
    g.step(1.1)
    st = g.take("SYS_STATUS")[-1]
    assert st.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert not st.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    g.step(3.0)
    assert abs(g.p_true[2] + 3.0) < 0.3


def test_stuck_rotor_keeps_its_speed():
    sim, v, truth, rpy = failure_flight(3, redundancy=True, until_s=CUT_S + 2.0, kind="stuck")
    w = v.bridge.state.rotor_speed_norm[2]
    sim.run(CUT_S + 3.0)
    assert v.bridge.state.rotor_speed_norm[2] == w and w > 0.5


def test_no_false_detection_in_aggressive_healthy_flight():
    """Position steps of 6 m, fast yaw steps, climbs and descents in offboard: never a detection."""
    g = Gcs()
    g.takeoff(4.0)
    pos = 0b0000_1101_1111_1000 & ~0x400
    g.stream_position_target(0.5, 20, mavlink.MAV_FRAME_LOCAL_NED, pos, 0, 0, -4, 0, 0, 0, 0, 0, 0, 0.0)
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) == 0
    for x, y, z, yaw in ((6, 0, -4, math.pi / 2), (6, 6, -8, -math.pi / 2), (0, 6, -3, math.pi), (0, 0, -6, 0.0),
                         (-6, -6, -2.5, math.pi / 2), (0, 0, -4, 0.0)):
        g.stream_position_target(4.0, 20, mavlink.MAV_FRAME_LOCAL_NED, pos, x, y, z, 0, 0, 0, 0, 0, 0, yaw)
    fd = g.fcu.fault
    assert g.fcu.detected_rotor is None, fd.loss_n
    assert fd.peak_ratio < 1.0
    speeds = np.array(g.sim.vehicles[0].record.truth_array())
    v = np.diff(speeds[:, 1:4], axis=0) / np.diff(speeds[:, 0])[:, None]
    assert np.linalg.norm(v, axis=1).max() > 4.0                      # it really was aggressive


@pytest.mark.parametrize("extra_n, found", [(-2.0, True), (2.0, False)])
def test_the_detector_takes_lost_thrust_only(extra_n, found):
    """The wrench of one rotor off by extra_n N, fed to the detector as the IMU would see it (a
    constant angular acceleration, the specific force along -z): a loss (negative) is rotor 2's
    failure; a push (positive: the ground on one leg at touchdown) fits rotor 2 as well, and is not."""
    from autopilot.failure_detector import RotorFailureDetector
    from autopilot.mixer import effectiveness_matrix
    af = load("firefly")
    fd = RotorFailureDetector(af)
    hover = math.sqrt(af.mass_kg * 9.80665 / 6 / af.motor.thrust_max_n)
    cmd = [hover] * 6
    fd.prime(cmd)
    B = effectiveness_matrix(af)
    J = np.array([af.ixx_kgm2, af.iyy_kgm2, af.izz_kgm2])
    alpha = B[:3, 1] * extra_n / J
    T = 6 * af.motor.thrust_max_n * hover * hover
    out = None
    for k in range(1, 200):
        w = alpha * k * 1e-3
        out = fd.update(w, (0.0, 0.0, -(T + extra_n) / af.mass_kg), cmd, 1e-3)
        if out is not None:
            break
    assert (out == 1) if found else (out is None and fd.failed is None)
