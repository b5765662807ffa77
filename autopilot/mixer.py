"""Control allocation: rotor effectiveness matrix plus an allocator with desaturation.

As PX4's control_allocator: the effectiveness matrix B maps rotor thrusts f (N,
upwards along body -z) to the wrench [Mx, My, Mz, T] (N m about body FRD axes,
total thrust N). Allocation is the pseudo-inverse with yaw given up first and the
collective shifted next when a rotor saturates. A failed rotor is a changed
matrix (`with_rotor_removed`), not a special case in the controller.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from airframes.spec import Airframe


def effectiveness_matrix(airframe: Airframe) -> np.ndarray:
    """B (4 x n): columns are the wrench of 1 N of thrust on each rotor."""
    cols = []
    for r in airframe.rotors:
        x, y, _ = r.p_in_body_m
        # thrust F = (0, 0, -f) at (x, y, 0): r x F = (-y f, x f, 0); reaction torque spin*kappa*f
        cols.append((-y, x, r.spin * airframe.motor.kappa_m, 1.0))
    return np.array(cols).T


@dataclass
class Allocation:
    thrust_n: np.ndarray           # per rotor, N
    command: np.ndarray            # per rotor, normalised [-1, 1] (sign = direction)
    saturated: bool
    yaw_scale: float               # 1 = full yaw authority kept


class Mixer:
    def __init__(self, airframe: Airframe, idle_fraction: float = 0.03):
        self.f_max_n = airframe.motor.thrust_max_n
        self.f_min_n = idle_fraction * self.f_max_n
        self.n = len(airframe.rotors)
        self.B = effectiveness_matrix(airframe)
        self.set_effectiveness(self.B)

    def set_effectiveness(self, B: np.ndarray) -> None:
        self.B = B
        self.B_pinv = np.linalg.pinv(B)
        self._rp = self.B_pinv[:, 0:2]
        self._yaw = self.B_pinv[:, 2]
        self._thr = self.B_pinv[:, 3]

    def allocate(self, mx_nm: float, my_nm: float, mz_nm: float, thrust_n: float) -> Allocation:
        lo, hi = self.f_min_n, self.f_max_n
        f = self._rp @ np.array([mx_nm, my_nm]) + self._thr * thrust_n
        saturated = False
        # 1. roll/pitch + thrust: shift the collective to fit, then scale roll/pitch if it cannot.
        f = self._shift_into(f, lo, hi)
        if f.min() < lo - 1e-9 or f.max() > hi + 1e-9:
            saturated = True
            base = self._thr * thrust_n
            diff = f - base
            k = 1.0
            for fi, bi in zip(f, base):
                d = fi - bi
                if fi > hi and d > 0:
                    k = min(k, (hi - bi) / d)
                elif fi < lo and d < 0:
                    k = min(k, (lo - bi) / d)
            f = base + max(0.0, k) * diff
            f = np.clip(f, lo, hi)
        # 2. yaw: add as much as fits.
        fy = self._yaw * mz_nm
        k = 1.0
        for fi, di in zip(f, fy):
            if di > 0 and fi + di > hi:
                k = min(k, max(0.0, (hi - fi) / di))
            elif di < 0 and fi + di < lo:
                k = min(k, max(0.0, (lo - fi) / di))
        if k < 1.0:
            saturated = True
        f = np.clip(f + k * fy, lo, hi)
        cmd = np.sign(f) * np.sqrt(np.abs(f) / self.f_max_n)    # thrust ~ speed^2
        return Allocation(f, cmd, saturated, k)

    @staticmethod
    def _shift_into(f: np.ndarray, lo: float, hi: float) -> np.ndarray:
        """Move the collective so that f fits [lo, hi], as far as the other side allows."""
        top, bottom = float(f.max()), float(f.min())
        if top > hi and bottom >= lo:
            return f - min(top - hi, bottom - lo)
        if bottom < lo and top <= hi:
            return f + min(lo - bottom, hi - top)
        return f
