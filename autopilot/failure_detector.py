"""Single-rotor failure detection in the LLP, from signals the vehicle really has.

The FireFly's ESCs report no speed over HIL, so detection uses the IMU against the
commands the LLP itself sent:

- the expected rotor thrusts: the motor commands through the airframe's motor model
  (first-order speed lag, thrust ~ speed^2), the same model the FCU's mixer inverts;
- a generalised-momentum observer (as used for collision detection on manipulators):
  r = K (J w - integral(M_expected - w x J w + r) dt) converges with time constant 1/K
  to the moment the expected thrusts do not explain, without differentiating the gyro;
- the thrust residual: the measured specific force along body z (times the mass)
  against the expected collective, low-pass filtered with the same time constant.

A rotor i that loses thrust d leaves the residual wrench -d * B[:, i]: its roll/pitch
moment points at the rotor's arm and the collective drops by d. Each rotor's column
is fitted to the residual; a rotor is declared failed when the fit explains most of
the residual, the thrust it has lost exceeds a share of what it should give, and
both hold for a trigger time. Wind, drag and payload errors act on the collective
or on every arm alike and so fit no single rotor. Only a loss counts: a residual that fits a
rotor giving more thrust than commanded (the ground pushing one leg up at touchdown) is not a
failure.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from airframes.spec import Airframe
from autopilot.mixer import effectiveness_matrix


@dataclass(frozen=True)
class DetectorConfig:
    observer_gain: float = 60.0          # 1/s: residual time constant ~17 ms
    loss_fraction: float = 0.5           # FD_MOT_THR: share of a rotor's expected thrust lost
    min_loss_n: float = 0.4              # never declare a loss smaller than this
    fit_min: float = 0.85                # cos^2 between the residual and the rotor's column
    trigger_s: float = 0.010             # the condition must hold this long


class RotorFailureDetector:
    def __init__(self, airframe: Airframe, cfg: DetectorConfig = DetectorConfig()):
        self.cfg = cfg
        self.B = effectiveness_matrix(airframe)
        self.n = self.B.shape[1]
        self.J = (airframe.ixx_kgm2, airframe.iyy_kgm2, airframe.izz_kgm2)
        self.mass_kg = airframe.mass_kg
        self.f_max_n = airframe.motor.thrust_max_n
        self.tau_s = airframe.motor.time_constant_s
        self.arm_m = float(np.mean([r.arm_m for r in airframe.rotors]))
        # rotor signatures in [Mx / arm, My / arm, T] (yaw is too weak to identify a rotor)
        sig = np.vstack([self.B[0] / self.arm_m, self.B[1] / self.arm_m, self.B[3]])
        self._sig_cols = [tuple(col) for col in sig.T.tolist()]
        self._sig_norm2_l = np.sum(sig * sig, axis=0).tolist()
        self.reset()

    def reset(self) -> None:
        self.w_exp = [0.0] * self.n              # expected normalised rotor speeds
        self._int = None
        self._p0 = None
        self._rm = [0.0, 0.0, 0.0]               # the moment residual, N m
        self.r_thrust_n = 0.0
        self._held_s = 0.0
        self._candidate = -1
        self.failed: int | None = None
        self.loss_n = [0.0] * self.n
        self.fit = [0.0] * self.n
        self.peak_ratio = 0.0                    # largest (loss / threshold) seen with a good fit

    @property
    def r_moment_nm(self) -> np.ndarray:
        return np.array(self._rm)

    def prime(self, commands) -> None:
        """Set the motor model to steady state at these commands (e.g. when it is switched on in flight)."""
        self.w_exp = [float(u) for u in commands]

    def update(self, omega_frd_rps, accel_frd_mps2, commands, dt_s: float) -> int | None:
        """One LLP tick with the commands that were sent for this tick; returns the 0-based index
        of a rotor newly found failed, else None.

        Plain floats (NumPy's per-call cost on 3- and 6-vectors was most of this tick), with
        NumPy's element-wise operations in the same order, so the same bits; the product with B
        stays NumPy's, whose BLAS kernel rounds with a fused multiply-add."""
        cfg = self.cfg
        c = dt_s / self.tau_s
        self.w_exp = w_exp = [w + (float(u) - w) * c for w, u in zip(self.w_exp, commands)]
        fm = self.f_max_n
        f_exp = [fm * w * abs(w) for w in w_exp]
        wrench = (self.B @ np.array(f_exp)).tolist()
        wx, wy, wz = (float(v) for v in omega_frd_rps)
        jx, jy, jz = self.J
        p = (jx * wx, jy * wy, jz * wz)
        gyro = ((jz - jy) * wy * wz, (jx - jz) * wz * wx, (jy - jx) * wx * wy)   # w x J w
        if self._int is None:
            self._int = [0.0, 0.0, 0.0]
            self._p0 = p
            self.r_thrust_n = 0.0
        rm = self._rm
        self._int = [i + (w - g + r) * dt_s for i, w, g, r in zip(self._int, wrench, gyro, rm)]
        K = cfg.observer_gain
        self._rm = rm = [K * (pi - p0 - i) for pi, p0, i in zip(p, self._p0, self._int)]
        thrust_meas = -self.mass_kg * float(accel_frd_mps2[2])
        a = min(1.0, cfg.observer_gain * dt_s)
        self.r_thrust_n += a * ((thrust_meas - wrench[3]) - self.r_thrust_n)
        if self.failed is not None:
            return None
        r0, r1, r2 = rm[0] / self.arm_m, rm[1] / self.arm_m, self.r_thrust_n
        rr = r0 * r0 + r1 * r1 + r2 * r2
        proj = [s0 * r0 + s1 * r1 + s2 * r2 for s0, s1, s2 in self._sig_cols]     # b_i . r
        n2 = self._sig_norm2_l
        self.loss_n = loss = [-pj / nj for pj, nj in zip(proj, n2)]                # thrust each rotor would have lost
        self.fit = fit = [pj * pj / (nj * rr) for pj, nj in zip(proj, n2)] if rr > 1e-12 else [0.0] * self.n
        fit_min = cfg.fit_min
        # thrust lost only (a positive loss): a push the commands do not explain, such as the
        # ground's on one leg at touchdown, fits a rotor giving more thrust than it should
        score = [max(l, 0.0) * (f >= fit_min) for l, f in zip(loss, fit)]
        i = score.index(max(score))                              # the first largest, as numpy.argmax
        threshold = max(cfg.min_loss_n, cfg.loss_fraction * abs(f_exp[i]))
        ratio = max(loss[i], 0.0) / threshold if fit[i] >= fit_min else 0.0
        self.peak_ratio = max(self.peak_ratio, ratio)
        if ratio >= 1.0:
            self._held_s = self._held_s + dt_s if i == self._candidate else dt_s
            self._candidate = i
            if self._held_s >= cfg.trigger_s - 1e-9:
                self.failed = i
                return i
        else:
            self._held_s = 0.0
            self._candidate = -1
        return None
