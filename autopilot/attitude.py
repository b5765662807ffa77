"""LLP attitude and rate control at 1 kHz (PX4's mc_att_control / mc_rate_control shape).

Attitude: quaternion error to a body-rate setpoint with a reduced yaw weight.
Rate: PID on body rates giving an angular acceleration, times the inertia to a
torque in N m, which the mixer allocates. Gains are in physical units, so they
carry over between airframes through the inertia.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot import llp_kernels as LK


@dataclass(frozen=True)
class AttitudeControlGains:
    kp_roll_pitch: float = 7.0       # rad/s per rad
    kp_yaw: float = 3.0
    rate_max_rp_rps: float = math.radians(220.0)
    rate_max_yaw_rps: float = math.radians(120.0)
    # rate loop: angular acceleration per rad/s of error
    kp_rate_rp: float = 28.0
    ki_rate_rp: float = 15.0
    kd_rate_rp: float = 0.4
    kp_rate_yaw: float = 12.0
    ki_rate_yaw: float = 4.0
    i_limit_rad_s2: float = 8.0


class AttitudeController:
    """State (integrator, last rate, rate setpoint) in one float64 array for the compiled loops
    (autopilot/llp_kernels.py), which the FCU's fused LLP tick passes too."""

    def __init__(self, inertia_kgm2: tuple[float, float, float], gains: AttitudeControlGains = AttitudeControlGains()):
        self.J = tuple(float(j) for j in inertia_kgm2)
        self.s = np.zeros(LK.AC_SIZE)
        self.g = gains

    @property
    def g(self) -> AttitudeControlGains:
        return self._g

    @g.setter
    def g(self, g: AttitudeControlGains) -> None:
        self._g = g
        self.gv = np.array([g.kp_roll_pitch, g.kp_yaw, g.rate_max_rp_rps, g.rate_max_yaw_rps, g.kp_rate_rp,
                            g.ki_rate_rp, g.kd_rate_rp, g.kp_rate_yaw, g.ki_rate_yaw, g.i_limit_rad_s2, *self.J],
                           dtype=float)

    @property
    def rate_sp_rps(self) -> tuple[float, float, float]:
        return tuple(self.s[LK.AC_RATE_SP:LK.AC_RATE_SP + 3].tolist())

    def reset(self) -> None:
        self.s[LK.AC_I:LK.AC_I + 3] = 0.0

    def attitude_to_rate(self, q, q_sp) -> tuple[float, float, float]:
        """Body-rate setpoint from the error rotation q^-1 * q_sp (shortest way round, limited)."""
        return LK.attitude_to_rate(self.gv, *(float(v) for v in q), *(float(v) for v in q_sp))

    def rate_to_torque(self, rate_sp, omega, dt_s: float, integrate: bool = True) -> tuple[float, float, float]:
        """PID on the body rates (angular acceleration), times the inertia: N m."""
        return LK.rate_to_torque(self.s, self.gv, *(float(v) for v in rate_sp), *(float(v) for v in omega),
                                 float(dt_s), bool(integrate))
