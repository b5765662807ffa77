"""GPS receiver: geodetic fix with slowly correlated position error and white velocity noise."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from airframes.spec import GpsNoise
from common import geodesy


@dataclass(frozen=True)
class GpsReading:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    v_ned_mps: tuple[float, float, float]
    eph_m: float
    epv_m: float


class Gps:
    CORRELATION_S = 60.0   # position error is a first-order Gauss-Markov process

    def __init__(self, noise: GpsNoise, rng: np.random.Generator, enabled_noise: bool = True):
        self.rate_hz = noise.rate_hz
        self._noise = noise
        self._rng = rng
        self._k = 1.0 if enabled_noise else 0.0
        self._err_ned_m = np.zeros(3)
        dt = 1.0 / noise.rate_hz
        self._phi = math.exp(-dt / self.CORRELATION_S)
        self._drive = math.sqrt(1.0 - self._phi ** 2)

    def sample(self, lat_deg: float, lon_deg: float, alt_amsl_m: float, v_ned_mps) -> GpsReading:
        n = self._rng.standard_normal(6)
        sig = np.array([self._noise.horizontal_m, self._noise.horizontal_m, self._noise.vertical_m]) * self._k
        self._err_ned_m = self._phi * self._err_ned_m + self._drive * sig * n[:3]
        lat, lon, alt = geodesy.offset_geodetic(lat_deg, lon_deg, alt_amsl_m, self._err_ned_m)
        sv = self._k * self._noise.velocity_mps
        v = tuple(float(v_ned_mps[i]) + sv * float(n[3 + i]) for i in range(3))
        return GpsReading(lat, lon, alt, v, self._noise.horizontal_m, self._noise.vertical_m)
