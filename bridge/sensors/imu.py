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
        # (at every exchange: written out per axis, the same operations in the same order as a loop)
        n = self._n.next()
        bg, ba = self.bias_gyro_rps, self.bias_accel_mps2
        wg, wa, sg, sa = self._wg, self._wa, self._sg, self._sa
        bg[0] += wg * n[6]
        bg[1] += wg * n[7]
        bg[2] += wg * n[8]
        ba[0] += wa * n[9]
        ba[1] += wa * n[10]
        ba[2] += wa * n[11]
        w0, w1, w2 = omega_frd_rps.tolist() if isinstance(omega_frd_rps, np.ndarray) else map(float, omega_frd_rps)
        f0, f1, f2 = f_frd_mps2.tolist() if isinstance(f_frd_mps2, np.ndarray) else map(float, f_frd_mps2)
        r = _new(ImuReading)           # (a frozen dataclass's __init__ costs 1.5 us more)
        r.__dict__.update(t_us=t_us,
                          gyro_frd_rps=(w0 + bg[0] + sg * n[0], w1 + bg[1] + sg * n[1], w2 + bg[2] + sg * n[2]),
                          accel_frd_mps2=(f0 + ba[0] + sa * n[3], f1 + ba[1] + sa * n[4], f2 + ba[2] + sa * n[5]))
        return r


_new = object.__new__
