"""HLP commander: arming with pre-arm checks, take-off, hold, land, land detection and
auto-disarm. Pure logic on simulation time; the MAVLink face is in fcu.py."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from autopilot.modes import FlightMode
from autopilot.position import PositionSetpoint

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CommanderConfig:
    takeoff_alt_default_m: float = 2.5       # PX4 MIS_TAKEOFF_ALT
    takeoff_speed_mps: float = 1.0           # PX4 MPC_TKO_SPEED-like ramp
    land_speed_mps: float = 0.7              # PX4 MPC_LAND_SPEED
    disarm_after_land_s: float = 2.0         # PX4 COM_DISARM_LAND
    disarm_preflight_s: float = 10.0         # PX4 COM_DISARM_PRFLT: armed but never took off
    land_detect_time_s: float = 0.5
    takeoff_alt_max_m: float = 100.0


class CommandRefused(Exception):
    """A command the vehicle will not carry out; the message is the reason for STATUSTEXT."""


@dataclass
class NavInputs:
    p_ned_m: tuple[float, float, float]
    v_ned_mps: tuple[float, float, float]
    yaw_rad: float
    thrust_fraction: float          # collective thrust command / maximum
    hover_fraction: float
    estimator_ok: bool


class Commander:
    def __init__(self, cfg: CommanderConfig = CommanderConfig()):
        self.cfg = cfg
        self.armed = False
        self.landed = True
        self.mode = FlightMode.HOLD
        self.setpoint: PositionSetpoint | None = None
        self.events: list[str] = []          # STATUSTEXT lines for the FCU to send
        self._takeoff_target_d_m = 0.0
        self._land_candidate_s = 0.0
        self._landed_for_s = 0.0

    # --- commands -------------------------------------------------------------
    def arm(self, nav: NavInputs, force: bool = False) -> None:
        if self.armed:
            return
        if not force:
            if not nav.estimator_ok:
                raise CommandRefused("Arming denied: estimator not ready (no position fix)")
        self.armed = True
        self.landed = True
        self.mode = FlightMode.HOLD
        self.setpoint = None
        self._landed_for_s = 0.0
        self.events.append("Armed")

    def disarm(self, force: bool = False) -> None:
        if not self.armed:
            return
        if not self.landed and not force:
            raise CommandRefused("Disarming denied: not landed")
        self.armed = False
        self.landed = True
        self.setpoint = None
        self.mode = FlightMode.HOLD
        self.events.append("Disarmed")

    def takeoff(self, nav: NavInputs, height_m: float) -> None:
        if not self.armed:
            raise CommandRefused("Takeoff denied: vehicle not armed")
        if not self.landed and self.mode is not FlightMode.HOLD:
            raise CommandRefused("Takeoff denied: already flying")
        if math.isnan(height_m):
            height_m = self.cfg.takeoff_alt_default_m
        if not 0.3 <= height_m <= self.cfg.takeoff_alt_max_m:
            raise CommandRefused(f"Takeoff denied: height {height_m:.1f} m outside 0.3..{self.cfg.takeoff_alt_max_m:.0f} m")
        p = nav.p_ned_m
        self._takeoff_target_d_m = -height_m
        self.setpoint = PositionSetpoint((p[0], p[1], p[2]), yaw_rad=nav.yaw_rad)
        self.mode = FlightMode.TAKEOFF
        self.landed = False
        self._land_candidate_s = 0.0
        self.events.append(f"Takeoff to {height_m:.1f} m")

    def land(self, nav: NavInputs) -> None:
        if not self.armed:
            raise CommandRefused("Land denied: vehicle not armed")
        if self.landed:
            return
        p = nav.p_ned_m
        yaw = self.setpoint.yaw_rad if self.setpoint else nav.yaw_rad
        self.setpoint = PositionSetpoint((p[0], p[1], p[2]), (0.0, 0.0, self.cfg.land_speed_mps), yaw)
        self.mode = FlightMode.LAND
        self._land_candidate_s = 0.0
        self.events.append("Landing")

    # --- periodic update --------------------------------------------------------
    def update(self, nav: NavInputs, dt_s: float) -> None:
        if not self.armed:
            return
        cfg = self.cfg
        if self.mode is FlightMode.TAKEOFF and self.setpoint is not None:
            sp = self.setpoint
            z = max(self._takeoff_target_d_m, sp.p_ned_m[2] - cfg.takeoff_speed_mps * dt_s)
            self.setpoint = PositionSetpoint((sp.p_ned_m[0], sp.p_ned_m[1], z), (0.0, 0.0, -cfg.takeoff_speed_mps), sp.yaw_rad)
            if z <= self._takeoff_target_d_m:
                self.setpoint = PositionSetpoint((sp.p_ned_m[0], sp.p_ned_m[1], z), yaw_rad=sp.yaw_rad)
                if abs(nav.p_ned_m[2] - z) < 0.15:
                    self.mode = FlightMode.HOLD
                    self.events.append("Takeoff complete, holding")
        elif self.mode is FlightMode.LAND and self.setpoint is not None and not self.landed:
            sp = self.setpoint
            # velocity-controlled descent: the position setpoint follows the vehicle down
            self.setpoint = PositionSetpoint((sp.p_ned_m[0], sp.p_ned_m[1], nav.p_ned_m[2]),
                                             (0.0, 0.0, cfg.land_speed_mps), sp.yaw_rad)
            still = abs(nav.v_ned_mps[2]) < 0.15 and math.hypot(nav.v_ned_mps[0], nav.v_ned_mps[1]) < 0.3
            low_thrust = nav.thrust_fraction < 0.7 * nav.hover_fraction
            self._land_candidate_s = self._land_candidate_s + dt_s if (still and low_thrust) else 0.0
            if self._land_candidate_s >= cfg.land_detect_time_s:
                self.landed = True
                self.setpoint = None
                self._landed_for_s = 0.0
                self.events.append("Landing detected")
        if self.landed:
            self._landed_for_s += dt_s
            if self.mode is FlightMode.LAND and self._landed_for_s >= cfg.disarm_after_land_s:
                self.disarm()
            elif self.mode is FlightMode.HOLD and self._landed_for_s >= cfg.disarm_preflight_s:
                self.events.append("Auto-disarm: no takeoff")
                self.disarm()
