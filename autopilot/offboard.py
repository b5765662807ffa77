"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET with PX4's rules.

Every type_mask PX4 accepts (position, velocity, acceleration, yaw, yaw rate, in any
combination) in LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED and BODY_FRD
frames; relative frames are resolved when the setpoint arrives (offsets from the
current position, body vectors rotated by the current heading, as PX4 does).
Offboard can only be entered while a stream faster than 2 Hz is arriving, and the
commander falls back when none arrived for COM_OF_LOSS_T. Times are simulation time.
"""
from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import development as mavlink

from autopilot.position import PositionSetpoint

if TYPE_CHECKING:
    from autopilot.commander import AttitudeTarget, NavInputs

# POSITION_TARGET_TYPEMASK
X_IGNORE, Y_IGNORE, Z_IGNORE = 1, 2, 4
VX_IGNORE, VY_IGNORE, VZ_IGNORE = 8, 16, 32
AX_IGNORE, AY_IGNORE, AZ_IGNORE = 64, 128, 256
FORCE_SET, YAW_IGNORE, YAW_RATE_IGNORE = 512, 1024, 2048
# ATTITUDE_TARGET_TYPEMASK
ROLL_RATE_IGNORE, PITCH_RATE_IGNORE, YAW_RATE_IGNORE_ATT = 1, 2, 4
THRUST_IGNORE, ATTITUDE_IGNORE = 64, 128

MIN_STREAM_HZ = 2.0
ABSOLUTE_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED,)
OFFSET_FRAMES = (mavlink.MAV_FRAME_LOCAL_OFFSET_NED,)
BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD)


class OffboardRejected(Exception):
    """A setpoint this vehicle cannot follow (frame or mask); the message says why."""


class OffboardInput:
    def __init__(self):
        self._arrivals: deque[float] = deque(maxlen=4)
        self._position: PositionSetpoint | None = None
        self._attitude: "AttitudeTarget | None" = None
        self.rejected = 0

    def streaming(self, t_s: float) -> bool:
        """A stream faster than MIN_STREAM_HZ is arriving: the last setpoint is younger than its period
        (PX4 lets offboard be entered only then; MAVSDK sends one setpoint, then starts)."""
        return bool(self._arrivals) and t_s - self._arrivals[-1] <= 1.0 / MIN_STREAM_HZ

    def alive(self, t_s: float, loss_s: float) -> bool:
        """Setpoints still arriving within COM_OF_LOSS_T."""
        return bool(self._arrivals) and t_s - self._arrivals[-1] <= loss_s

    def position_setpoint(self, nav: "NavInputs") -> PositionSetpoint | None:
        return self._position

    def attitude_target(self) -> "AttitudeTarget | None":
        return self._attitude

    def on_position_target(self, msg, nav: "NavInputs", t_s: float) -> None:
        mask = msg.type_mask
        frame = msg.coordinate_frame
        if frame not in ABSOLUTE_FRAMES + OFFSET_FRAMES + BODY_FRAMES:
            self.rejected += 1
            raise OffboardRejected(f"offboard setpoint frame {frame} not supported")
        p = [math.nan if mask & b else v for v, b in ((msg.x, X_IGNORE), (msg.y, Y_IGNORE), (msg.z, Z_IGNORE))]
        v = [math.nan if mask & b else x for x, b in ((msg.vx, VX_IGNORE), (msg.vy, VY_IGNORE), (msg.vz, VZ_IGNORE))]
        a = [math.nan if mask & b else x for x, b in ((msg.afx, AX_IGNORE), (msg.afy, AY_IGNORE), (msg.afz, AZ_IGNORE))]
        if all(math.isnan(x) for x in p + v + a):
            self.rejected += 1
            raise OffboardRejected("offboard setpoint ignores position, velocity and acceleration")
        if frame in BODY_FRAMES:
            c, s = math.cos(nav.yaw_rad), math.sin(nav.yaw_rad)
            rot = lambda x, y: (c * x - s * y, s * x + c * y)
            p[0], p[1] = rot(p[0], p[1])
            v[0], v[1] = rot(v[0], v[1])
            a[0], a[1] = rot(a[0], a[1])
        if frame not in ABSOLUTE_FRAMES:
            p = [pi + ci for pi, ci in zip(p, nav.p_ned_m)]
        yaw = math.nan if mask & YAW_IGNORE else msg.yaw
        yaw_rate = math.nan if mask & YAW_RATE_IGNORE else msg.yaw_rate
        self._position = PositionSetpoint(tuple(p), tuple(v), yaw, tuple(a), yaw_rate)
        self._attitude = None
        self._arrivals.append(t_s)

    def on_attitude_target(self, msg, t_s: float) -> None:
        from autopilot.commander import AttitudeTarget
        mask = msg.type_mask
        q = None if mask & ATTITUDE_IGNORE else tuple(float(x) for x in msg.q)
        if q is not None:
            n = math.sqrt(sum(x * x for x in q))
            if not 0.9 < n < 1.1:
                self.rejected += 1
                raise OffboardRejected("attitude target quaternion is not normalised")
            q = tuple(x / n for x in q)
        rates = None
        if not mask & (ROLL_RATE_IGNORE | PITCH_RATE_IGNORE | YAW_RATE_IGNORE_ATT) or q is None:
            rates = (0.0 if mask & ROLL_RATE_IGNORE else msg.body_roll_rate,
                     0.0 if mask & PITCH_RATE_IGNORE else msg.body_pitch_rate,
                     0.0 if mask & YAW_RATE_IGNORE_ATT else msg.body_yaw_rate)
        if mask & THRUST_IGNORE or not 0.0 <= msg.thrust <= 1.0:
            self.rejected += 1
            raise OffboardRejected("attitude target without a thrust in 0..1")
        self._attitude = AttitudeTarget(q, rates, float(msg.thrust))
        self._position = None
        self._arrivals.append(t_s)
