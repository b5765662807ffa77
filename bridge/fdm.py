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
from numba import njit

from airframes.spec import Airframe
from common.errors import SflyError
from common.geodesy import WGS84_A_M, WGS84_E2, LocalNed

M_PER_FT = 0.3048
N_PER_LBF = 4.4482216152605
KG_PER_SLUG = N_PER_LBF / M_PER_FT      # 14.5939...

ROTOR_FAIL_NONE = 0       # healthy
ROTOR_FAIL_OFF = 1        # no speed, thrust or torque
ROTOR_FAIL_STUCK = 2      # speed frozen at its value when the failure starts


class FdmError(SflyError):
    """The JSBSim model could not be loaded or initialised."""


_new = object.__new__
_get_double = jsbsim.FGPropertyNode.get_double_value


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


@njit(cache=True)
def _state_kernel(vals, n_state, n_rotor_vals, p0, c_ne, k, buf):  # pragma: no cover - compiled
    """FlightDynamics.state's arithmetic on the property values `vals` (the state's, then the
    rotors', then the contacts' weight-on-wheels) into `buf`; returns whether a contact touches.
    Operation for operation the plain-float Python it was (geodetic_to_ecef_rad,
    ned_from_ecef_rows_rad, _mat_vec / _mat_mul / _mat_mul_t, _dcm_rows_from_euler,
    _quat_from_rows): the same bits."""
    lat, lon = vals[1], vals[2]
    alt = vals[3] * M_PER_FT
    vn, ve, vd = vals[4], vals[5], vals[6]
    phi, theta, psi = vals[7], vals[8], vals[9]
    p, q, r = vals[13], vals[14], vals[15]
    u, v, w = vals[16], vals[17], vals[18]
    udot, vdot, wdot = vals[19], vals[20], vals[21]
    # geodetic -> ECEF -> world NED
    s, c = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
    rr = (n + alt) * c
    d0 = rr * math.cos(lon) - p0[0]
    d1 = rr * math.sin(lon) - p0[1]
    d2 = (n * (1.0 - WGS84_E2) + alt) * s - p0[2]
    for i in range(3):
        buf[i] = c_ne[i, 0] * d0 + c_ne[i, 1] * d1 + c_ne[i, 2] * d2
    # local NED at the vehicle -> world NED (c_n0_n = c_ne @ N.T), then body -> world NED
    sl, cl = math.sin(lat), math.cos(lat)
    so, co = math.sin(lon), math.cos(lon)
    N = np.empty((3, 3))
    N[0, 0], N[0, 1], N[0, 2] = -sl * co, -sl * so, cl
    N[1, 0], N[1, 1], N[1, 2] = -so, co, 0.0
    N[2, 0], N[2, 1], N[2, 2] = -cl * co, -cl * so, -sl
    A = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            A[i, j] = N[j, 0] * c_ne[i, 0] + N[j, 1] * c_ne[i, 1] + N[j, 2] * c_ne[i, 2]
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    sp, cp = math.sin(psi), math.cos(psi)
    D = np.empty((3, 3))
    D[0, 0], D[0, 1], D[0, 2] = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
    D[1, 0], D[1, 1], D[1, 2] = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
    D[2, 0], D[2, 1], D[2, 2] = -st, sf * ct, cf * ct
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = D[0, j] * A[i, 0] + D[1, j] * A[i, 1] + D[2, j] * A[i, 2]
    x0, x1, x2 = vn * M_PER_FT, ve * M_PER_FT, vd * M_PER_FT
    for i in range(3):
        buf[3 + i] = A[i, 0] * x0 + A[i, 1] * x1 + A[i, 2] * x2
    # the quaternion of C (Shepperd's method, w >= 0)
    m00, m01, m02 = C[0, 0], C[0, 1], C[0, 2]
    m10, m11, m12 = C[1, 0], C[1, 1], C[1, 2]
    m20, m21, m22 = C[2, 0], C[2, 1], C[2, 2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        sq = 2.0 * math.sqrt(1.0 + tr)
        qw, qx, qy, qz = 0.25 * sq, (m21 - m12) / sq, (m02 - m20) / sq, (m10 - m01) / sq
    elif m00 > m11 and m00 > m22:
        sq = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        qw, qx, qy, qz = (m21 - m12) / sq, 0.25 * sq, (m01 + m10) / sq, (m02 + m20) / sq
    elif m11 > m22:
        sq = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        qw, qx, qy, qz = (m02 - m20) / sq, (m01 + m10) / sq, 0.25 * sq, (m12 + m21) / sq
    else:
        sq = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        qw, qx, qy, qz = (m10 - m01) / sq, (m02 + m20) / sq, (m12 + m21) / sq, 0.25 * sq
    kq = (1.0 if qw >= 0.0 else -1.0) / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    buf[6], buf[7], buf[8], buf[9] = qw * kq, qx * kq, qy * kq, qz * kq
    buf[10], buf[11], buf[12] = vals[10], vals[11], vals[12]
    buf[13], buf[14], buf[15] = vals[22] * k, vals[23] * k, vals[24] * k
    # Earth-relative acceleration in body axes: body-frame derivative + omega_b/e x v
    y0 = (udot + q * w - r * v) * M_PER_FT
    y1 = (vdot + r * u - p * w) * M_PER_FT
    y2 = (wdot + p * v - q * u) * M_PER_FT
    for i in range(3):
        buf[16 + i] = C[i, 0] * y0 + C[i, 1] * y1 + C[i, 2] * y2
    for i in range(n_rotor_vals):
        buf[19 + i] = vals[n_state + i]
    for i in range(n_state + n_rotor_vals, vals.shape[0]):
        if vals[i] > 0.5:
            return True
    return False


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
        self._p0_ecef = np.array(self.ned.p0_ecef_m, dtype=float)
        self._c_n0_e = np.ascontiguousarray(self.ned.c_ned_ecef, dtype=float)
        self._all_nodes = self._state_nodes + self._rotor_nodes + self._wow_nodes
        self._n_all = len(self._all_nodes)
        self.mass_kg = node("inertia/mass-slugs").get_double_value() * KG_PER_SLUG
        self._lbf_to_mps2 = N_PER_LBF / self.mass_kg
        self.state()               # compiles _state_kernel (or loads it from numba's cache) now, not in a tick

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
        if n == 1:                 # (every tick: the loop's setting-up cost 1.8 us beside run's 6)
            self._fdm.run()
            return
        run = self._fdm.run
        for _ in range(n):
            run()

    def state(self) -> FdmState:
        """The current state: the properties read, the arithmetic compiled (_state_kernel)."""
        vals = np.fromiter(map(_get_double, self._all_nodes), float, self._n_all)     # 2.8 us; a list 4.3
        nr = self.n_rotors
        buf = np.empty(19 + 2 * nr)
        on_ground = _state_kernel(vals, len(self._state_nodes), 2 * nr, self._p0_ecef, self._c_n0_e,
                                  self._lbf_to_mps2, buf)
        lat, lon, h_ft = vals[1:4].tolist()
        # (a frozen dataclass's __init__ sets its 13 fields through object.__setattr__, 2.6 us at
        # every tick; filling the new instance's __dict__ makes the same object in 1.1 us)
        st = _new(FdmState)
        st.__dict__.update(
            t_s=float(vals[0]), p_ned_m=buf[0:3], v_ned_mps=buf[3:6], q_wxyz=buf[6:10], omega_frd_rps=buf[10:13],
            f_frd_mps2=buf[13:16], a_ned_mps2=buf[16:19],
            lat_deg=math.degrees(lat), lon_deg=math.degrees(lon), alt_amsl_m=h_ft * M_PER_FT,
            rotor_speed_norm=buf[19:19 + nr], rotor_thrust_n=buf[19 + nr:19 + 2 * nr],
            on_ground=bool(on_ground),
        )
        return st
