"""Motion capture (Vicon class): pose at 100 Hz with millimetre noise, no velocity."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from airframes.spec import MocapNoise
from common.rotations import quat_multiply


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
        dq = np.array([1.0, 0.5 * self._sa * n[3], 0.5 * self._sa * n[4], 0.5 * self._sa * n[5]])
        q = quat_multiply(np.asarray(q_wxyz, dtype=float), dq / np.linalg.norm(dq))
        return MocapReading(p, tuple(float(v) for v in q))
