"""Battery emulation on the FCU, as PX4's simulated battery in HIL (HIL_SENSOR carries none).

Current from the rotors' thrust by momentum theory (power ~ thrust^1.5), calibrated
to the paper's figure: about 16 min of hover with the 4,900 mAh pack at 1.39 kg
take-off mass using 85 % of the capacity (Fig. 6). Voltage from a LiPo discharge
curve on the state of charge, less the internal-resistance drop.
"""
from __future__ import annotations

from airframes.spec import Battery

G = 9.80665
_REF_THRUST_N = 1.39 * G              # 640 g + ~350 g battery + 400 g payload (paper Fig. 6)
_REF_CURRENT_A = 0.85 * 4.9 / (16.0 / 60.0)   # 85 % of 4.9 Ah in 16 min
AVIONICS_CURRENT_A = 0.6
R_INTERNAL_OHM = 0.015

# open-circuit volts per cell against state of charge (typical LiPo)
_OCV = [(0.0, 3.30), (0.05, 3.50), (0.1, 3.65), (0.2, 3.73), (0.4, 3.80), (0.6, 3.87), (0.8, 3.98), (0.9, 4.07), (1.0, 4.20)]


class BatteryModel:
    def __init__(self, spec: Battery):
        self.spec = spec
        self.consumed_mah = 0.0
        self.current_a = AVIONICS_CURRENT_A
        self.voltage_v = self._ocv(1.0) * spec.cells

    @property
    def remaining(self) -> float:
        return max(0.0, 1.0 - self.consumed_mah / self.spec.capacity_mah)

    def update(self, total_thrust_n: float, dt_s: float) -> None:
        t = max(0.0, total_thrust_n)
        self.current_a = AVIONICS_CURRENT_A + (_REF_CURRENT_A - AVIONICS_CURRENT_A) * (t / _REF_THRUST_N) ** 1.5
        self.consumed_mah += self.current_a * dt_s / 3.6        # A s -> mAh
        self.voltage_v = self._ocv(self.remaining) * self.spec.cells - R_INTERNAL_OHM * self.current_a

    @staticmethod
    def _ocv(soc: float) -> float:
        for (s0, v0), (s1, v1) in zip(_OCV, _OCV[1:]):
            if soc <= s1:
                return v0 + (v1 - v0) * (soc - s0) / (s1 - s0)
        return _OCV[-1][1]
