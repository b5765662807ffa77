"""The FCU's parameter store: every figure a ground station may change, with its type,
range and unit, persisted per vehicle and restored on restart.

Names are PX4's where PX4 has the parameter (QGroundControl, MAVSDK and MAVProxy users
know them), at most 16 characters (MAVLink's param_id). Values are in the parameter's
unit (PX4's: tilt in degrees, rates in deg/s); the controllers' dataclasses keep SI
units, and the ``*_from_params`` helpers at the bottom convert. Defaults are read from
those dataclasses, so a figure is written down in exactly one place.

Types are MAVLink's: MAV_PARAM_TYPE_REAL32 (a Python float) or MAV_PARAM_TYPE_INT32
(a Python int; booleans are INT32 0/1). A REAL32 value is kept as the double it was set
to; on the wire it travels as float32 (see autopilot/param_service.py).

Persistence: a small JSON object {name: value} holding the values that differ from
their defaults (as PX4 saves only changed parameters), so a later change of a default
in the code reaches vehicles that never touched that parameter. It is rewritten
atomically (temporary file + os.replace) after every successful set. Reading it never
raises: unknown names, wrongly typed or out-of-range values are skipped with a warning
each; a corrupt file gives one warning and the defaults, and is left alone until the
first successful set, which keeps it as ``<name>.corrupt`` before writing a new one.
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import math
import numbers
import os
import struct
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

from pymavlink.dialects.v20 import development as mavlink

from autopilot.attitude import AttitudeControlGains
from autopilot.attitude_estimator import AttitudeGains
from autopilot.commander import CommanderConfig
from autopilot.position import PositionControlGains
from autopilot.position_estimator import PositionEstimator
from autopilot.telemetry import DEFAULT_RATES_HZ
from common.errors import SflyError
from common.files import atomic_write

log = logging.getLogger(__name__)

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32      # 9
INT32 = mavlink.MAV_PARAM_TYPE_INT32        # 6
TYPE_NAMES = {REAL32: "REAL32", INT32: "INT32"}
PARAM_ID_LEN = 16                           # MAVLink param_id: 16 chars, NUL only when shorter

# INT32 values travel bytewise inside a float32. Python carries that float as a double,
# and a float32 -> double -> float32 round trip quiets signalling NaNs, which would
# change the int32s 0x7f800001..0x7fbfffff and 0xff800001..0xffbfffff. Ranges of INT32
# parameters must stay clear of them.
INT32_SAFE_MIN = -(1 << 22)                 # 0xffc00000, a quiet NaN pattern: survives
INT32_SAFE_MAX = 0x7f800000                 # +inf pattern: survives

DEG = math.pi / 180.0

# COM_OBL_ACT values (offboard loss action), numbered as PX4 numbers them.
OBL_ACT_LAND, OBL_ACT_HOLD, OBL_ACT_RTL = 0, 1, 2
# COM_LOW_BAT_ACT values, PX4's numbering (1 is PX4's old "Return at critical level").
LOW_BAT_ACT_WARN, LOW_BAT_ACT_RTL, LOW_BAT_ACT_LAND, LOW_BAT_ACT_RTL_THEN_LAND = 0, 1, 2, 3


class ParamError(SflyError):
    """A parameter cannot be read or set; the message is one line naming it and why."""


class UnknownParamError(ParamError):
    """No parameter of that name or index."""


class ParamValueError(ParamError):
    """The value is not acceptable for the parameter: out of range, NaN, not an integer, wrong type."""


@dataclass(frozen=True)
class ParamDef:
    name: str
    type: int                    # MAV_PARAM_TYPE_REAL32 or MAV_PARAM_TYPE_INT32
    default: float | int
    min: float | int
    max: float | int
    unit: str
    description: str
    reboot_required: bool = False

    def __post_init__(self) -> None:
        n = self.name
        if not (isinstance(n, str) and n and len(n) <= PARAM_ID_LEN and n.isascii() and n.isprintable()
                and " " not in n):
            raise ParamError(f"parameter name {n!r} must be 1..{PARAM_ID_LEN} printable ASCII characters")
        if self.type not in TYPE_NAMES:
            raise ParamError(f"parameter {n}: type {self.type} is neither REAL32 ({REAL32}) nor INT32 ({INT32})")
        if not self.min <= self.max:
            raise ParamError(f"parameter {n}: min {self.min} above max {self.max}")
        if self.type == INT32:
            for what in ("default", "min", "max"):
                v = getattr(self, what)
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ParamError(f"parameter {n}: INT32 {what} {v!r} is not an int")
            if self.min < INT32_SAFE_MIN or self.max > INT32_SAFE_MAX:
                raise ParamError(f"parameter {n}: INT32 range {self.min}..{self.max} outside "
                                 f"{INT32_SAFE_MIN}..{INT32_SAFE_MAX} (bytewise float encoding)")
        elif not all(isinstance(v, numbers.Real) and math.isfinite(v) for v in (self.default, self.min, self.max)):
            raise ParamError(f"parameter {n}: REAL32 default/min/max must be finite numbers")
        if not self.min <= self.default <= self.max:
            raise ParamError(f"parameter {n}: default {self.default} outside {self.min}..{self.max}")

    @property
    def type_name(self) -> str:
        return TYPE_NAMES[self.type]


def _f32(x: float) -> float:
    """x rounded to the nearest float32 (what the wire carries)."""
    try:
        return struct.unpack("<f", struct.pack("<f", x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)


def _fmt(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _r(x: float) -> float:
    """A default converted to the parameter's unit, without the conversion's last-bit noise."""
    return float(f"{x:.12g}")


def _real(name, default, lo, hi, unit, description, **kw) -> ParamDef:
    return ParamDef(name, REAL32, _r(float(default)), float(lo), float(hi), unit, description, **kw)


def _int(name, default, lo, hi, unit, description, **kw) -> ParamDef:
    return ParamDef(name, INT32, int(default), int(lo), int(hi), unit, description, **kw)


# --------------------------------------------------------------------------- definitions
_ATT = AttitudeControlGains()
_POS = PositionControlGains()
_CMD = CommanderConfig()
_EST = AttitudeGains()
_PE = inspect.signature(PositionEstimator.__init__).parameters


def _cmd(field: str, fallback):
    """A CommanderConfig default, or `fallback` while commander.py does not have the field yet."""
    return getattr(_CMD, field, fallback)


# message name -> stream-rate parameter; names not listed get "SR_" + a truncated name
_STREAM_SHORT_NAMES = {
    "HEARTBEAT": "SR_HEARTBEAT",
    "SYS_STATUS": "SR_SYS_STATUS",
    "SYSTEM_TIME": "SR_SYSTEM_TIME",
    "EXTENDED_SYS_STATE": "SR_EXT_SYS_STATE",
    "CURRENT_MODE": "SR_CURRENT_MODE",
    "ATTITUDE": "SR_ATTITUDE",
    "ATTITUDE_QUATERNION": "SR_ATTITUDE_QUAT",
    "ATTITUDE_TARGET": "SR_ATT_TARGET",
    "LOCAL_POSITION_NED": "SR_LOCAL_POS",
    "GLOBAL_POSITION_INT": "SR_GLOBAL_POS",
    "GPS_GLOBAL_ORIGIN": "SR_GPS_ORIGIN",
    "HOME_POSITION": "SR_HOME_POS",
    "VFR_HUD": "SR_VFR_HUD",
    "HIGHRES_IMU": "SR_HIGHRES_IMU",
    "BATTERY_STATUS": "SR_BATTERY",
    "POSITION_TARGET_LOCAL_NED": "SR_POS_TARGET",
    "MISSION_CURRENT": "SR_MISSION_CUR",
    "AVAILABLE_MODES_MONITOR": "SR_MODES_MONITOR",
}


def _stream_param_names(messages: Iterable[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    taken: set[str] = set()
    for msg in messages:
        name = _STREAM_SHORT_NAMES.get(msg) or ("SR_" + msg)[:PARAM_ID_LEN]
        k = 2
        while name in taken:                    # truncation collided: number it
            suffix = str(k)
            name = (("SR_" + msg)[:PARAM_ID_LEN - len(suffix)]) + suffix
            k += 1
        taken.add(name)
        out[msg] = name
    return out


STREAM_RATE_PARAMS: dict[str, str] = _stream_param_names(DEFAULT_RATES_HZ)
STREAM_RATE_MESSAGES: dict[str, str] = {p: m for m, p in STREAM_RATE_PARAMS.items()}   # parameter -> message

_RATE_NOTE = "the rate loop gives an angular acceleration (times the inertia: torque), not PX4's normalised torque"

DEFINITIONS: tuple[ParamDef, ...] = (
    # --- attitude (LLP, 1 kHz) -------------------------------------------------
    _real("MC_ROLL_P", _ATT.kp_roll_pitch, 0.1, 30.0, "1/s", "Roll angle P gain: body rate per angle error"),
    _real("MC_PITCH_P", _ATT.kp_roll_pitch, 0.1, 30.0, "1/s", "Pitch angle P gain: body rate per angle error"),
    _real("MC_YAW_P", _ATT.kp_yaw, 0.1, 20.0, "1/s", "Yaw angle P gain: body rate per angle error"),
    _real("MC_ROLLRATE_P", _ATT.kp_rate_rp, 0.1, 200.0, "1/s", f"Roll rate P gain; {_RATE_NOTE}"),
    _real("MC_ROLLRATE_I", _ATT.ki_rate_rp, 0.0, 200.0, "1/s^2", "Roll rate I gain"),
    _real("MC_ROLLRATE_D", _ATT.kd_rate_rp, 0.0, 10.0, "", "Roll rate D gain (on the measured rate)"),
    _real("MC_PITCHRATE_P", _ATT.kp_rate_rp, 0.1, 200.0, "1/s", f"Pitch rate P gain; {_RATE_NOTE}"),
    _real("MC_PITCHRATE_I", _ATT.ki_rate_rp, 0.0, 200.0, "1/s^2", "Pitch rate I gain"),
    _real("MC_PITCHRATE_D", _ATT.kd_rate_rp, 0.0, 10.0, "", "Pitch rate D gain (on the measured rate)"),
    _real("MC_YAWRATE_P", _ATT.kp_rate_yaw, 0.1, 200.0, "1/s", f"Yaw rate P gain; {_RATE_NOTE}"),
    _real("MC_YAWRATE_I", _ATT.ki_rate_yaw, 0.0, 200.0, "1/s^2", "Yaw rate I gain"),
    _real("MC_ROLLRATE_MAX", _ATT.rate_max_rp_rps / DEG, 10.0, 1800.0, "deg/s",
          "Roll and pitch rate limit of the attitude loop"),
    _real("MC_YAWRATE_MAX", _ATT.rate_max_yaw_rps / DEG, 10.0, 1800.0, "deg/s", "Yaw rate limit of the attitude loop"),
    # --- attitude estimator (Mahony filter; PX4's attitude_estimator_q names) ---------
    _real("ATT_W_ACC", _EST.kp_accel, 0.0, 10.0, "1/s", "Attitude filter: weight of the accelerometer (tilt)"),
    _real("ATT_W_MAG", _EST.kp_mag, 0.0, 10.0, "1/s", "Attitude filter: weight of the magnetometer (heading)"),
    _real("ATT_W_EXT_HDG", _EST.kp_external, 0.0, 20.0, "1/s",
          "Attitude filter: weight of an external attitude (motion capture, vision)"),
    _real("ATT_W_GYRO_BIAS", _EST.ki_bias, 0.0, 1.0, "1/s", "Attitude filter: gyro bias integrator gain"),
    _real("ATT_BIAS_MAX", _EST.bias_limit_rps, 0.0, 2.0, "rad/s", "Attitude filter: gyro bias limit"),
    _real("ATT_EXT_HOLD_T", _EST.external_hold_s, 0.0, 30.0, "s",
          "Attitude filter: after an external attitude stops, the gyro alone this long before the "
          "accelerometer and magnetometer take over (they cannot tell tilt from acceleration)"),
    # --- position control (HLP, 250 Hz) -----------------------------------------------
    _real("MPC_XY_P", _POS.kp_xy, 0.05, 10.0, "1/s", "Horizontal position P gain: velocity per position error"),
    _real("MPC_Z_P", _POS.kp_z, 0.05, 10.0, "1/s", "Vertical position P gain: velocity per position error"),
    _real("MPC_XY_VEL_P_ACC", _POS.kp_vel_xy, 0.1, 20.0, "1/s", "Horizontal velocity P gain: acceleration per velocity error"),
    _real("MPC_XY_VEL_I_ACC", _POS.ki_vel_xy, 0.0, 20.0, "1/s^2", "Horizontal velocity I gain"),
    _real("MPC_XY_VEL_D_ACC", _POS.kd_vel_xy, 0.0, 5.0, "", "Horizontal velocity D gain (on the measured velocity)"),
    _real("MPC_Z_VEL_P_ACC", _POS.kp_vel_z, 0.1, 30.0, "1/s", "Vertical velocity P gain: acceleration per velocity error"),
    _real("MPC_Z_VEL_I_ACC", _POS.ki_vel_z, 0.0, 30.0, "1/s^2", "Vertical velocity I gain"),
    _real("MPC_XY_VEL_MAX", _POS.v_max_xy_mps, 0.1, 20.0, "m/s", "Maximum horizontal velocity"),
    _real("MPC_Z_VEL_MAX_UP", _POS.v_max_up_mps, 0.1, 8.0, "m/s", "Maximum ascent velocity"),
    _real("MPC_Z_VEL_MAX_DN", _POS.v_max_down_mps, 0.1, 4.0, "m/s", "Maximum descent velocity"),
    _real("MPC_TILTMAX_AIR", _POS.tilt_max_rad / DEG, 5.0, 80.0, "deg", "Maximum tilt in the air"),
    _real("MPC_THR_MIN", _POS.thrust_min_fraction, 0.05, 0.5, "norm",
          "Minimum collective thrust in the air (fraction of the maximum); keeps attitude authority"),
    _real("MPC_THR_MAX", _POS.thrust_max_fraction, 0.5, 1.0, "norm", "Maximum collective thrust (fraction of the maximum)"),
    _real("MPC_XY_CRUISE", _cmd("cruise_speed_mps", 3.0), 0.1, 20.0, "m/s",
          "Horizontal speed in missions and return"),
    _real("MPC_TKO_SPEED", _CMD.takeoff_speed_mps, 0.1, 5.0, "m/s", "Take-off climb speed"),
    _real("MPC_LAND_SPEED", _CMD.land_speed_mps, 0.1, 3.0, "m/s", "Landing descent speed"),
    # --- commander, navigation ---------------------------------------------------------
    _real("MIS_TAKEOFF_ALT", _CMD.takeoff_alt_default_m, 0.3, _CMD.takeoff_alt_max_m, "m",
          "Take-off height above home when the command gives none"),
    _real("NAV_ACC_RAD", _cmd("acceptance_radius_m", 1.0), 0.05, 200.0, "m", "Waypoint acceptance radius"),
    _real("COM_DISARM_LAND", _CMD.disarm_after_land_s, -1.0, 20.0, "s",
          "Disarm this long after landing; a value <= 0 disables (PX4)"),
    _real("COM_DISARM_PRFLT", _CMD.disarm_preflight_s, -1.0, 20.0, "s",
          "Disarm this long after arming without take-off; a value <= 0 disables (PX4)"),
    # --- failsafes -----------------------------------------------------------------
    _real("COM_OF_LOSS_T", _cmd("offboard_loss_s", 1.0), 0.0, 60.0, "s",
          "Offboard setpoints lost for this long trigger COM_OBL_ACT"),
    _int("COM_OBL_ACT", _cmd("offboard_loss_action", OBL_ACT_HOLD), 0, 2, "",
         "Offboard loss action: 0 land, 1 hold, 2 return (PX4 numbering)"),
    _real("RTL_RETURN_ALT", _cmd("rtl_return_alt_m", 10.0), 0.0, 150.0, "m", "Return: climb to this height above home"),
    _real("RTL_DESCEND_ALT", _cmd("rtl_descend_alt_m", 5.0), 0.0, 100.0, "m",
          "Return: descend to this height above home before landing"),
    _real("BAT_LOW_THR", 0.15, 0.12, 0.5, "norm", "Battery low threshold: remaining charge fraction (warning)"),
    _real("BAT_CRIT_THR", 0.07, 0.05, 0.25, "norm", "Battery critical threshold: remaining charge fraction"),
    _real("BAT_EMERGEN_THR", 0.05, 0.03, 0.1, "norm", "Battery emergency threshold: remaining charge fraction"),
    _int("COM_LOW_BAT_ACT", LOW_BAT_ACT_RTL_THEN_LAND, 0, 3, "",
         "Battery failsafe: 0 warn only, 1 return at critical, 2 land at critical, "
         "3 return at critical and land at emergency (PX4's default is 0)"),
    _real("COM_ARM_BAT_MIN", _cmd("arm_battery_min", 0.1), 0.0, 0.9, "norm",
          "Arming refused below this remaining charge fraction; 0 disables"),
    _int("SYS_FAILURE_EN", 0, 0, 1, "", "Enable failure injection (MAV_CMD_INJECT_FAILURE): 0 off, 1 on"),
    # --- rotor failure: detection and redundancy (paper Fig. 2) ----------------------------
    _int("FD_MOT_EN", 1, 0, 1, "", "Detect a failed rotor from IMU residuals against the commands: 0 off, 1 on"),
    _real("FD_MOT_THR", 0.5, 0.1, 1.0, "", "Detection: share of a rotor's expected thrust that must be missing"),
    _int("CA_FAILURE_MODE", 1, 0, 1, "",
         "On a detected rotor failure: 0 ignore, 1 switch to the redundancy allocation (as PX4's CA_FAILURE_MODE)"),
    _int("MAV_SYS_ID", 1, 1, 255, "", "MAVLink system id of this vehicle; takes effect on restart",
         reboot_required=True),
    # --- estimator noise assumptions ----------------------------------------------------
    _real("EKF2_GYR_NOISE", 0.015, 0.0001, 0.1, "rad/s", "Rate gyro noise assumed by the estimator"),
    _real("EKF2_ACC_NOISE", _PE["accel_noise_mps2_rthz"].default, 0.01, 2.0, "m/s^2/sqrt(Hz)",
          "Accelerometer noise assumed by the position estimator"),
    _real("EKF2_ACC_B_NOISE", _PE["bias_walk_mps3_rthz"].default, 0.0001, 0.5, "m/s^3/sqrt(Hz)",
          "Accelerometer bias random walk assumed by the position estimator"),
    _real("EKF2_EVP_NOISE", 0.002, 0.0001, 10.0, "m",
          "Standard deviation of external (motion capture, vision) position measurements"),
    _real("EKF2_BARO_NOISE", 0.5, 0.01, 15.0, "m",
          "Standard deviation of the barometric height, fused when no external source aids the position"),
    # --- external vision (the companion's VIO: ODOMETRY / VISION_POSITION_ESTIMATE) --------
    _int("EKF2_EV_CTRL", 15, 0, 15, "",
         "External vision fusion, bitmask: 1 horizontal position, 2 vertical position, 4 velocity, "
         "8 yaw (here the whole attitude, as motion capture gives it)"),
    _real("EKF2_EV_DELAY", 0.0, 0.0, 300.0, "ms",
          "External vision delay relative to the IMU, on top of the message's age"),
    _int("EKF2_EV_NOISE_MD", 0, 0, 1, "",
         "External vision noise: 0 the message's covariance, floored by EKF2_EVP_NOISE/EKF2_EVV_NOISE; "
         "1 those parameters"),
    _real("EKF2_EVV_NOISE", 0.1, 0.01, 10.0, "m/s", "Standard deviation of external vision velocity"),
    _real("EKF2_EVP_GATE", 5.0, 1.0, 10.0, "SD", "External vision position innovation gate"),
    _real("EKF2_EVV_GATE", 3.0, 1.0, 10.0, "SD", "External vision velocity innovation gate"),
    _int("EKF2_NOAID_TOUT", int(round(_cmd("position_timeout_s", 5.0) * 1e6)), 500_000, 10_000_000, "us",
         "Longest inertial dead reckoning without position aiding; the position is invalid after it"),
    _int("COM_POS_FS_DELAY", int(round(_cmd("position_failsafe_delay_s", 1.0))), 1, 100, "s",
         "Position invalid for this long: failsafe (land)"),
    # --- telemetry stream rates (GCS links) ------------------------------------------------
    *(_real(param, DEFAULT_RATES_HZ[msg], 0.0, 100.0, "Hz", f"{msg} rate on GCS links; 0 = off")
      for msg, param in STREAM_RATE_PARAMS.items()),
)


def with_defaults(definitions: Iterable[ParamDef], **defaults) -> tuple[ParamDef, ...]:
    """The definitions with some defaults replaced, e.g. with_defaults(DEFINITIONS, MAV_SYS_ID=2)."""
    defs = tuple(definitions)
    unknown = set(defaults) - {d.name for d in defs}
    if unknown:
        raise UnknownParamError(f"no parameter {sorted(unknown)[0]} to give a default to")
    return tuple(dataclasses.replace(d, default=defaults[d.name]) if d.name in defaults else d for d in defs)


# --------------------------------------------------------------------------- the store
class ParamStore:
    """Parameter values in force, indexed as MAVLink indexes them (definition order)."""

    def __init__(self, definitions: Iterable[ParamDef] = DEFINITIONS, path: Path | str | None = None):
        self._defs: tuple[ParamDef, ...] = tuple(definitions)
        self._index: dict[str, int] = {}
        for i, d in enumerate(self._defs):
            if d.name in self._index:
                raise ParamError(f"parameter {d.name} defined twice")
            self._index[d.name] = i
        self._values: list[float | int] = [d.default for d in self._defs]
        self._callbacks: list[Callable[[str, float | int], None]] = []
        self._lock = threading.RLock()
        self._foreign: dict[str, object] = {}     # names in the file we do not know: kept on rewrite
        self._corrupt = False
        self.path = Path(path) if path is not None else None
        if self.path is not None:
            self._load()

    # --- lookup ------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._defs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self) -> Iterator[ParamDef]:
        return iter(self._defs)

    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self._defs)

    def index_of(self, name: str) -> int:
        try:
            return self._index[name]
        except (KeyError, TypeError):
            raise UnknownParamError(f"unknown parameter {name!r}") from None

    def by_index(self, index: int) -> ParamDef:
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(self._defs):
            raise UnknownParamError(f"no parameter at index {index!r} (0..{len(self._defs) - 1})")
        return self._defs[index]

    def definition(self, name: str) -> ParamDef:
        return self._defs[self.index_of(name)]

    def get(self, name: str) -> float | int:
        return self._values[self.index_of(name)]

    def as_dict(self) -> dict[str, float | int]:
        """Every parameter's value in force, in index order."""
        with self._lock:
            return {d.name: v for d, v in zip(self._defs, self._values)}

    # --- change ------------------------------------------------------------------
    def validate(self, name: str, value) -> float | int:
        """The value `set` would put in force, or ParamError; changes nothing."""
        return _coerce(self.definition(name), value)

    def set(self, name: str, value, *, persist: bool = True) -> float | int:
        """Put a value in force and return it (an int for INT32, a float for REAL32).

        Raises UnknownParamError or ParamValueError (one line) and changes nothing when
        refused. With a path, the store is persisted afterwards (persist=False defers that
        to an explicit persist(), for batches); a failed write is logged, not raised."""
        with self._lock:
            i = self.index_of(name)
            v = _coerce(self._defs[i], value)
            self._values[i] = v
            if persist and self.path is not None:
                try:
                    self.persist()
                except ParamError as exc:
                    log.error("%s", exc)
            callbacks = list(self._callbacks)
        for cb in callbacks:
            try:
                cb(name, v)
            except Exception:                               # a subscriber's bug must not undo a set
                log.exception("parameter %s: on_change callback %r failed", name, cb)
        return v

    def on_change(self, callback: Callable[[str, float | int], None]) -> Callable[[str, float | int], None]:
        """Call callback(name, value) after every successful set; returns callback."""
        self._callbacks.append(callback)
        return callback

    # --- persistence -----------------------------------------------------------------
    def persist(self) -> None:
        """Write the non-default values to `path` atomically; ParamError if that fails."""
        if self.path is None:
            raise ParamError("parameter store has no file to persist to")
        with self._lock:
            data: dict[str, object] = dict(self._foreign)
            for d, v in zip(self._defs, self._values):
                if v != d.default:
                    data[d.name] = v
            path = self.path
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                if self._corrupt and path.exists():
                    keep = path.with_name(path.name + ".corrupt")
                    os.replace(path, keep)
                    log.warning("parameter file %s: kept the unreadable file as %s", path, keep)
                self._corrupt = False
                atomic_write(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
            except OSError as exc:
                raise ParamError(f"cannot write parameter file {path}: {exc.strerror or exc}") from None
            except SflyError as exc:          # atomic_write's "cannot write PATH: why"
                raise ParamError(str(exc).replace("cannot write ", "cannot write parameter file ", 1)) from None

    def _load(self) -> None:
        path = self.path
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            log.info("parameter file %s does not exist yet: defaults", path)
            return
        except (OSError, UnicodeDecodeError) as exc:
            self._corrupt = not isinstance(exc, OSError)
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
            log.warning("parameter file %s cannot be read (%s): using defaults", path, why)
            return
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            data, why = None, f"not JSON: {exc.msg} at line {exc.lineno}"
        except (ValueError, RecursionError) as exc:    # an integer of more digits than Python converts; deep nesting
            data, why = None, f"not JSON we read: {type(exc).__name__}"
        else:
            why = "not a JSON object"
        if not isinstance(data, dict):
            self._corrupt = True
            log.warning("parameter file %s is corrupt (%s): using defaults", path, why)
            return
        for name, raw in data.items():
            if name not in self._index:
                log.warning("parameter file %s: unknown parameter %r ignored", path, name)
                self._foreign[name] = raw
                continue
            d = self._defs[self._index[name]]
            try:
                self._values[self._index[name]] = _coerce(d, raw)
            except ParamError as exc:
                log.warning("parameter file %s: %s; default %s kept", path, exc, _fmt(d.default))


def _coerce(d: ParamDef, value) -> float | int:
    """The value in force for `value` set on parameter d, or ParamValueError."""
    n = d.name
    if isinstance(value, bool):
        value = int(value)
    if not isinstance(value, numbers.Real):
        raise ParamValueError(f"{n}: {value!r} is not a number")
    if isinstance(value, numbers.Integral):
        value = int(value)
    elif not math.isfinite(float(value)):
        raise ParamValueError(f"{n}: {_fmt(float(value))} is not a finite number")
    if d.type == INT32:
        if not isinstance(value, int):
            f = float(value)
            if not f.is_integer():
                raise ParamValueError(f"{n}: INT32 parameter needs an integer, got {_fmt(f)}")
            value = int(f)
        if not d.min <= value <= d.max:
            raise ParamValueError(f"{n}: {value} outside {d.min}..{d.max}{_unit(d)}")
        return value
    try:
        v = float(value)
    except OverflowError:                               # an integer beyond any float
        raise ParamValueError(f"{n}: an integer beyond REAL32, outside {_fmt(d.min)}..{_fmt(d.max)}") from None
    if not d.min <= v <= d.max:
        # a bound sent as float32 is a hair off the double bound: accept what the wire cannot tell apart
        if _f32(d.min) <= _f32(v) <= _f32(d.max):
            return min(d.max, max(d.min, v))
        raise ParamValueError(f"{n}: {_fmt(v)} outside {_fmt(d.min)}..{_fmt(d.max)}{_unit(d)}")
    return v


def _unit(d: ParamDef) -> str:
    return f" {d.unit}" if d.unit and d.unit != "norm" else ""


# --------------------------------------------------------------------------- to the controllers
# (dataclass field, parameter, factor): field = parameter value * factor.
# MC_PITCH_P and MC_PITCHRATE_* have no field until AttitudeControlGains splits roll and pitch.
ATTITUDE_GAIN_PARAMS = (
    ("kp_roll_pitch", "MC_ROLL_P", 1.0),
    ("kp_roll", "MC_ROLL_P", 1.0),
    ("kp_pitch", "MC_PITCH_P", 1.0),
    ("kp_yaw", "MC_YAW_P", 1.0),
    ("rate_max_rp_rps", "MC_ROLLRATE_MAX", DEG),
    ("rate_max_yaw_rps", "MC_YAWRATE_MAX", DEG),
    ("kp_rate_rp", "MC_ROLLRATE_P", 1.0),
    ("ki_rate_rp", "MC_ROLLRATE_I", 1.0),
    ("kd_rate_rp", "MC_ROLLRATE_D", 1.0),
    ("kp_rate_roll", "MC_ROLLRATE_P", 1.0),
    ("ki_rate_roll", "MC_ROLLRATE_I", 1.0),
    ("kd_rate_roll", "MC_ROLLRATE_D", 1.0),
    ("kp_rate_pitch", "MC_PITCHRATE_P", 1.0),
    ("ki_rate_pitch", "MC_PITCHRATE_I", 1.0),
    ("kd_rate_pitch", "MC_PITCHRATE_D", 1.0),
    ("kp_rate_yaw", "MC_YAWRATE_P", 1.0),
    ("ki_rate_yaw", "MC_YAWRATE_I", 1.0),
)
ATTITUDE_ESTIMATOR_PARAMS = (
    ("kp_accel", "ATT_W_ACC", 1.0),
    ("kp_mag", "ATT_W_MAG", 1.0),
    ("kp_external", "ATT_W_EXT_HDG", 1.0),
    ("ki_bias", "ATT_W_GYRO_BIAS", 1.0),
    ("bias_limit_rps", "ATT_BIAS_MAX", 1.0),
    ("external_hold_s", "ATT_EXT_HOLD_T", 1.0),
)
POSITION_GAIN_PARAMS = (
    ("kp_xy", "MPC_XY_P", 1.0),
    ("kp_z", "MPC_Z_P", 1.0),
    ("kp_vel_xy", "MPC_XY_VEL_P_ACC", 1.0),
    ("ki_vel_xy", "MPC_XY_VEL_I_ACC", 1.0),
    ("kd_vel_xy", "MPC_XY_VEL_D_ACC", 1.0),
    ("kp_vel_z", "MPC_Z_VEL_P_ACC", 1.0),
    ("ki_vel_z", "MPC_Z_VEL_I_ACC", 1.0),
    ("v_max_xy_mps", "MPC_XY_VEL_MAX", 1.0),
    ("v_max_up_mps", "MPC_Z_VEL_MAX_UP", 1.0),
    ("v_max_down_mps", "MPC_Z_VEL_MAX_DN", 1.0),
    ("tilt_max_rad", "MPC_TILTMAX_AIR", DEG),
    ("thrust_min_fraction", "MPC_THR_MIN", 1.0),
    ("thrust_max_fraction", "MPC_THR_MAX", 1.0),
)
COMMANDER_PARAMS = (
    ("takeoff_alt_default_m", "MIS_TAKEOFF_ALT", 1.0),
    ("takeoff_speed_mps", "MPC_TKO_SPEED", 1.0),
    ("land_speed_mps", "MPC_LAND_SPEED", 1.0),
    ("disarm_after_land_s", "COM_DISARM_LAND", 1.0),
    ("disarm_preflight_s", "COM_DISARM_PRFLT", 1.0),
    ("offboard_loss_s", "COM_OF_LOSS_T", 1.0),
    ("offboard_loss_action", "COM_OBL_ACT", None),      # None: copied as is (an int)
    ("arm_battery_min", "COM_ARM_BAT_MIN", 1.0),
    ("rtl_return_alt_m", "RTL_RETURN_ALT", 1.0),
    ("rtl_descend_alt_m", "RTL_DESCEND_ALT", 1.0),
    ("acceptance_radius_m", "NAV_ACC_RAD", 1.0),
    ("cruise_speed_mps", "MPC_XY_CRUISE", 1.0),
    ("position_timeout_s", "EKF2_NOAID_TOUT", 1e-6),           # us -> s
    ("position_failsafe_delay_s", "COM_POS_FS_DELAY", 1.0),
)


def config_from_params(base, store: ParamStore, table) -> object:
    """`base` (a frozen dataclass) with the fields of `table` that it has taken from the store."""
    have = {f.name for f in dataclasses.fields(base)}
    changes = {}
    for field, param, factor in table:
        if field in have and param in store:
            v = store.get(param)
            changes[field] = v if factor is None else v * factor
    return dataclasses.replace(base, **changes)


def attitude_gains_from_params(store: ParamStore, base: AttitudeControlGains | None = None) -> AttitudeControlGains:
    return config_from_params(base or AttitudeControlGains(), store, ATTITUDE_GAIN_PARAMS)


def attitude_estimator_gains_from_params(store: ParamStore, base: AttitudeGains | None = None) -> AttitudeGains:
    return config_from_params(base or AttitudeGains(), store, ATTITUDE_ESTIMATOR_PARAMS)


def position_gains_from_params(store: ParamStore, base: PositionControlGains | None = None) -> PositionControlGains:
    return config_from_params(base or PositionControlGains(), store, POSITION_GAIN_PARAMS)


def commander_config_from_params(store: ParamStore, base: CommanderConfig | None = None) -> CommanderConfig:
    return config_from_params(base or CommanderConfig(), store, COMMANDER_PARAMS)


def stream_rates_from_params(store: ParamStore) -> dict[str, float]:
    """Message name -> default rate in Hz on GCS links (0 = off)."""
    return {msg: float(store.get(p)) for msg, p in STREAM_RATE_PARAMS.items() if p in store}


# which group of controller settings a parameter belongs to, for on_change dispatch
PARAM_GROUP: dict[str, str] = {
    **{p: "attitude" for _, p, _ in ATTITUDE_GAIN_PARAMS},
    **{p: "attitude_estimator" for _, p, _ in ATTITUDE_ESTIMATOR_PARAMS},
    **{p: "position" for _, p, _ in POSITION_GAIN_PARAMS},
    **{p: "commander" for _, p, _ in COMMANDER_PARAMS},
    **{p: "stream_rate" for p in STREAM_RATE_PARAMS.values()},
}
