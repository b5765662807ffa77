"""Typed airframe descriptions: geometry, rotors, mass, sensors.

One frozen dataclass tree per vehicle; the JSBSim model beside it carries the
same figures (a test checks that JSBSim reproduces them). Body frame is FRD,
positions in metres from the centre of gravity.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import SflyError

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


class CameraSpecError(SflyError):
    """A camera description that cannot describe a camera (bad size, rate, extrinsics)."""


@dataclass(frozen=True)
class Exposure:
    """Sensor response. The world's orthophoto is scene radiance expressed as the DN a pixel
    reads at `reference_exposure_s` and unity gain; the image is
    black_level + texture * gain * exposure_s / reference_exposure_s (+ noise), clipped to
    [0, saturation_dn]. Shot noise: the signal above black, in electrons, is Poisson
    (Gaussian here) with electrons_per_dn / gain electrons per DN."""
    exposure_s: float = 0.002             # global shutter open time (bright outdoor light)
    reference_exposure_s: float = 0.002
    gain: float = 1.0                     # analog gain, linear (MT9V034: 1x..4x)
    black_level_dn: float = 0.0
    saturation_dn: float = 255.0          # 8-bit output
    electrons_per_dn: float = 40.0        # ~10 ke- full well over 255 DN (assumed, MT9V034 class)


@dataclass(frozen=True)
class CameraSpec:
    """One camera: pinhole + OpenCV radial-tangential distortion, OpenCV camera frame
    (x right, y down, z out of the lens), mounted at T_body_camera (camera -> body FRD:
    p_body = R @ p_cam + t; the camera's optical centre is t, in metres from the CG)."""
    name: str
    width_px: int
    height_px: int
    rate_hz: float
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float]                 # OpenCV radtan k1, k2, p1, p2
    T_body_camera: tuple[tuple[float, float, float, float], ...]   # 4x4, rows
    time_offset_s: float = 0.0            # camera minus IMU: stamp = true mid-exposure time + offset
    exposure: Exposure = field(default_factory=Exposure)
    noise_sigma: float = 1.0              # read noise, DN (1-sigma)
    motion_blur: bool = False             # average sub-renders across the exposure

    def exposure_closed(self, n: int, t_s: float) -> bool:
        """Whether frame n (triggered at n / rate_hz) has closed its exposure by t_s: the bridge's rig
        captures it at the first exchange where this holds, and a companion in another process
        knows from it which frames an exchange brings (common.lockstep)."""
        return n / self.rate_hz + self.exposure.exposure_s <= t_s

    def __post_init__(self):
        if self.width_px < 2 or self.height_px < 2:
            raise CameraSpecError(f"camera {self.name}: image {self.width_px}x{self.height_px} px is too small")
        if not self.rate_hz > 0:
            raise CameraSpecError(f"camera {self.name}: rate_hz = {self.rate_hz} must be positive")
        if not (self.fx > 0 and self.fy > 0):
            raise CameraSpecError(f"camera {self.name}: focal lengths {self.fx}, {self.fy} must be positive")
        if len(self.dist) != 4:
            raise CameraSpecError(f"camera {self.name}: dist needs k1, k2, p1, p2, got {len(self.dist)} values")
        T = self.T_body_camera
        if len(T) != 4 or any(len(row) != 4 for row in T) or tuple(T[3]) != (0.0, 0.0, 0.0, 1.0):
            raise CameraSpecError(f"camera {self.name}: T_body_camera must be a 4x4 rigid transform "
                                  "with last row (0, 0, 0, 1)")
        R = [row[:3] for row in T[:3]]
        for i in range(3):
            for j in range(3):
                dot = sum(R[k][i] * R[k][j] for k in range(3))
                if abs(dot - (1.0 if i == j else 0.0)) > 1e-6:
                    raise CameraSpecError(f"camera {self.name}: T_body_camera's rotation is not orthonormal")
        det = (R[0][0] * (R[1][1] * R[2][2] - R[1][2] * R[2][1])
               - R[0][1] * (R[1][0] * R[2][2] - R[1][2] * R[2][0])
               + R[0][2] * (R[1][0] * R[2][1] - R[1][1] * R[2][0]))
        if det < 0:
            raise CameraSpecError(f"camera {self.name}: T_body_camera's rotation is a reflection")
        if not self.exposure.exposure_s < 1.0 / self.rate_hz:
            raise CameraSpecError(f"camera {self.name}: exposure {self.exposure.exposure_s} s does not fit "
                                  f"in a frame period at {self.rate_hz} Hz")

    @property
    def p_body_m(self) -> tuple[float, float, float]:
        """Optical centre in the body frame."""
        return (self.T_body_camera[0][3], self.T_body_camera[1][3], self.T_body_camera[2][3])


@dataclass(frozen=True)
class StereoSpec:
    """A hardware-synchronised pair; the baseline is the distance between the optical centres."""
    left: CameraSpec
    right: CameraSpec

    def __post_init__(self):
        if self.left.rate_hz != self.right.rate_hz:
            raise CameraSpecError(f"stereo {self.left.name}/{self.right.name}: rates "
                                  f"{self.left.rate_hz} and {self.right.rate_hz} Hz differ")

    @property
    def baseline_m(self) -> float:
        return math.dist(self.left.p_body_m, self.right.p_body_m)

    @property
    def rate_hz(self) -> float:
        return self.left.rate_hz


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
    cameras: tuple[CameraSpec, ...] = ()      # cam0 first: the one the visual odometry uses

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
