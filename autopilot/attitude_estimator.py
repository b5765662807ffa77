"""LLP attitude fusion at 1 kHz: a Mahony complementary filter with gyro-bias estimation.

Roll and pitch are corrected towards the gravity direction seen by the
accelerometer (weighted down when the specific force is far from 1 g), heading
towards the magnetometer's horizontal field; an external attitude (motion
capture, vision) replaces both when it is fresh, and for external_hold_s after it
stops the gyro alone carries the attitude (while the position is dead-reckoned).
The update is compiled (autopilot/llp_kernels.py), operation for operation the
plain-float Python it was.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot import llp_kernels as LK
from common.rotations import euler_to_quat, rotate_f

G = 9.80665


@dataclass(frozen=True)
class AttitudeGains:
    kp_accel: float = 1.0        # rad/s per rad of tilt error
    kp_mag: float = 0.5          # rad/s per rad of heading error
    kp_external: float = 2.0     # rad/s per rad of error to an external attitude
    ki_bias: float = 0.05        # 1/s, gyro-bias integrator
    bias_limit_rps: float = 0.05
    external_hold_s: float = 5.0  # after an external attitude stops: gyro alone this long (dead reckoning)


class AttitudeEstimator:
    """State in one float64 array (autopilot.llp_kernels' AE_* layout) that the compiled update
    works on; the FCU's fused LLP tick passes the same array."""

    def __init__(self, gains: AttitudeGains = AttitudeGains(), mag_ref_ned=(0.216, 0.014, 0.425)):
        self.s = np.zeros(LK.AE_SIZE)
        self.s[LK.AE_Q] = 1.0
        self.s[LK.AE_EXT_AGE] = math.inf
        self.s[LK.AE_MAG_REF] = math.atan2(mag_ref_ned[1], mag_ref_ned[0])
        self.g = gains
        self.initialised = False

    @property
    def g(self) -> AttitudeGains:
        return self._g

    @g.setter
    def g(self, gains: AttitudeGains) -> None:
        self._g = gains
        self.gv = np.array([gains.kp_accel, gains.kp_mag, gains.kp_external, gains.ki_bias, gains.bias_limit_rps,
                            gains.external_hold_s], dtype=float)

    @property
    def q(self) -> tuple[float, float, float, float]:
        return tuple(self.s[LK.AE_Q:LK.AE_Q + 4].tolist())

    @q.setter
    def q(self, q_wxyz) -> None:
        self.s[LK.AE_Q:LK.AE_Q + 4] = q_wxyz

    @property
    def bias_rps(self) -> list[float]:
        return self.s[LK.AE_BIAS:LK.AE_BIAS + 3].tolist()

    @property
    def omega_frd_rps(self) -> tuple[float, float, float]:
        """The bias-corrected rate."""
        return tuple(self.s[LK.AE_OMEGA:LK.AE_OMEGA + 3].tolist())

    def initialise(self, accel_frd, mag_frd) -> None:
        """Gravity-aligned start: roll/pitch from the specific force, yaw from the magnetometer."""
        ax, ay, az = accel_frd
        roll = math.atan2(-ay, -az)
        pitch = math.atan2(ax, math.hypot(ay, az))
        yaw = 0.0
        if mag_frd is not None:
            q_rp = tuple(euler_to_quat(roll, pitch, 0.0))
            m = rotate_f(q_rp, mag_frd)
            yaw = math.atan2(-m[1], m[0]) + float(self.s[LK.AE_MAG_REF])
        self.q = tuple(float(v) for v in euler_to_quat(roll, pitch, yaw))
        self.initialised = True

    def initialise_if_needed(self, accel_frd) -> None:
        """Before the first update: the gravity-aligned start on this specific force and the last
        magnetometer reading (the FCU's fused tick calls it too)."""
        if not self.initialised:
            self.initialise(accel_frd, self._mag_frd)

    def set_magnetometer(self, mag_frd) -> None:
        if mag_frd is None:
            self.s[LK.AE_HAS_MAG] = 0.0
            return
        self.s[LK.AE_MAG:LK.AE_MAG + 3] = mag_frd
        self.s[LK.AE_HAS_MAG] = 1.0

    @property
    def _mag_frd(self):
        return tuple(self.s[LK.AE_MAG:LK.AE_MAG + 3].tolist()) if self.s[LK.AE_HAS_MAG] else None

    def set_external(self, q_wxyz) -> None:
        self.s[LK.AE_EXT_Q:LK.AE_EXT_Q + 4] = q_wxyz
        self.s[LK.AE_HAS_EXT] = 1.0
        self.s[LK.AE_EXT_AGE] = 0.0

    def update(self, gyro_frd, accel_frd, dt_s: float) -> None:
        """Roll and pitch towards gravity (weighted down away from 1 g), heading towards the
        magnetometer, or towards a fresh external attitude; for external_hold_s after that stops,
        the gyro alone (the accelerometer cannot tell tilt from acceleration while the position is
        dead-reckoned on the same attitude). Compiled: autopilot.llp_kernels.att_update."""
        self.initialise_if_needed(accel_frd)
        LK.att_update(self.s, self.gv, float(gyro_frd[0]), float(gyro_frd[1]), float(gyro_frd[2]),
                     float(accel_frd[0]), float(accel_frd[1]), float(accel_frd[2]), float(dt_s))
