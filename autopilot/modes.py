"""Flight modes, encoded in HEARTBEAT.custom_mode as PX4 does (main mode in byte 2,
sub mode in byte 3), because MAVSDK and QGroundControl decode a generic autopilot's
modes that way; the same modes are offered as MAVLink standard modes
(AVAILABLE_MODES, CURRENT_MODE, MAV_CMD_DO_SET_STANDARD_MODE)."""
from __future__ import annotations

import enum

from pymavlink.dialects.v20 import development as mavlink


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
    """The modes this FCU flies: (PX4 main, PX4 sub, MAVLink standard mode, name)."""
    POSCTL = (MainMode.POSCTL, 0, mavlink.MAV_STANDARD_MODE_POSITION_HOLD, "Position")
    HOLD = (MainMode.AUTO, AutoSubMode.LOITER, 0, "Hold")
    TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF, mavlink.MAV_STANDARD_MODE_TAKEOFF, "Takeoff")
    LAND = (MainMode.AUTO, AutoSubMode.LAND, mavlink.MAV_STANDARD_MODE_LAND, "Land")
    MISSION = (MainMode.AUTO, AutoSubMode.MISSION, mavlink.MAV_STANDARD_MODE_MISSION, "Mission")
    RTL = (MainMode.AUTO, AutoSubMode.RTL, mavlink.MAV_STANDARD_MODE_SAFE_RECOVERY, "Return")
    OFFBOARD = (MainMode.OFFBOARD, 0, 0, "Offboard")

    @property
    def custom_mode(self) -> int:
        main, sub, _, _ = self.value
        return (int(main) << 16) | (int(sub) << 24)

    @property
    def standard_mode(self) -> int:
        return self.value[2]

    @property
    def label(self) -> str:
        return self.value[3]

    @classmethod
    def from_custom(cls, main: int, sub: int) -> "FlightMode | None":
        for m in cls:
            if int(m.value[0]) == main and (int(m.value[1]) == sub or (m.value[1] == 0 and sub == 0)):
                return m
        if main == MainMode.AUTO and sub == AutoSubMode.READY:
            return cls.HOLD
        return None

    @classmethod
    def from_standard(cls, standard: int) -> "FlightMode | None":
        if standard == mavlink.MAV_STANDARD_MODE_NON_STANDARD:
            return None
        for m in cls:
            if m.standard_mode == standard:
                return m
        return None


ALL_MODES = tuple(FlightMode)
