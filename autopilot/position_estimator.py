"""Position and velocity in local NED: a Kalman filter per axis on [p, v, accel bias].

Propagated at 1 kHz with the IMU's specific force rotated into NED (mean only,
compiled: autopilot/llp_kernels.py); the covariance is propagated over the elapsed interval and the
state corrected when an absolute position arrives (motion capture, external
vision, GPS) or a velocity (external vision). Three decoupled axes share one
3 x 3 model.

Delayed measurements (external vision: EKF2_EV_DELAY plus the message's age) are
compared with the state of their time, kept for the last HISTORY_TICKS ticks, and the
correction is applied to the current state, as PX4's LPE does (the "innovation from
the past" approximation: exact for the position and velocity offsets, first order for
the gain). A measurement can be gated (innovation above `gate_sd` standard deviations
is refused, per axis, as EKF2's innovation gates) and fused on chosen axes only.
Between measurements the filter dead-reckons on the accelerometer; `age_s` says how
long it has done so.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from autopilot import llp_kernels as LK
from autopilot.llp_kernels import HISTORY_TICKS    # predicted states kept for delayed measurements (0.5 s at 1 kHz)

G = 9.80665


class PositionEstimator:
    """The mean, its clocks and the history of predicted states live in float64 arrays
    (autopilot.llp_kernels' PE_* layout) that the compiled predict works on; `_p`, `_v`, `_b`
    are views of them."""

    def __init__(self, accel_noise_mps2_rthz: float = 0.35, bias_walk_mps3_rthz: float = 0.02):
        self.P = np.tile(np.diag([1e2, 1e2, 0.1]), (3, 1, 1))   # per axis N, E, D over [p, v, b]
        self._q_a = accel_noise_mps2_rthz ** 2
        self._q_b = bias_walk_mps3_rthz ** 2
        self._fq_key = None                # (dt, q_a, q_b) of the cached transition _F and noise _Q
        self.valid = False
        self.rejected = 0                       # measurement axes refused by a gate
        self.resets = 0                         # the estimate jumped (reset or moved to another frame)
        self.s = np.zeros(LK.PE_SIZE)
        self.s[LK.PE_AGE] = math.inf             # time since the last absolute position
        self.s[LK.PE_DT] = 0.001
        self._pv = self.s[LK.PE_P:LK.PE_P + 3]
        self._vv = self.s[LK.PE_V:LK.PE_V + 3]
        self._bv = self.s[LK.PE_B:LK.PE_B + 3]
        self.hist = np.zeros((HISTORY_TICKS, 6))                 # (p, v) after each predict, a ring
        self._corrections: deque = deque(maxlen=256)           # (tick, dp, dv) applied after that predict

    # the mean's parts: views of the state array (assigning one writes into it)
    @property
    def _p(self) -> np.ndarray:
        return self._pv

    @_p.setter
    def _p(self, value) -> None:
        self._pv[:] = value

    @property
    def _v(self) -> np.ndarray:
        return self._vv

    @_v.setter
    def _v(self, value) -> None:
        self._vv[:] = value

    @property
    def _b(self) -> np.ndarray:
        return self._bv

    @_b.setter
    def _b(self, value) -> None:
        self._bv[:] = value

    @property
    def p_ned_m(self) -> tuple[float, float, float]:
        return tuple(self._p.tolist())

    @property
    def v_ned_mps(self) -> tuple[float, float, float]:
        return tuple(self._v.tolist())

    @property
    def a_ned_mps2(self) -> tuple[float, float, float]:
        return tuple(self.s[LK.PE_A:LK.PE_A + 3].tolist())

    @property
    def age_s(self) -> float:
        return float(self.s[LK.PE_AGE])

    @age_s.setter
    def age_s(self, value: float) -> None:
        self.s[LK.PE_AGE] = value

    @property
    def _since_update_s(self) -> float:
        return float(self.s[LK.PE_SINCE])

    @_since_update_s.setter
    def _since_update_s(self, value: float) -> None:
        self.s[LK.PE_SINCE] = value

    @property
    def _dt_s(self) -> float:
        return float(self.s[LK.PE_DT])

    @property
    def _tick(self) -> int:
        return int(self.s[LK.PE_TICK])

    def _history_len(self) -> int:
        return int(self.s[LK.PE_COUNT])

    def _history_at(self, k: int) -> tuple[list, list]:
        """The k-th newest kept (p, v) (0 = the last predict's)."""
        row = self.hist[(int(self.s[LK.PE_HEAD]) - 1 - k) % HISTORY_TICKS].tolist()
        return row[:3], row[3:]

    def _clear_history(self) -> None:
        self.s[LK.PE_HEAD] = self.s[LK.PE_COUNT] = 0.0

    def predict(self, q_wxyz, accel_frd, dt_s: float) -> None:
        """The mean on the specific force rotated into NED (autopilot.llp_kernels.pos_predict)."""
        LK.pos_predict(self.s, self.hist, float(q_wxyz[0]), float(q_wxyz[1]), float(q_wxyz[2]), float(q_wxyz[3]),
                      float(accel_frd[0]), float(accel_frd[1]), float(accel_frd[2]), float(dt_s))

    def past(self, delay_s: float) -> tuple[list, list]:
        """The estimate of (p, v) delay_s ago (the oldest kept if further back): the state predicted
        then, moved by the corrections made since (carried back over the interval)."""
        n = self._history_len()
        if n == 0 or delay_s <= 0.0:
            return self._p.tolist(), self._v.tolist()
        dt = self._dt_s
        k = min(n - 1, int(round(delay_s / dt)))
        j = self._tick - k
        p, v = self._history_at(k)
        for c, dp, dv in self._corrections:
            if c >= j:
                back = (c - j) * dt
                for i in range(3):
                    p[i] += dp[i] - dv[i] * back
                    v[i] += dv[i]
        return p, v

    def _propagate_cov(self) -> None:
        dt = self._since_update_s
        self._since_update_s = 0.0
        if dt <= 0.0:
            return
        key = (dt, self._q_a, self._q_b)
        if key != self._fq_key:            # (the same dt at every fusion of a source: made once)
            self._fq_key = key
            self._F = np.array([[1.0, dt, -0.5 * dt * dt], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
            self._Q = np.diag([0.25 * self._q_a * dt ** 3, self._q_a * dt, self._q_b * dt])
        # the three axes' F P F^T + Q compiled, in the order and with the fused multiply-adds of
        # the BLAS gemm NumPy used (autopilot.llp_kernels.pos_propagate_cov): the same values to the bit
        LK.pos_propagate_cov(self.P, self._F, self._Q)

    def reset_position(self, p_meas_ned_m, sigma_m) -> None:
        """Start at a position, at rest (a first fix, or a source whose frame has jumped)."""
        s = _per_axis(sigma_m)
        self._p[:] = [float(v) for v in p_meas_ned_m]
        if not self.valid:
            self._v[:] = 0.0
        for i in range(3):
            self.P[i] = np.diag([s[i] ** 2, self.P[i][1, 1] if self.valid else 0.25, self.P[i][2, 2] if self.valid
                                 else 0.05])
        self._clear_history()
        self._corrections.clear()
        self._since_update_s = 0.0
        self.valid = True
        self.age_s = 0.0
        self.resets += 1

    def transform(self, change) -> None:
        """Re-express the estimate in another frame (common.frames.FrameChange: a source's frame
        moved, e.g. the companion's estimate re-based into a map): the position, velocity,
        accelerometer bias and the kept history, so that delayed measurements in the new frame
        compare with the state of their time. The covariance stays (axes decoupled: the horizontal
        ones are alike)."""
        self._p[:] = change.point(self._p.tolist())
        self._v[:] = change.vector(self._v.tolist())
        self._b[:] = change.vector(self._b.tolist())
        for k in range(self._history_len()):
            row = (int(self.s[LK.PE_HEAD]) - 1 - k) % HISTORY_TICKS
            h = self.hist[row].tolist()
            self.hist[row, :3] = change.point(h[:3])
            self.hist[row, 3:] = change.vector(h[3:])
        self._corrections = deque(((c, list(change.vector(dp)), list(change.vector(dv)))
                                   for c, dp, dv in self._corrections), maxlen=256)
        self.resets += 1

    def update_position(self, p_meas_ned_m, sigma_m, delay_s: float = 0.0, gate_sd: float = math.inf,
                        axes=(0, 1, 2)) -> int:
        """Fuse a position (sigma per axis or one for all); returns the number of axes fused."""
        if not self.valid:
            self.reset_position(p_meas_ned_m, sigma_m)   # first fix: start at the measurement, at rest
            return len(axes)
        p_then, _ = self.past(delay_s)
        return self._fuse(0, p_meas_ned_m, p_then, _per_axis(sigma_m), gate_sd, axes, position=True)

    def update_height(self, z_meas_ned_m: float, sigma_m: float, gate_sd: float = math.inf) -> int:
        """A height (NED down, m) from a source that is not a position fix (the barometer): fused on
        the vertical axis without counting as aiding (`age_s` is left as it is). Needs a fix first."""
        if not self.valid:
            return 0
        p_then, _ = self.past(0.0)
        return self._fuse(0, (math.nan, math.nan, z_meas_ned_m), p_then, _per_axis(sigma_m), gate_sd, (2,),
                          position=False)

    def update_velocity(self, v_meas_ned_mps, sigma_mps, delay_s: float = 0.0, gate_sd: float = math.inf,
                        axes=(0, 1, 2)) -> int:
        """Fuse a velocity; returns the number of axes fused. Needs a position fix first."""
        if not self.valid:
            return 0
        _, v_then = self.past(delay_s)
        return self._fuse(1, v_meas_ned_mps, v_then, _per_axis(sigma_mps), gate_sd, axes, position=False)

    def _fuse(self, h: int, z, x_then, sigma, gate_sd: float, axes, position: bool) -> int:
        self._propagate_cov()
        fused = 0
        dp, dv = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        # (on Python floats: the same elementwise operations NumPy's division, outer product and
        # subtraction did on 3-vectors, each rounded once, at a third of the cost)
        for i in axes:
            P = self.P[i].tolist()
            R = sigma[i] ** 2
            S = P[h][h] + R
            y = float(z[i]) - x_then[i]
            if not math.isfinite(y) or y * y > gate_sd * gate_sd * S:
                self.rejected += 1
                continue
            k0, k1, k2 = P[0][h] / S, P[1][h] / S, P[2][h] / S
            dp[i], dv[i] = k0 * y, k1 * y
            self._p[i] += dp[i]
            self._v[i] += dv[i]
            self._b[i] += k2 * y
            a, b, c = P[h]
            P0, P1, P2 = P
            self.P[i] = ((P0[0] - k0 * a, P0[1] - k0 * b, P0[2] - k0 * c),
                         (P1[0] - k1 * a, P1[1] - k1 * b, P1[2] - k1 * c),
                         (P2[0] - k2 * a, P2[1] - k2 * b, P2[2] - k2 * c))
            fused += 1
        if fused:
            self._corrections.append((self._tick, dp, dv))
        if position and fused:
            self.age_s = 0.0
        return fused


def _per_axis(sigma) -> tuple[float, float, float]:
    if isinstance(sigma, (int, float)):
        return (float(sigma),) * 3
    return tuple(float(s) for s in sigma)
