"""AscTec FireFly hexacopter (paper Table 2)."""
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

# cam1 (left) / cam2 (right): the mapping stereo pair, looking straight down beside cam0 and
# parallel to it (camera x = body right, so the baseline runs along camera x and the pair is
# rectified up to the small intrinsic differences of the two EuRoC calibrations), 0.30 m apart
# on a bar across the underside of the frame, triggered at 3 Hz on cam0's time grid (every
# 10th cam0 trigger: both open at n / 3 s, with cam0's exposure, so their stamps are cam0's).
#
# Why not the VI-Sensor's forward pair (pitched 20 deg down, 0.11 m, 20 Hz, as this airframe had
# it): for the ground station's height map from 4-12 m (issue 16) it sees the wrong things at
# the wrong range and costs the most. Depth error of a pair: sigma_Z = Z^2 sigma_d / (f b), with
# f = 458.7 px and sigma_d = 0.25 px (semi-global matching with sub-pixel disparity on textured
# ground; 0.5 px doubles every figure):
# - forward, pitched 20 deg: the optical axis meets the ground at Z = h / sin 20 deg = 2.9 h
#   (17.5 m from 6 m), the image's top edge (27.7 deg above the axis) points 7.7 deg above the
#   horizon, its bottom edge meets the ground at 1.35 h. At 6 m, sigma_Z = 1.52 m on the axis and
#   0.33 m at the bottom edge (b = 0.11 m): a 10 cm height map gets nothing from most pixels, and
#   the far half of the image is sky and terrain seen at grazing angles (smeared over many cells).
# - nadir, b = 0.30 m: Z = h over flat ground; sigma_Z = 0.029 / 0.065 / 0.116 / 0.262 m at
#   4 / 6 / 8 / 12 m (b = 0.11 m nadir: 0.079 / 0.178 / 0.317 / 0.714 m). A 10 cm cell is
#   10-16 px of a nadir view below 7 m (the lanes' heights) and is seen by tens of pairs, so
#   the fused cell error goes well under 10 cm; a single pixel's does at 4-8 m already.
# - range of disparities: f b / Z = 34 px at 4 m, 11 px at 12 m, 69 px at 2 m (the survey's
#   clearance over a roof): all inside SGBM's usual 128 disparities; the two footprints overlap
#   by 95 % at 4 m (the pair sees 6.5 m x 4.2 m of ground there, 1.64 h x 1.05 h).
# - baseline: on the FireFly (rotors on 0.215 m arms) a 0.30 m bar (+-0.15 m) stays inside the
#   rotor circle and the landing gear, stiff enough in carbon not to flex the extrinsics; 0.4 m
#   and more would overhang the arms. 0.25 m would cost 20 % more depth error everywhere.
# - render cost: a nadir view costs what cam0 does (~20 ms on one core along the survey), the
#   forward one ~100 ms (its rays run far, many to the world's edge); at 3 Hz the pair adds
#   6 renders/s to cam0's 30 (0.12 s of a core per second of flight instead of 4 s at 20 Hz).
# - rate: at the survey's 1.2 m/s a pair every 0.4 m; from 4 m a ground point stays in view for
#   ~10 pairs. The VO's keyframes fall between pairs (at most 1/6 s from one).
# Optical centres 5 cm under the CG as cam0 (assumed, not measured).
BASELINE_M = 0.30
STEREO_RATE_HZ = 3.0
_NADIR_AXES = ((0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0))   # cam0's: x right, y back, z down
CAM1 = CameraSpec(name="cam1", width_px=752, height_px=480, rate_hz=STEREO_RATE_HZ, **_EUROC_CAM0,
                  T_body_camera=_T(_NADIR_AXES, (0.0, -BASELINE_M / 2, 0.05)))
CAM2 = CameraSpec(name="cam2", width_px=752, height_px=480, rate_hz=STEREO_RATE_HZ, **_EUROC_CAM1,
                  T_body_camera=_T(_NADIR_AXES, (0.0, BASELINE_M / 2, 0.05)))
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
