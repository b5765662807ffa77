"""JSBSim flight dynamics behind an SI interface.

The only module that knows JSBSim's units (ft, slug, lbf) and property names.
World frame: NED with its origin at the given geodetic point (z along the
ellipsoid normal there); body frame FRD; altitudes above the WGS84 ellipsoid.
JSBSim integrates on the rotating WGS84 Earth, so gyros at rest read the Earth
rate (~7.3e-5 rad/s) and velocities are ground velocities (relative to ECEF).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import jsbsim
import numpy as np

from airframes.spec import Airframe
from common.errors import SflyError
from common.geodesy import LocalNed, geodetic_to_ecef_rad, ned_from_ecef_rows_rad

M_PER_FT = 0.3048
N_PER_LBF = 4.4482216152605
KG_PER_SLUG = N_PER_LBF / M_PER_FT      # 14.5939...

ROTOR_FAIL_NONE = 0       # healthy
ROTOR_FAIL_OFF = 1        # no speed, thrust or torque
ROTOR_FAIL_STUCK = 2      # speed frozen at its value when the failure starts


class FdmError(SflyError):
    """The JSBSim model could not be loaded or initialised."""


@dataclass(frozen=True)
class FdmState:
    """Vehicle state, all SI. Kinematics are at t_s; f_frd_mps2, a_ned_mps2 and the
    rotor outputs are what JSBSim evaluated at the start of the last tick (t_s - dt)."""
    t_s: float
    p_ned_m: np.ndarray           # CG position in the world NED frame
    v_ned_mps: np.ndarray         # CG velocity relative to the Earth
    q_wxyz: np.ndarray            # Hamilton, body FRD -> NED, w >= 0
    omega_frd_rps: np.ndarray     # inertial angular rate in body axes (what a gyro reads)
    f_frd_mps2: np.ndarray        # specific force, non-gravitational force / mass (z ~ -9.81 at rest)
    a_ned_mps2: np.ndarray        # d(v_ned)/dt
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float             # CG height above the WGS84 ellipsoid
    rotor_speed_norm: np.ndarray  # w per rotor, in [-1, 1]
    rotor_thrust_n: np.ndarray    # thrust per rotor along body -z
    on_ground: bool               # any landing-gear contact touches the ground


# Property names, in the order state() reads them.
_STATE_PROPS = (
    "simulation/sim-time-sec",
    "position/lat-geod-rad", "position/long-gc-rad", "position/geod-alt-ft",
    "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
    "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
    "velocities/pi-rad_sec", "velocities/qi-rad_sec", "velocities/ri-rad_sec",
    "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
    "velocities/u-fps", "velocities/v-fps", "velocities/w-fps",
    "accelerations/udot-ft_sec2", "accelerations/vdot-ft_sec2", "accelerations/wdot-ft_sec2",
    "forces/fbx-total-lbs", "forces/fby-total-lbs", "forces/fbz-total-lbs",
)


class _CaptureLogger(jsbsim.FGLogger):
    """Takes JSBSim's console output while a model loads; keeps it for FdmError."""

    def __init__(self) -> None:
        super().__init__()
        self.records: list[tuple[int, str]] = []

    def set_level(self, level) -> None:
        self.records.append((int(level), ""))

    def file_location(self, filename: str, line: int) -> None:
        self._append(f"{filename}:{line}: ")

    def message(self, message: str) -> None:
        self._append(message)

    def format(self, format) -> None:
        pass

    def flush(self) -> None:
        pass

    def _append(self, text: str) -> None:
        if not self.records:
            self.records.append((int(jsbsim.LogLevel.INFO), ""))
        level, old = self.records[-1]
        self.records[-1] = (level, old + text)

    def worst(self) -> str:
        """The messages of the highest level seen, on one line."""
        msgs = [(lvl, _one_line(txt)) for lvl, txt in self.records if txt.strip()]
        if not msgs:
            return ""
        top = max(lvl for lvl, _ in msgs)
        return "; ".join(txt for lvl, txt in msgs if lvl == top)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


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


