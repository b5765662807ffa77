"""Position and velocity in local NED: a Kalman filter per axis on [p, v, accel bias].

Propagated at 1 kHz with the IMU's specific force rotated into NED (mean only,
plain floats); the covariance is propagated over the elapsed interval and the
state corrected when an absolute position arrives (motion capture now, vision
or GPS later). Three decoupled axes share one 3 x 3 model.
"""
from __future__ import annotations

import math

import numpy as np

from common.rotations import rotate_f

G = 9.80665


class PositionEstimator:
    def __init__(self, accel_noise_mps2_rthz: float = 0.35, bias_walk_mps3_rthz: float = 0.02):
        self.P = np.tile(np.diag([1e2, 1e2, 0.1]), (3, 1, 1))   # per axis N, E, D over [p, v, b]
        self._q_a = accel_noise_mps2_rthz ** 2
        self._q_b = bias_walk_mps3_rthz ** 2
        self._since_update_s = 0.0
        self.valid = False
        self.age_s = math.inf                   # time since the last absolute position
        self.a_ned_mps2 = (0.0, 0.0, 0.0)
        # mean state as floats for the 1 kHz path
        self._p = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._b = [0.0, 0.0, 0.0]

    @property
    def p_ned_m(self) -> tuple[float, float, float]:
        return tuple(self._p)

    @property
    def v_ned_mps(self) -> tuple[float, float, float]:
        return tuple(self._v)

    def predict(self, q_wxyz, accel_frd, dt_s: float) -> None:
        f = rotate_f(q_wxyz, accel_frd)
        p, v, b = self._p, self._v, self._b
        a = (f[0] - b[0], f[1] - b[1], f[2] + G - b[2])
        self.a_ned_mps2 = a
        for i in range(3):
            p[i] += v[i] * dt_s + 0.5 * a[i] * dt_s * dt_s
            v[i] += a[i] * dt_s
        self._since_update_s += dt_s
        self.age_s += dt_s

    def update_position(self, p_meas_ned_m, sigma_m: float) -> None:
        dt = self._since_update_s
        self._since_update_s = 0.0
        F = np.array([[1.0, dt, -0.5 * dt * dt], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
        Q = np.diag([0.25 * self._q_a * dt ** 3, self._q_a * dt, self._q_b * dt])
        if not self.valid:
            # first fix: start at the measurement, at rest
            self._p = [float(v) for v in p_meas_ned_m]
            self._v = [0.0, 0.0, 0.0]
            self.P = np.tile(np.diag([sigma_m ** 2, 0.25, 0.05]), (3, 1, 1))
            self.valid = True
            self.age_s = 0.0
            return
        R = sigma_m ** 2
        for i in range(3):
            P = F @ self.P[i] @ F.T + Q
            S = P[0, 0] + R
            K = P[:, 0] / S
            y = float(p_meas_ned_m[i]) - self._p[i]
            self._p[i] += K[0] * y
            self._v[i] += K[1] * y
            self._b[i] += K[2] * y
            self.P[i] = P - np.outer(K, P[0, :])
        self.age_s = 0.0
