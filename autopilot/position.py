"""Position hold: PX4's mc_pos_control cascade (position P -> velocity PID -> thrust vector).

Output is an attitude setpoint and a collective thrust in newtons for the LLP.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from common.rotations import dcm_to_quat

G = 9.80665


@dataclass(frozen=True)
class PositionControlGains:
    kp_xy: float = 1.2               # 1/s
    kp_z: float = 1.5
    kp_vel_xy: float = 3.0           # 1/s
    ki_vel_xy: float = 0.6
    kd_vel_xy: float = 0.1
    kp_vel_z: float = 5.0
    ki_vel_z: float = 2.0
    v_max_xy_mps: float = 5.0
    v_max_up_mps: float = 2.0
    v_max_down_mps: float = 1.0
    tilt_max_rad: float = math.radians(35.0)
    thrust_min_fraction: float = 0.12   # of the maximum, keeps attitude authority
    thrust_max_fraction: float = 0.95


@dataclass
class PositionSetpoint:
    """A NaN component means "not controlled": a NaN position axis is flown on its
    velocity, a NaN velocity on its acceleration (PX4's trajectory_setpoint rules)."""
    p_ned_m: tuple[float, float, float]
    v_ff_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    a_ff_ned_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rate_rps: float = math.nan


class PositionController:
    def __init__(self, mass_kg: float, thrust_max_n: float, gains: PositionControlGains = PositionControlGains()):
        self.m = mass_kg
        self.t_max = thrust_max_n
        self.g = gains
        self._i = [0.0, 0.0, 0.0]
        self._prev_v = (0.0, 0.0, 0.0)
        self.v_sp_ned_mps = (0.0, 0.0, 0.0)
        self.thrust_limit_fraction = gains.thrust_max_fraction   # lowered when the envelope shrinks

    def reset(self) -> None:
        self._i = [0.0, 0.0, 0.0]

    def reframe(self, change) -> None:
        """The local frame turned (common.frames.FrameChange): NED vectors the controller keeps turn with it."""
        self._i = list(change.vector(self._i))
        self._prev_v = change.vector(self._prev_v)
        self.v_sp_ned_mps = change.vector(self.v_sp_ned_mps)

    def update(self, sp: PositionSetpoint, p, v, dt_s: float, yaw_now_rad: float = 0.0):
        """Returns (q_sp, thrust_n)."""
        g = self.g
        kp = (g.kp_xy, g.kp_xy, g.kp_z)
        vel = [0.0, 0.0, 0.0]
        vel_ctl = [True, True, True]
        for i in range(3):
            pi, vi = sp.p_ned_m[i], sp.v_ff_ned_mps[i]
            vi = 0.0 if math.isnan(vi) and not math.isnan(pi) else vi
            if not math.isnan(pi):
                vel[i] = kp[i] * (pi - p[i]) + vi
            elif not math.isnan(vi):
                vel[i] = vi
            else:
                vel_ctl[i] = False        # acceleration only on this axis
        vx, vy, vz = vel
        h = math.hypot(vx, vy)
        if h > g.v_max_xy_mps:
            vx, vy = vx * g.v_max_xy_mps / h, vy * g.v_max_xy_mps / h
        vz = max(-g.v_max_up_mps, min(g.v_max_down_mps, vz))
        self.v_sp_ned_mps = (vx, vy, vz)
        ex, ey, ez = vx - v[0], vy - v[1], vz - v[2]
        dvx = (v[0] - self._prev_v[0]) / dt_s
        dvy = (v[1] - self._prev_v[1]) / dt_s
        self._prev_v = tuple(v)
        aff = [0.0 if math.isnan(a) else a for a in sp.a_ff_ned_mps2]
        ax = (g.kp_vel_xy * ex + self._i[0] - g.kd_vel_xy * dvx if vel_ctl[0] else 0.0) + aff[0]
        ay = (g.kp_vel_xy * ey + self._i[1] - g.kd_vel_xy * dvy if vel_ctl[1] else 0.0) + aff[1]
        az = (g.kp_vel_z * ez + self._i[2] if vel_ctl[2] else 0.0) + aff[2]
        # desired specific force f = a - g (NED, g = +G down); thrust acts along -z_body
        fx, fy, fz = ax, ay, az - G
        fz = min(fz, -G * 0.1)     # never ask to push down
        # tilt limit
        horiz = math.hypot(fx, fy)
        max_h = -fz * math.tan(g.tilt_max_rad)
        saturated_xy = horiz > max_h
        if saturated_xy:
            fx, fy = fx * max_h / horiz, fy * max_h / horiz
        thrust = self.m * math.sqrt(fx * fx + fy * fy + fz * fz)
        t_lo, t_hi = g.thrust_min_fraction * self.t_max, self.thrust_limit_fraction * self.t_max
        saturated_z = thrust > t_hi or thrust < t_lo
        thrust = max(t_lo, min(t_hi, thrust))
        # anti-windup: integrate only while not saturated in that direction
        if not saturated_xy:
            self._i[0] += g.ki_vel_xy * ex * dt_s if vel_ctl[0] else 0.0
            self._i[1] += g.ki_vel_xy * ey * dt_s if vel_ctl[1] else 0.0
        if not saturated_z and vel_ctl[2]:
            self._i[2] += g.ki_vel_z * ez * dt_s
        self._i[2] = max(-0.5 * G, min(0.5 * G, self._i[2]))
        yaw = sp.yaw_rad if not math.isnan(sp.yaw_rad) else yaw_now_rad
        return self._attitude_from_thrust(fx, fy, fz, yaw), thrust

    @staticmethod
    def _attitude_from_thrust(fx: float, fy: float, fz: float, yaw: float):
        """Body z along -f, body x as close to the yaw heading as the tilt allows."""
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        zb = (-fx / n, -fy / n, -fz / n)
        # heading vector in the horizontal plane
        yc = (-math.sin(yaw), math.cos(yaw), 0.0)
        xb = (yc[1] * zb[2] - yc[2] * zb[1], yc[2] * zb[0] - yc[0] * zb[2], yc[0] * zb[1] - yc[1] * zb[0])
        nx = math.sqrt(xb[0] ** 2 + xb[1] ** 2 + xb[2] ** 2)
        xb = (xb[0] / nx, xb[1] / nx, xb[2] / nx)
        yb = (zb[1] * xb[2] - zb[2] * xb[1], zb[2] * xb[0] - zb[0] * xb[2], zb[0] * xb[1] - zb[1] * xb[0])
        # columns xb, yb, zb form R_world_body (rows of floats: dcm_to_quat's arithmetic is the same on them)
        R = ((xb[0], yb[0], zb[0]), (xb[1], yb[1], zb[1]), (xb[2], yb[2], zb[2]))
        return tuple(dcm_to_quat(R).tolist())
