"""IMU: gyro and accelerometer with white noise and bias random walk (Kalibr/EuRoC model)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from airframes.spec import ImuNoise
from bridge.sensors.noise import GaussianBlock


@dataclass(frozen=True)
class ImuReading:
    t_us: int
    gyro_frd_rps: tuple[float, float, float]
    accel_frd_mps2: tuple[float, float, float]      # specific force, z ~ -9.81 at rest


class Imu:
    """Discrete model at `rate_hz`: white noise sigma = density * sqrt(rate), bias walk
    sigma = random_walk * sqrt(dt). `enabled_noise=False` gives the true signal."""

    def __init__(self, noise: ImuNoise, rate_hz: int, rng: np.random.Generator, enabled_noise: bool = True):
        self._n = GaussianBlock(rng, 12)
        k = 1.0 if enabled_noise else 0.0
        dt = 1.0 / rate_hz
        self._sg = k * noise.gyro_noise_density * math.sqrt(rate_hz)
        self._sa = k * noise.accel_noise_density * math.sqrt(rate_hz)
        self._wg = k * noise.gyro_random_walk * math.sqrt(dt)
        self._wa = k * noise.accel_random_walk * math.sqrt(dt)
        init = rng.standard_normal(6)
        self.bias_gyro_rps = [k * noise.gyro_bias_init_rps * float(v) for v in init[:3]]
        self.bias_accel_mps2 = [k * noise.accel_bias_init_mps2 * float(v) for v in init[3:]]

    def sample(self, t_us: int, omega_frd_rps, f_frd_mps2) -> ImuReading:
        n = self._n.next()
        bg, ba = self.bias_gyro_rps, self.bias_accel_mps2
        for i in range(3):
            bg[i] += self._wg * n[6 + i]
            ba[i] += self._wa * n[9 + i]
        gyro = tuple(float(omega_frd_rps[i]) + bg[i] + self._sg * n[i] for i in range(3))
        accel = tuple(float(f_frd_mps2[i]) + ba[i] + self._sa * n[3 + i] for i in range(3))
        return ImuReading(t_us, gyro, accel)
