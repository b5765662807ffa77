"""The JSBSim FireFly model reproduces the airframe description (runs JSBSim itself).

World NED origin: PX4 SITL's default home. By default the vehicle rests on the
ground there, so its CG is at p_ned_m = (0, 0, -gear_height_m); `aloft()` starts
it at rest 100 m above the ground instead.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from airframes.firefly import FIREFLY
from airframes.spec import GRAVITY_MPS2
from bridge.fdm import ROTOR_FAIL_OFF, ROTOR_FAIL_STUCK, FdmError, FlightDynamics

ORIGIN = dict(lat0_deg=47.397742, lon0_deg=8.545594, alt0_amsl_m=488.0)
EARTH_RATE_RPS = 7.2921150e-5
SETTLE_S = 0.2         # 10 motor time constants: thrust within 0.01 % of its final value
WINDOW_S = 0.05        # finite-difference window after settling
M = FIREFLY.mass_kg


def make(**kw) -> FlightDynamics:
    return FlightDynamics(FIREFLY, **ORIGIN, **kw)


def aloft() -> FlightDynamics:
    return make(p0_ned_m=(0.0, 0.0, -100.0))


def ticks(f: FlightDynamics, seconds: float) -> int:
    return round(seconds / f.dt_s)


def commands_for(thrusts_n) -> list[float]:
    """Commands giving these steady-state rotor thrusts (inverse of 4 N * w|w|)."""
    tmax = FIREFLY.motor.thrust_max_n
    return [math.copysign(math.sqrt(abs(t) / tmax), t) for t in thrusts_n]


def allocation() -> np.ndarray:
    """Rows: total thrust (N, up), roll, pitch, yaw torque (N m, FRD) per rotor thrust."""
    kappa = FIREFLY.motor.kappa_m
    rows = []
    for r in FIREFLY.rotors:
        x, y, _ = r.p_in_body_m
        rows.append((1.0, -y, x, r.spin * kappa))   # force (0, 0, -T) at (x, y, 0)
    return np.array(rows).T


def vertical_accel(u) -> tuple[float, float]:
    """(upward acceleration, upward speed) after the motor lag settles, aloft,
    from a finite difference of v_ned over WINDOW_S."""
    f = aloft()
    f.set_motor_commands(u)
    f.step(ticks(f, SETTLE_S))
    s1 = f.state()
    f.step(ticks(f, WINDOW_S))
    s2 = f.state()
    a_up = -(s2.v_ned_mps[2] - s1.v_ned_mps[2]) / (s2.t_s - s1.t_s)
    return a_up, -0.5 * (s1.v_ned_mps[2] + s2.v_ned_mps[2])


def test_mass_matches_airframe():
    assert make().mass_kg == pytest.approx(1.09, rel=1e-6)


def test_full_thrust_is_24_n():
    f = aloft()
    f.set_motor_commands([1.0] * 6)
    f.step(ticks(f, SETTLE_S))
    s1 = f.state()
    f.step(ticks(f, WINDOW_S))
    s2 = f.state()
    assert s2.rotor_thrust_n.sum() == pytest.approx(24.0, rel=1e-3)
    a_up = -(s2.v_ned_mps[2] - s1.v_ned_mps[2]) / (s2.t_s - s1.t_s)
    v_up = -0.5 * (s1.v_ned_mps[2] + s2.v_ned_mps[2])
    # Climbing at ~2 m/s, so body drag (0.15 N per m/s) is ~2 % and must be counted.
    expected = (24.0 - M * GRAVITY_MPS2 - FIREFLY.drag_z_nspm * v_up) / M
    assert a_up == pytest.approx(expected, rel=0.01)
    assert -s2.a_ned_mps2[2] == pytest.approx(expected, rel=0.01)
    thrust_from_accel = M * (a_up + GRAVITY_MPS2) + FIREFLY.drag_z_nspm * v_up
    assert thrust_from_accel == pytest.approx(24.0, rel=0.01)
    # The accelerometer sees thrust and drag only.
    assert s2.f_frd_mps2[2] == pytest.approx(-(24.0 - FIREFLY.drag_z_nspm * v_up) / M, rel=0.01)


def test_hover_command_is_sqrt_of_hover_thrust_fraction():
    assert FIREFLY.hover_thrust_fraction == pytest.approx(0.4454, abs=1e-4)
    u_hover = math.sqrt(FIREFLY.hover_thrust_fraction)
    lo, hi = 0.98 * u_hover, 1.02 * u_hover

    def a_without_drag(u: float) -> float:
        # The spin-up leaves the vehicle moving at ~0.2 m/s; take its drag out.
        a_up, v_up = vertical_accel([u] * 6)
        return a_up + FIREFLY.drag_z_nspm * v_up / M

    a_lo, a_hi = a_without_drag(lo), a_without_drag(hi)
    assert a_lo < 0.0 < a_hi
    u_zero = lo - a_lo * (hi - lo) / (a_hi - a_lo)       # secant on a(u)
    assert u_zero == pytest.approx(u_hover, rel=0.01)
    assert abs(a_without_drag(u_hover)) < 0.01


@pytest.mark.parametrize("axis, torque_nm, inertia_kgm2", [
    (0, 0.05, FIREFLY.ixx_kgm2),
    (1, -0.05, FIREFLY.iyy_kgm2),
    (2, 0.02, FIREFLY.izz_kgm2),
])
def test_torque_gives_angular_acceleration_tau_over_inertia(axis, torque_nm, inertia_kgm2):
    wrench = np.zeros(4)
    wrench[0] = M * GRAVITY_MPS2
    wrench[1 + axis] = torque_nm
    thrusts = np.linalg.pinv(allocation()) @ wrench      # least-norm: pure torque about one axis
    assert np.all(thrusts > 0.0)
    f = aloft()
    f.set_motor_commands(commands_for(thrusts))
    f.step(ticks(f, SETTLE_S))
    s1 = f.state()
    f.step(ticks(f, WINDOW_S))
    s2 = f.state()
    omega_dot = (s2.omega_frd_rps - s1.omega_frd_rps) / (s2.t_s - s1.t_s)
    assert omega_dot[axis] == pytest.approx(torque_nm / inertia_kgm2, rel=0.02)
    others = np.delete(omega_dot, axis)
    assert np.all(np.abs(others) < 0.01 * abs(omega_dot[axis]))


def test_reversed_rotors_push_down():
    f = aloft()
    f.set_motor_commands([-0.5] * 6)
    f.step(ticks(f, SETTLE_S))
    s1 = f.state()
    f.step(ticks(f, WINDOW_S))
    s2 = f.state()
    np.testing.assert_allclose(s2.rotor_speed_norm, -0.5, rtol=1e-3)
    np.testing.assert_allclose(s2.rotor_thrust_n, -1.0, rtol=1e-3)     # 4 N * (-0.5) * 0.5
    a_down = (s2.v_ned_mps[2] - s1.v_ned_mps[2]) / (s2.t_s - s1.t_s)
    v_down = 0.5 * (s1.v_ned_mps[2] + s2.v_ned_mps[2])
    expected = GRAVITY_MPS2 + (6.0 - FIREFLY.drag_z_nspm * v_down) / M
    assert a_down == pytest.approx(expected, rel=0.01)
    assert s2.f_frd_mps2[2] > 0.0                       # pushed towards body +z (down)


def test_single_reversed_rotor_pulls_its_arm_down():
    f = aloft()
    f.set_motor_commands([-0.5, 0.0, 0.0, 0.0, 0.0, 0.0])   # rotor 1: front right
    f.step(ticks(f, SETTLE_S))
    s = f.state()
    assert s.rotor_thrust_n[0] == pytest.approx(-1.0, rel=1e-3)
    p, q, _ = s.omega_frd_rps
    assert p > 0.1 and q < -0.1                           # right side down, nose down


def test_at_rest_on_the_ground():
    f = make()
    f.step(ticks(f, 2.0))
    s = f.state()
    assert s.on_ground
    assert s.t_s == pytest.approx(2.0)
    np.testing.assert_allclose(s.p_ned_m, (0.0, 0.0, -FIREFLY.gear_height_m), atol=1e-4)
    np.testing.assert_allclose(s.v_ned_mps, 0.0, atol=1e-4)
    np.testing.assert_allclose(s.a_ned_mps2, 0.0, atol=1e-3)
    np.testing.assert_allclose(s.f_frd_mps2, (0.0, 0.0, -9.81), atol=0.01)
    np.testing.assert_allclose(s.q_wxyz, (1.0, 0.0, 0.0, 0.0), atol=1e-6)
    # The gyro sees the Earth turning: north and down components at this latitude.
    lat = math.radians(ORIGIN["lat0_deg"])
    np.testing.assert_allclose(s.omega_frd_rps, EARTH_RATE_RPS * np.array((math.cos(lat), 0.0, -math.sin(lat))),
                               atol=1e-6)
    assert s.lat_deg == pytest.approx(ORIGIN["lat0_deg"], abs=1e-8)
    assert s.lon_deg == pytest.approx(ORIGIN["lon0_deg"], abs=1e-8)
    assert s.alt_amsl_m == pytest.approx(ORIGIN["alt0_amsl_m"] + FIREFLY.gear_height_m, abs=1e-4)


def test_start_pose_and_ground_altitude():
    f = make(p0_ned_m=(20.0, -10.0, 0.0), yaw0_rad=math.pi / 2, ground_alt_amsl_m=488.0)
    f.step(ticks(f, 0.5))
    s = f.state()
    assert s.on_ground
    np.testing.assert_allclose(s.p_ned_m, (20.0, -10.0, -FIREFLY.gear_height_m), atol=1e-3)
    np.testing.assert_allclose(s.q_wxyz, (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)), atol=1e-5)


def test_free_fall_is_not_on_ground_and_accelerometer_reads_only_drag():
    f = aloft()
    f.step(ticks(f, 0.2))
    s = f.state()
    assert not s.on_ground
    drag_mps2 = FIREFLY.drag_z_nspm * s.v_ned_mps[2] / M        # falling at ~2 m/s: drag pushes up
    np.testing.assert_allclose(s.f_frd_mps2, (0.0, 0.0, -drag_mps2), atol=2e-3)
    assert s.a_ned_mps2[2] == pytest.approx(GRAVITY_MPS2 - drag_mps2, rel=1e-3)


def test_rotor_failure_off_gives_no_thrust():
    f = aloft()
    f.set_motor_commands([0.7] * 6)
    f.step(ticks(f, SETTLE_S))
    f.set_rotor_failure(2, ROTOR_FAIL_OFF)
    f.step(1)
    s = f.state()
    assert s.rotor_thrust_n[2] == 0.0 and s.rotor_speed_norm[2] == 0.0
    np.testing.assert_allclose(np.delete(s.rotor_thrust_n, 2), 4.0 * 0.49, rtol=1e-3)
    f.set_rotor_failure(2, 0)                               # recovers through the motor lag
    f.step(ticks(f, SETTLE_S))
    assert f.state().rotor_thrust_n[2] == pytest.approx(4.0 * 0.49, rel=1e-3)


def test_rotor_failure_stuck_freezes_speed():
    f = aloft()
    f.set_motor_commands([0.7] * 6)
    f.step(ticks(f, 0.01))                                  # mid spin-up
    f.set_rotor_failure(4, ROTOR_FAIL_STUCK)
    w_stuck = f.state().rotor_speed_norm[4]
    assert 0.1 < w_stuck < 0.6
    f.set_motor_commands([1.0] * 6)
    f.step(ticks(f, SETTLE_S))
    s = f.state()
    assert s.rotor_speed_norm[4] == w_stuck
    assert s.rotor_speed_norm[0] == pytest.approx(1.0, rel=1e-3)


def test_bad_failure_arguments_are_rejected():
    f = make()
    with pytest.raises(ValueError):
        f.set_rotor_failure(6, ROTOR_FAIL_OFF)
    with pytest.raises(ValueError):
        f.set_rotor_failure(0, 3)
    with pytest.raises(ValueError):
        f.set_motor_commands([0.0] * 5)


@pytest.mark.parametrize("text", [
    '<?xml version="1.0"?>\n<fdm_config name="broken">\n  <metrics>\n</fdm_config>\n',   # not well-formed
    '<?xml version="1.0"?>\n<fdm_config name="broken"/>\n',                                 # no metrics
    None,                                                                                   # no file
])
def test_model_that_does_not_load_raises_fdm_error(tmp_path, text):
    if text is not None:
        (tmp_path / "broken.xml").write_text(text)
    airframe = dataclasses.replace(FIREFLY, folder=tmp_path, jsbsim_model="broken")
    with pytest.raises(FdmError) as err:
        FlightDynamics(airframe, **ORIGIN)
    msg = str(err.value)
    assert "\n" not in msg
    assert str(tmp_path / "broken.xml") in msg
