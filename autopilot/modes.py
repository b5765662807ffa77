"""Flight modes, encoded in HEARTBEAT.custom_mode as PX4 does (main mode in byte 2,
sub mode in byte 3), because MAVSDK and QGroundControl decode a generic autopilot's
modes that way."""
from __future__ import annotations

import enum


class MainMode(enum.IntEnum):       # PX4 px4_custom_mode.h
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class FlightMode(enum.Enum):
    """The modes this FCU flies, with their PX4 (main, sub) encoding."""
    HOLD = (MainMode.AUTO, AutoSubMode.LOITER)
    TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF)
    LAND = (MainMode.AUTO, AutoSubMode.LAND)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (int(main) << 16) | (int(sub) << 24)
