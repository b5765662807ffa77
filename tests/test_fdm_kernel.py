"""bridge/fdm.py: FlightDynamics.state's compiled arithmetic (_state_kernel) is the plain-float
Python it replaced, to the bit, on a JSBSim flight that climbs, tilts, yaws and lands."""
from __future__ import annotations

import math

import numpy as np
import pytest

from airframes import load
from bridge.fdm import M_PER_FT, FlightDynamics
from common.config import Origin
from common.geodesy import geodetic_to_ecef_rad, ned_from_ecef_rows_rad

Rows = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _mat_vec(m: Rows, x) -> tuple[float, float, float]:
    """m @ x on tuples (unrolled: several times faster than numpy at 3x3)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    x0, x1, x2 = x
    return (m00 * x0 + m01 * x1 + m02 * x2, m10 * x0 + m11 * x1 + m12 * x2, m20 * x0 + m21 * x1 + m22 * x2)


def _mat_mul(a: Rows, b: Rows) -> Rows:
    """a @ b on nested tuples."""
    b0, b1, b2 = b
    bt = ((b0[0], b1[0], b2[0]), (b0[1], b1[1], b2[1]), (b0[2], b1[2], b2[2]))
    return _mat_vec(bt, a[0]), _mat_vec(bt, a[1]), _mat_vec(bt, a[2])


def _mat_mul_t(a: Rows, b: Rows) -> Rows:
    """a @ b.T on nested tuples."""
    return _mat_vec(b, a[0]), _mat_vec(b, a[1]), _mat_vec(b, a[2])


def _quat_from_rows(c: Rows) -> tuple[float, float, float, float]:
    """Hamilton quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = c
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    k = (1.0 if w >= 0.0 else -1.0) / math.sqrt(w * w + x * x + y * y + z * z)
    return w * k, x * k, y * k, z * k


def _dcm_rows_from_euler(phi: float, theta: float, psi: float) -> Rows:
    """Body -> NED rotation for ZYX (yaw, pitch, roll) Euler angles."""
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    sp, cp = math.sin(psi), math.cos(psi)
    return ((ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp),
            (ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp),
            (-st, sf * ct, cf * ct))



def reference_state(fdm: FlightDynamics):
    """FlightDynamics.state as it was in Python, on the same properties."""
    (t, lat, lon, h_ft, vn, ve, vd, phi, theta, psi, pi, qi, ri, p, q, r,
     u, v, w, udot, vdot, wdot, fx, fy, fz) = [n.get_double_value() for n in fdm._state_nodes]
    alt = h_ft * M_PER_FT
    ex, ey, ez = geodetic_to_ecef_rad(lat, lon, alt)
    ox, oy, oz = tuple(fdm.ned.p0_ecef_m.tolist())
    c_n0_e = tuple(tuple(row) for row in fdm.ned.c_ned_ecef.tolist())
    p_ned = _mat_vec(c_n0_e, (ex - ox, ey - oy, ez - oz))
    c_n0_n = _mat_mul_t(c_n0_e, ned_from_ecef_rows_rad(lat, lon))
    c_n0_b = _mat_mul(c_n0_n, _dcm_rows_from_euler(phi, theta, psi))
    v_ned = _mat_vec(c_n0_n, (vn * M_PER_FT, ve * M_PER_FT, vd * M_PER_FT))
    a_ned = _mat_vec(c_n0_b, ((udot + q * w - r * v) * M_PER_FT, (vdot + r * u - p * w) * M_PER_FT,
                              (wdot + p * v - q * u) * M_PER_FT))
    k = fdm._lbf_to_mps2
    rotors = [n.get_double_value() for n in fdm._rotor_nodes]
    return ([*p_ned, *v_ned, *_quat_from_rows(c_n0_b), pi, qi, ri, fx * k, fy * k, fz * k, *a_ned, *rotors],
            t, math.degrees(lat), math.degrees(lon), alt, any(n.get_double_value() > 0.5 for n in fdm._wow_nodes))


def test_the_compiled_state_is_the_python_one_to_the_bit():
    af = load("firefly")
    o = Origin()
    fdm = FlightDynamics(af, lat0_deg=o.lat_deg, lon0_deg=o.lon_deg, alt0_amsl_m=o.alt_amsl_m, dt_s=0.001)
    rng = np.random.default_rng(4)
    n = len(af.rotors)
    hover = math.sqrt(af.hover_thrust_fraction)
    grounded = airborne = 0
    for k in range(6000):
        if k % 50 == 0:         # climb, then a random walk around hover (tilts, yaw), then down
            base = 1.2 * hover if k < 2500 else (0.8 * hover if k > 5000 else hover)
            u = np.clip(base + 0.03 * rng.normal(size=n), 0.0, 1.0)
            fdm.set_motor_commands(u.tolist())
        fdm.step()
        st = fdm.state()
        buf, t, lat, lon, alt, ground = reference_state(fdm)
        got = [*st.p_ned_m, *st.v_ned_mps, *st.q_wxyz, *st.omega_frd_rps, *st.f_frd_mps2, *st.a_ned_mps2,
               *st.rotor_speed_norm, *st.rotor_thrust_n]
        assert got == buf, k
        assert (st.t_s, st.lat_deg, st.lon_deg, st.alt_amsl_m, st.on_ground) == (t, lat, lon, alt, ground), k
        assert type(st.t_s) is float and type(st.on_ground) is bool
        grounded += ground
        airborne += not ground
    assert grounded > 100 and airborne > 1000


def test_the_state_is_a_whole_frozen_fdm_state():
    """state() fills a new FdmState's fields directly (faster than its __init__): every field
    there, equal to the one __init__ makes, and still frozen."""
    import dataclasses
    af = load("firefly")
    o = Origin()
    fdm = FlightDynamics(af, lat0_deg=o.lat_deg, lon0_deg=o.lon_deg, alt0_amsl_m=o.alt_amsl_m, dt_s=0.001)
    fdm.step()
    st = fdm.state()
    names = [f.name for f in dataclasses.fields(st)]
    assert sorted(vars(st)) == sorted(names)
    again = dataclasses.replace(st)                                  # through __init__
    assert all(np.array_equal(getattr(st, k), getattr(again, k)) for k in names)
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.t_s = 0.0
