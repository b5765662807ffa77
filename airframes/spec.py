"""Typed airframe descriptions: geometry, rotors, mass, sensors.

One frozen dataclass tree per vehicle; the JSBSim model beside it carries the
same figures (a test checks that JSBSim reproduces them). Body frame is FRD,
positions in metres from the centre of gravity.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

GRAVITY_MPS2 = 9.80665  # standard gravity


@dataclass(frozen=True)
class Rotor:
    """One rotor. `spin` is +1 when the rotor's reaction torque on the body is
    positive about body z (down), i.e. the propeller turns counter-clockwise
    seen from above; -1 for clockwise."""
    index: int                # 1-based, as the paper and MAVLink number motors
    azimuth_deg: float        # from body x (forward) towards body y (right)
    arm_m: float              # distance from the CG in the x-y plane
    spin: int                 # +1 CCW seen from above, -1 CW

    @property
    def p_in_body_m(self) -> tuple[float, float, float]:
        a = math.radians(self.azimuth_deg)
        return (self.arm_m * math.cos(a), self.arm_m * math.sin(a), 0.0)


@dataclass(frozen=True)
class MotorModel:
    """Electric motor + fixed-pitch propeller, reversible.

    Normalised rotor speed w in [-1, 1] follows the command u with a first-order
    lag; thrust = thrust_max_n * w * |w| (thrust ~ speed squared, negative when
    the rotor runs in reverse); reaction torque about body z = spin * kappa * thrust.
    """
    thrust_max_n: float = 4.0          # 24 N total at 10.5 V (paper Table 2) / 6 rotors
    kappa_m: float = 0.016             # torque/thrust ratio (RotorS firefly moment_constant)
    time_constant_s: float = 0.02      # first-order motor lag (RotorS firefly: 12.5 ms up, 25 ms down)


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time noise densities, Kalibr convention (EuRoC ADIS16448 figures)."""
    gyro_noise_density: float = 1.6968e-4      # rad/s/sqrt(Hz)
    gyro_random_walk: float = 1.9393e-5        # rad/s^2/sqrt(Hz)
    accel_noise_density: float = 2.0e-3        # m/s^2/sqrt(Hz)
    accel_random_walk: float = 3.0e-3          # m/s^3/sqrt(Hz)
    gyro_bias_init_rps: float = 2.0e-3         # 1-sigma turn-on bias
    accel_bias_init_mps2: float = 2.0e-2       # 1-sigma turn-on bias


@dataclass(frozen=True)
class BaroNoise:
    noise_pa: float = 1.5             # white noise per sample (~12 cm)
    drift_pa_per_sqrt_s: float = 0.05  # slow random walk
    rate_hz: int = 50


@dataclass(frozen=True)
class MagNoise:
    noise_gauss: float = 0.003
    rate_hz: int = 100


@dataclass(frozen=True)
class GpsNoise:
    horizontal_m: float = 0.5
    vertical_m: float = 0.8
    velocity_mps: float = 0.05
    rate_hz: int = 10


@dataclass(frozen=True)
class MocapNoise:
    position_m: float = 0.001          # millimetre noise (Vicon class)
    attitude_rad: float = 0.002
    rate_hz: int = 100


@dataclass(frozen=True)
class Sensors:
    p_imu_in_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)   # IMU at the CG on the damped inner frame
    imu: ImuNoise = field(default_factory=ImuNoise)
    baro: BaroNoise = field(default_factory=BaroNoise)
    mag: MagNoise = field(default_factory=MagNoise)
    gps: GpsNoise = field(default_factory=GpsNoise)
    mocap: MocapNoise = field(default_factory=MocapNoise)


@dataclass(frozen=True)
class Battery:
    capacity_mah: float = 4900.0      # LiPolice 4,900 mAh (paper, flight-time section)
    cells: int = 3
    v_full: float = 12.6
    v_empty: float = 10.5             # 24 N total thrust is quoted at 10.5 V
    mass_kg: float = 0.350


@dataclass(frozen=True)
class Airframe:
    name: str
    jsbsim_model: str                 # file stem of the JSBSim model in the airframe's folder
    folder: Path
    empty_mass_kg: float
    payload_mass_kg: float
    ixx_kgm2: float
    iyy_kgm2: float
    izz_kgm2: float
    rotors: tuple[Rotor, ...]
    motor: MotorModel
    battery: Battery
    sensors: Sensors
    gear_height_m: float              # CG height above the ground when landed
    drag_xy_nspm: float               # linear drag, N per m/s (rotor + body)
    drag_z_nspm: float

    @property
    def mass_kg(self) -> float:
        return self.empty_mass_kg + self.battery.mass_kg + self.payload_mass_kg

    @property
    def thrust_max_total_n(self) -> float:
        return self.motor.thrust_max_n * len(self.rotors)

    @property
    def hover_thrust_fraction(self) -> float:
        return self.mass_kg * GRAVITY_MPS2 / self.thrust_max_total_n

    @property
    def jsbsim_xml(self) -> Path:
        return self.folder / f"{self.jsbsim_model}.xml"