class FlightDynamics:
    """One airframe's JSBSim model, stepped at a fixed dt.

    The world NED origin is (lat0, lon0, alt0). The vehicle starts at rest, level,
    heading yaw0, with its landing-gear reference point (gear_height_m below the
    CG) at p0_ned_m; the ground is flat at ground_alt_amsl_m (default alt0). So by
    default it rests on the ground with its CG at p_ned_m = (0, 0, -gear_height_m).
    """

    def __init__(self, airframe: Airframe, *, lat0_deg: float, lon0_deg: float, alt0_amsl_m: float,
                 dt_s: float = 0.001, p0_ned_m=(0.0, 0.0, 0.0), yaw0_rad: float = 0.0,
                 ground_alt_amsl_m: float | None = None):
        self.airframe = airframe
        self.dt_s = float(dt_s)
        self.ned = LocalNed(lat0_deg, lon0_deg, alt0_amsl_m)
        self.ground_alt_amsl_m = float(alt0_amsl_m if ground_alt_amsl_m is None else ground_alt_amsl_m)
        self.n_rotors = len(airframe.rotors)
        xml = airframe.jsbsim_xml
        if not xml.is_file():
            raise FdmError(f"{xml}: JSBSim model file not found")

        logger = _CaptureLogger()
        previous_logger = jsbsim.get_logger()
        jsbsim.set_logger(logger)
        try:
            self._fdm = self._load(xml, logger)
            self._init_conditions(np.asarray(p0_ned_m, dtype=float), float(yaw0_rad), xml, logger)
        finally:
            jsbsim.set_logger(previous_logger)

        pm = self._fdm.get_property_manager()

        def node(name: str):
            n = pm.get_node(name)
            if n is None:
                raise FdmError(f"{xml}: JSBSim model has no property {name}")
            return n

        self._state_nodes = [node(n) for n in _STATE_PROPS]
        self._cmd_nodes = [node(f"fcs/esc-cmd-norm[{i}]") for i in range(self.n_rotors)]
        self._fail_nodes = [node(f"fcs/rotor-fail[{i}]") for i in range(self.n_rotors)]
        self._speed_nodes = [node(f"fcs/rotor-speed-norm[{i}]") for i in range(self.n_rotors)]
        self._thrust_nodes = [node(f"fcs/rotor-thrust-n[{i}]") for i in range(self.n_rotors)]
        n_contacts = int(node("gear/num-units").get_double_value())
        self._wow_nodes = [node(f"contact/unit[{i}]/WOW") for i in range(n_contacts)]
        self._rotor_nodes = self._speed_nodes + self._thrust_nodes
        self._t_node = self._state_nodes[0]
        self._p0_ecef = tuple(self.ned.p0_ecef_m.tolist())
        self._c_n0_e = tuple(tuple(row) for row in self.ned.c_ned_ecef.tolist())
        self.mass_kg = node("inertia/mass-slugs").get_double_value() * KG_PER_SLUG
        self._lbf_to_mps2 = N_PER_LBF / self.mass_kg

    def _load(self, xml, logger: _CaptureLogger) -> jsbsim.FGFDMExec:
        folder = str(xml.parent)
        try:
            fdm = jsbsim.FGFDMExec(folder)
            fdm.set_debug_level(0)
            fdm.set_aircraft_path(folder)
            fdm.set_engine_path(folder)
            fdm.set_systems_path(folder)
            fdm.set_dt(self.dt_s)   # before loading: filters take their dt at load time
            ok = fdm.load_model(xml.stem, False)
        except jsbsim.BaseError as e:
            raise FdmError(f"{xml}: JSBSim could not load the model: {_one_line(e)}") from None
        if not ok:
            raise FdmError(f"{xml}: JSBSim could not load the model: {logger.worst() or 'no reason given'}")
        return fdm

    def _init_conditions(self, p0_ned_m: np.ndarray, yaw0_rad: float, xml, logger: _CaptureLogger) -> None:
        fdm = self._fdm
        lat, lon, alt = self.ned.geodetic_from_ned(p0_ned_m)
        cg_alt = alt + self.airframe.gear_height_m
        fdm["ic/lat-geod-deg"] = lat
        fdm["ic/long-gc-deg"] = lon
        fdm["ic/terrain-elevation-ft"] = self.ground_alt_amsl_m / M_PER_FT
        fdm["ic/h-agl-ft"] = (cg_alt - self.ground_alt_amsl_m) / M_PER_FT
        fdm["ic/phi-rad"] = 0.0
        fdm["ic/theta-rad"] = 0.0
        fdm["ic/psi-true-rad"] = yaw0_rad
        for name in ("ic/u-fps", "ic/v-fps", "ic/w-fps", "ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec"):
            fdm[name] = 0.0
        try:
            ok = fdm.run_ic()
        except jsbsim.BaseError as e:
            raise FdmError(f"{xml}: JSBSim could not initialise the model: {_one_line(e)}") from None
        if not ok:
            raise FdmError(f"{xml}: JSBSim could not initialise the model: {logger.worst() or 'no reason given'}")

    @property
    def t_s(self) -> float:
        return self._t_node.get_double_value()

    def set_motor_commands(self, u: Sequence[float]) -> None:
        """Rotor commands in [-1, 1] (JSBSim clips), rotor 1 first."""
        if len(u) != self.n_rotors:
            raise ValueError(f"expected {self.n_rotors} motor commands, got {len(u)}")
        for n, x in zip(self._cmd_nodes, u):
            n.set_double_value(float(x))

    def set_terrain_height(self, height_m: float) -> None:
        """The ground under the vehicle is height_m above the flat datum (a world's DEM, for contact)."""
        self._fdm["position/terrain-elevation-asl-ft"] = (self.ground_alt_amsl_m + float(height_m)) / M_PER_FT

    def set_rotor_failure(self, index0: int, mode: int) -> None:
        """Fail rotor index0 (0-based): ROTOR_FAIL_NONE, _OFF or _STUCK."""
        if not 0 <= index0 < self.n_rotors:
            raise ValueError(f"rotor index {index0} out of range 0..{self.n_rotors - 1}")
        if mode not in (ROTOR_FAIL_NONE, ROTOR_FAIL_OFF, ROTOR_FAIL_STUCK):
            raise ValueError(f"unknown rotor failure mode {mode}")
        self._fail_nodes[index0].set_double_value(float(mode))

    def step(self, n: int = 1) -> None:
        """Advance n ticks of dt_s."""
        run = self._fdm.run
        for _ in range(n):
            run()

    def state(self) -> FdmState:
        """The current state (pure-float math, one numpy buffer: ~10 us)."""
        (t, lat, lon, h_ft, vn, ve, vd, phi, theta, psi, pi, qi, ri, p, q, r,
         u, v, w, udot, vdot, wdot, fx, fy, fz) = [n.get_double_value() for n in self._state_nodes]
        alt = h_ft * M_PER_FT
        # Position: geodetic -> ECEF -> world NED.
        ex, ey, ez = geodetic_to_ecef_rad(lat, lon, alt)
        ox, oy, oz = self._p0_ecef
        p_ned = _mat_vec(self._c_n0_e, (ex - ox, ey - oy, ez - oz))
        # Local NED at the vehicle -> world NED, then body -> world NED.
        c_n0_n = _mat_mul_t(self._c_n0_e, ned_from_ecef_rows_rad(lat, lon))
        c_n0_b = _mat_mul(c_n0_n, _dcm_rows_from_euler(phi, theta, psi))
        v_ned = _mat_vec(c_n0_n, (vn * M_PER_FT, ve * M_PER_FT, vd * M_PER_FT))
        # Earth-relative acceleration in body axes: body-frame derivative + omega_b/e x v.
        a_ned = _mat_vec(c_n0_b, ((udot + q * w - r * v) * M_PER_FT, (vdot + r * u - p * w) * M_PER_FT,
                                  (wdot + p * v - q * u) * M_PER_FT))
        k = self._lbf_to_mps2
        buf = np.array((*p_ned, *v_ned, *_quat_from_rows(c_n0_b), pi, qi, ri, fx * k, fy * k, fz * k, *a_ned,
                        *[n.get_double_value() for n in self._rotor_nodes]))
        nr = self.n_rotors
        return FdmState(
            t_s=t, p_ned_m=buf[0:3], v_ned_mps=buf[3:6], q_wxyz=buf[6:10], omega_frd_rps=buf[10:13],
            f_frd_mps2=buf[13:16], a_ned_mps2=buf[16:19],
            lat_deg=math.degrees(lat), lon_deg=math.degrees(lon), alt_amsl_m=alt,
            rotor_speed_norm=buf[19:19 + nr], rotor_thrust_n=buf[19 + nr:19 + 2 * nr],
            on_ground=any(n.get_double_value() > 0.5 for n in self._wow_nodes),
        )
