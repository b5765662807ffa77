"""LLP attitude and rate control at 1 kHz (PX4's mc_att_control / mc_rate_control shape).

Attitude: quaternion error to a body-rate setpoint with a reduced yaw weight.
Rate: PID on body rates giving an angular acceleration, times the inertia to a
torque in N m, which the mixer allocates. Gains are in physical units, so they
carry over between airframes through the inertia.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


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
    def __init__(self, inertia_kgm2: tuple[float, float, float], gains: AttitudeControlGains = AttitudeControlGains()):
        self.J = inertia_kgm2
        self.g = gains
        self._i = [0.0, 0.0, 0.0]
        self._prev_rate = (0.0, 0.0, 0.0)
        self.rate_sp_rps = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        self._i = [0.0, 0.0, 0.0]

    def attitude_to_rate(self, q, q_sp) -> tuple[float, float, float]:
        """Body-rate setpoint from the error rotation q^-1 * q_sp."""
        w, x, y, z = q
        sw, sx, sy, sz = q_sp
        ew = w * sw + x * sx + y * sy + z * sz
        ex = w * sx - x * sw - y * sz + z * sy
        ey = w * sy + x * sz - y * sw - z * sx
        ez = w * sz - x * sy + y * sx - z * sw
        s = 2.0 if ew >= 0 else -2.0       # shortest way round
        g = self.g
        rp = g.rate_max_rp_rps
        return (max(-rp, min(rp, s * ex * g.kp_roll_pitch)),
                max(-rp, min(rp, s * ey * g.kp_roll_pitch)),
                max(-g.rate_max_yaw_rps, min(g.rate_max_yaw_rps, s * ez * g.kp_yaw)))

    def rate_to_torque(self, rate_sp, omega, dt_s: float, integrate: bool = True) -> tuple[float, float, float]:
        g = self.g
        self.rate_sp_rps = rate_sp
        out = []
        for i in range(3):
            kp, ki, kd = (g.kp_rate_rp, g.ki_rate_rp, g.kd_rate_rp) if i < 2 else (g.kp_rate_yaw, g.ki_rate_yaw, 0.0)
            err = rate_sp[i] - omega[i]
            if integrate:
                self._i[i] = max(-g.i_limit_rad_s2, min(g.i_limit_rad_s2, self._i[i] + ki * err * dt_s))
            d = -(omega[i] - self._prev_rate[i]) / dt_s if dt_s > 0 else 0.0
            alpha = kp * err + self._i[i] + kd * d
            out.append(alpha * self.J[i])
        self._prev_rate = tuple(omega)
        return out[0], out[1], out[2]
