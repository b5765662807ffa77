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
from autopilot import llp_kernels as LK
from autopilot.mixer import effectiveness_matrix


@dataclass(frozen=True)
class DetectorConfig:
    observer_gain: float = 60.0          # 1/s: residual time constant ~17 ms
    loss_fraction: float = 0.5           # FD_MOT_THR: share of a rotor's expected thrust lost
    min_loss_n: float = 0.4              # never declare a loss smaller than this
    fit_min: float = 0.85                # cos^2 between the residual and the rotor's column
    trigger_s: float = 0.010             # the condition must hold this long


class RotorFailureDetector:
    """State in one float64 array (autopilot.llp_kernels' FD_* layout) for the compiled update,
    which the FCU's fused LLP tick passes too."""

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
        self.sig = np.ascontiguousarray(sig.T)                 # one row a rotor
        self.sig_n2 = np.ascontiguousarray(np.sum(sig * sig, axis=0), dtype=float)
        self.c = np.array([cfg.observer_gain, cfg.loss_fraction, cfg.min_loss_n, cfg.fit_min, cfg.trigger_s,
                           *self.J, self.mass_kg, self.f_max_n, self.tau_s, self.arm_m], dtype=float)
        self.s = np.zeros(LK.FD_W + 3 * self.n)
        self.reset()

    def reset(self) -> None:
        s = self.s
        s[:] = 0.0
        s[LK.FD_CAND] = -1.0
        s[LK.FD_FAILED] = -1.0                 # none

    @property
    def failed(self) -> int | None:
        f = int(self.s[LK.FD_FAILED])
        return None if f < 0 else f

    @property
    def w_exp(self) -> list[float]:
        """The expected normalised rotor speeds (the motor model on the commands)."""
        return self.s[LK.FD_W:LK.FD_W + self.n].tolist()

    @property
    def loss_n(self) -> list[float]:
        """The thrust each rotor would have lost, N."""
        return self.s[LK.FD_W + self.n:LK.FD_W + 2 * self.n].tolist()

    @property
    def fit(self) -> list[float]:
        """cos^2 between the residual and each rotor's signature."""
        return self.s[LK.FD_W + 2 * self.n:LK.FD_W + 3 * self.n].tolist()

    @property
    def r_thrust_n(self) -> float:
        return float(self.s[LK.FD_RT])

    @property
    def peak_ratio(self) -> float:
        """The largest (loss / threshold) seen with a good fit."""
        return float(self.s[LK.FD_PEAK])

    @property
    def r_moment_nm(self) -> np.ndarray:
        """The moment residual, N m."""
        return self.s[LK.FD_RM:LK.FD_RM + 3].copy()

    def prime(self, commands) -> None:
        """Set the motor model to steady state at these commands (e.g. when it is switched on in flight)."""
        self.s[LK.FD_W:LK.FD_W + self.n] = [float(u) for u in commands]

    def update(self, omega_frd_rps, accel_frd_mps2, commands, dt_s: float) -> int | None:
        """One LLP tick with the commands that were sent for this tick; returns the 0-based index
        of a rotor newly found failed, else None (autopilot.llp_kernels.detect)."""
        wx, wy, wz = (float(v) for v in omega_frd_rps)
        i = LK.detect(self.s, self.c, self.B, self.sig, self.sig_n2, wx, wy, wz, float(accel_frd_mps2[2]),
                      np.asarray(commands, dtype=float), float(dt_s))
        return None if i < 0 else int(i)
