"""Magnetometer: the Earth's field rotated into the body frame, plus white noise."""
from __future__ import annotations

import numpy as np

from airframes.spec import MagNoise
from common.rotations import rotate_inv_f

# World Magnetic Model 2025 near Zurich (47.4 N, 8.5 E): 0.216 G north, 0.014 G east,
# 0.425 G down (declination ~3.5 deg, inclination ~63 deg).
EARTH_FIELD_NED_GAUSS = (0.216, 0.014, 0.425)


class Magnetometer:
    def __init__(self, noise: MagNoise, rng: np.random.Generator, enabled_noise: bool = True,
                 field_ned_gauss=EARTH_FIELD_NED_GAUSS):
        self.rate_hz = noise.rate_hz
        self._rng = rng
        self._sigma = noise.noise_gauss if enabled_noise else 0.0
        self.field_ned_gauss = field_ned_gauss

    def sample(self, q_wxyz) -> tuple[float, float, float]:
        b = rotate_inv_f(q_wxyz, self.field_ned_gauss)
        n = self._rng.standard_normal(3)
        return (b[0] + self._sigma * float(n[0]), b[1] + self._sigma * float(n[1]), b[2] + self._sigma * float(n[2]))
