"""Motion capture (Vicon class): pose at 100 Hz with millimetre noise, no velocity."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from airframes.spec import MocapNoise
from common.rotations import norm_f, quat_multiply


@dataclass(frozen=True)
class MocapReading:
    p_ned_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]


class MotionCapture:
    def __init__(self, noise: MocapNoise, rng: np.random.Generator, enabled_noise: bool = True):
        self.rate_hz = noise.rate_hz
        self._rng = rng
        k = 1.0 if enabled_noise else 0.0
        self._sp = k * noise.position_m
        self._sa = k * noise.attitude_rad

    def sample(self, p_ned_m, q_wxyz) -> MocapReading:
        n = self._rng.standard_normal(6)
        p = tuple(float(p_ned_m[i]) + self._sp * float(n[i]) for i in range(3))
        d = [1.0, 0.5 * self._sa * float(n[3]), 0.5 * self._sa * float(n[4]), 0.5 * self._sa * float(n[5])]
        m = norm_f(d)                      # (np.linalg.norm's value on floats)
        q = quat_multiply(np.asarray(q_wxyz, dtype=float), np.array([d[0] / m, d[1] / m, d[2] / m, d[3] / m]))
        return MocapReading(p, tuple(float(v) for v in q))
