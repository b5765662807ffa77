"""PID position control on the companion: the NMPC's fallback and the baseline it is compared with.

PX4's cascade shape (mc_pos_control): P on position plus the reference velocity, PID on
velocity plus the reference acceleration, the rotors' force m (a - g) + D v as a thrust vector
within the tilt and thrust limits, and the heading from the reference. Same output as the NMPC
(`companion.control.AttitudeCommand`), same SET_ATTITUDE_TARGET path to the FCU.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.control import G, AttitudeCommand, ControlLimits, ControlStep, VehicleState, thrust_vector_command


@dataclass(frozen=True)
class PidGains:
    kp_xy: float = 1.8           # 1/s, position -> velocity
    kp_z: float = 2.0
    kp_vel_xy: float = 4.0       # 1/s, velocity -> acceleration
    kp_vel_z: float = 5.0
    ki_vel_xy: float = 1.0       # 1/s^2
    ki_vel_z: float = 2.0
    kd_vel_xy: float = 0.1       # s
    i_max_mps2: float = 3.0
    yaw_time_constant_s: float = 1.0 / 3.0   # lead of the heading over the FCU's yaw loop (MC_YAW_P 3)


class PositionPid:
    def __init__(self, mass_kg: float, drag_nspm: tuple[float, float, float], limits: ControlLimits,
                 gains: PidGains = PidGains(), rate_hz: int = 50):
        self.m = mass_kg
        self.drag = np.asarray(drag_nspm, dtype=float)
        self.limits = limits
        self.g = gains
        self.dt = 1.0 / rate_hz
        self.reset()

    def reset(self) -> None:
        self._i = np.zeros(3)
        self._prev_v: np.ndarray | None = None

    def set_limits(self, limits: ControlLimits) -> None:
        self.limits = limits

    def applied(self, state: VehicleState, command: AttitudeCommand) -> None:
        pass

    def update(self, state: VehicleState, reference) -> ControlStep:
        if not state.finite():
            return ControlStep(None, False, "state is not finite")
        ref = reference.sample(np.array([state.t_s]))
        p_r, v_r, a_r = ref.p_ned_m[0], ref.v_ned_mps[0], ref.a_ned_mps2[0]
        if not (np.all(np.isfinite(p_r)) and np.all(np.isfinite(v_r)) and np.all(np.isfinite(a_r))):
            return ControlStep(None, False, "reference is not finite")
        g, lim = self.g, self.limits
        kp = np.array([g.kp_xy, g.kp_xy, g.kp_z])
        v_sp = v_r + kp * (p_r - state.p_ned_m)
        h = math.hypot(v_sp[0], v_sp[1])
        if h > lim.v_max_xy_mps:
            v_sp[:2] *= lim.v_max_xy_mps / h
        v_sp[2] = min(max(v_sp[2], -lim.v_max_up_mps), lim.v_max_down_mps)
        e = v_sp - state.v_ned_mps
        dv = np.zeros(3) if self._prev_v is None else (state.v_ned_mps - self._prev_v) / self.dt
        self._prev_v = state.v_ned_mps.copy()
        kv = np.array([g.kp_vel_xy, g.kp_vel_xy, g.kp_vel_z])
        kd = np.array([g.kd_vel_xy, g.kd_vel_xy, 0.0])
        a_sp = a_r + kv * e + self._i - kd * dv
        f = self.m * (a_sp - np.array([0.0, 0.0, G])) + self.drag * state.v_ned_mps
        cmd = thrust_vector_command(f, float(ref.yaw_rad[0] + ref.yaw_rate_rps[0] * g.yaw_time_constant_s), lim)
        # integrate unless the command saturated (tilt or thrust): anti-windup
        f_cmd = cmd.thrust_dir_ned * cmd.thrust_n
        if np.allclose(f_cmd, f, atol=1e-6 * max(1.0, float(np.linalg.norm(f)))):
            ki = np.array([g.ki_vel_xy, g.ki_vel_xy, g.ki_vel_z])
            self._i = np.clip(self._i + ki * e * self.dt, -g.i_max_mps2, g.i_max_mps2)
        return ControlStep(cmd, True)
