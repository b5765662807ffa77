"""Barometer: ISA pressure at the true altitude, white noise and a slow random-walk drift."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from airframes.spec import BaroNoise

P0_PA = 101325.0      # ISA sea-level pressure
T0_K = 288.15         # ISA sea-level temperature
LAPSE_KPM = 0.0065    # ISA troposphere lapse rate


def isa_pressure_pa(alt_amsl_m: float) -> float:
    return P0_PA * (1.0 - LAPSE_KPM * alt_amsl_m / T0_K) ** 5.25588


def isa_altitude_m(pressure_pa: float) -> float:
    return T0_K / LAPSE_KPM * (1.0 - (pressure_pa / P0_PA) ** (1.0 / 5.25588))


@dataclass(frozen=True)
class BaroReading:
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_degc: float


class Barometer:
    def __init__(self, noise: BaroNoise, rng: np.random.Generator, enabled_noise: bool = True):
        self.rate_hz = noise.rate_hz
        k = 1.0 if enabled_noise else 0.0
        self._rng = rng
        self._sigma_pa = k * noise.noise_pa
        self._walk_pa = k * noise.drift_pa_per_sqrt_s * math.sqrt(1.0 / noise.rate_hz)
        self._drift_pa = 0.0

    def sample(self, alt_amsl_m: float) -> BaroReading:
        n1, n2 = self._rng.standard_normal(2)
        self._drift_pa += self._walk_pa * float(n2)
        p_pa = isa_pressure_pa(alt_amsl_m) + self._drift_pa + self._sigma_pa * float(n1)
        temp_c = T0_K - LAPSE_KPM * alt_amsl_m - 273.15
        return BaroReading(p_pa / 100.0, isa_altitude_m(p_pa), temp_c)   # Pa -> hPa
