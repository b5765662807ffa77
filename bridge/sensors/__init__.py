"""Sensor models: turn the flight-dynamics state into what real sensors report.

Every model draws from its own seeded generator, so a scenario plus a seed
reproduces a run. Noise figures come from the airframe description.
"""
from bridge.sensors.baro import Barometer, BaroReading
from bridge.sensors.gps import Gps, GpsReading
from bridge.sensors.imu import Imu, ImuReading
from bridge.sensors.mag import Magnetometer
from bridge.sensors.mocap import MotionCapture, MocapReading

__all__ = ["Barometer", "BaroReading", "Gps", "GpsReading", "Imu", "ImuReading",
           "Magnetometer", "MotionCapture", "MocapReading"]
