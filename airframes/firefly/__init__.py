"""AscTec FireFly hexacopter (paper Table 2)."""
import math
from pathlib import Path

from airframes.spec import (
    Airframe,
    Battery,
    CameraSpec,
    MotorModel,
    Rotor,
    Sensors,
    StereoSpec,
)

ARM_M = 0.215  # AscTec FireFly arm length (RotorS firefly.xacro)

# Hexagon, rotors numbered 1..6 clockwise seen from above starting front-right,
# so rotor i+3 is opposite rotor i (paper Fig. 2: motor 4 opposite motor 1);
# alternating spin, rotor 1 counter-clockwise.
ROTORS = tuple(
    Rotor(index=i + 1, azimuth_deg=30.0 + 60.0 * i, arm_m=ARM_M, spin=+1 if i % 2 == 0 else -1)
    for i in range(6)
)

# Cameras. All three are MT9V034-class: 752x480 global-shutter monochrome, the sensor of the
# mvBlueFOX-MLC200w (Matrix Vision/Balluff manual) and of the VI-Sensor that recorded EuRoC
# (MT9V034 stereo, 20 Hz). Intrinsics and radtan distortion are EuRoC MAV's calibrations
# (mav0/cam0 and mav0/cam1 sensor.yaml), used as they are rather than invented. With its
# barrel distortion (k1 = -0.283) EuRoC's cam0 sees 93 deg horizontally, 60 deg vertically
# and 106 deg across the diagonal through the pixel edges (the 79 deg of 2 atan(376 / fx)
# ignores the distortion): already a wide-angle lens. A still wider lens is normally
# calibrated with an equidistant or omnidirectional model (Kalibr's equi, OCamCalib); a
# radtan polynomial extrapolated past the range it was fitted over is not trustworthy, so
# no wider radtan lens is made up here.
_EUROC_CAM0 = dict(fx=458.654, fy=457.296, cx=367.215, cy=248.375,
                   dist=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
_EUROC_CAM1 = dict(fx=457.587, fy=456.134, cx=379.999, cy=255.238,
                   dist=(-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05))


def _T(columns, t) -> tuple[tuple[float, ...], ...]:
    """4x4 T_body_camera from the camera's x, y, z axes in body FRD and its position (m)."""
    (x, y, z) = columns
    return ((x[0], y[0], z[0], t[0]), (x[1], y[1], z[1], t[1]), (x[2], y[2], z[2], t[2]),
            (0.0, 0.0, 0.0, 1.0))


# cam0: looking straight down (camera z = body z), camera x = body right, so image up is
# forward; optical centre 5 cm under the CG (under the centre plate; assumed, not measured).
CAM0 = CameraSpec(
    name="cam0", width_px=752, height_px=480, rate_hz=30.0, **_EUROC_CAM0,
    T_body_camera=_T(((0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)), (0.0, 0.0, 0.05)),
    time_offset_s=0.0,
)

# cam1 (left) / cam2 (right): forward-looking stereo for mapping, pitched 20 deg down, 11 cm
# baseline and 20 Hz as EuRoC's VI-Sensor (its cam0-cam1 T_BS translations differ by 0.110 m);
# 10 cm ahead of and 2 cm under the CG (assumed).
_PITCH = math.radians(20.0)
_FWD_AXES = ((0.0, 1.0, 0.0),                                   # x: body right
             (-math.sin(_PITCH), 0.0, math.cos(_PITCH)),          # y: down, tilted back
             (math.cos(_PITCH), 0.0, math.sin(_PITCH)))           # z: forward, 20 deg down
BASELINE_M = 0.110
CAM1 = CameraSpec(name="cam1", width_px=752, height_px=480, rate_hz=20.0, **_EUROC_CAM0,
                  T_body_camera=_T(_FWD_AXES, (0.10, -BASELINE_M / 2, 0.02)))
CAM2 = CameraSpec(name="cam2", width_px=752, height_px=480, rate_hz=20.0, **_EUROC_CAM1,
                  T_body_camera=_T(_FWD_AXES, (0.10, BASELINE_M / 2, 0.02)))
STEREO = StereoSpec(left=CAM1, right=CAM2)

FIREFLY = Airframe(
    name="firefly",
    jsbsim_model="firefly",
    folder=Path(__file__).resolve().parent,
    empty_mass_kg=0.640,        # paper Table 2: empty weight without battery
    payload_mass_kg=0.100,      # onboard computer + camera, so take-off mass = 1,090 g (Table 2 maximum)
    ixx_kgm2=0.013,             # paper Table 2
    iyy_kgm2=0.013,             # paper Table 2
    izz_kgm2=0.021,             # paper Table 2
    rotors=ROTORS,
    motor=MotorModel(),
    battery=Battery(),
    sensors=Sensors(),
    gear_height_m=0.12,
    drag_xy_nspm=0.10,
    drag_z_nspm=0.15,
    cameras=(CAM0, CAM1, CAM2),
)
