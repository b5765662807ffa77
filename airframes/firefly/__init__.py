"""AscTec FireFly hexacopter (paper Table 2)."""
from pathlib import Path

from airframes.spec import Airframe, Battery, MotorModel, Rotor, Sensors

ARM_M = 0.215  # AscTec FireFly arm length (RotorS firefly.xacro)

# Hexagon, rotors numbered 1..6 clockwise seen from above starting front-right,
# so rotor i+3 is opposite rotor i (paper Fig. 2: motor 4 opposite motor 1);
# alternating spin, rotor 1 counter-clockwise.
ROTORS = tuple(
    Rotor(index=i + 1, azimuth_deg=30.0 + 60.0 * i, arm_m=ARM_M, spin=+1 if i % 2 == 0 else -1)
    for i in range(6)
)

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
)
