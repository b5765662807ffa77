"""The command micro-service: COMMAND_LONG and COMMAND_INT, every one answered by one
COMMAND_ACK. Unknown commands get MAV_RESULT_UNSUPPORTED, refused ones
MAV_RESULT_DENIED with the reason as STATUSTEXT. A retransmission (same sender,
command and parameters, confirmation > 0) within a few seconds is not carried out
again: the first result is re-sent, since the first ACK may be what was lost.
"""
from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING, Callable

from pymavlink.dialects.v20 import development as mavlink

from autopilot.commander import CommandRefused
from autopilot.modes import FlightMode
from common import geodesy

if TYPE_CHECKING:
    from autopilot.fcu import Fcu
    from common.mavlink_io import MavEndpoint

log = logging.getLogger(__name__)

FORCE_MAGIC = 21196              # MAV_CMD_COMPONENT_ARM_DISARM param2: force arm/disarm
DUPLICATE_WINDOW_S = 3.0


class Unsupported(Exception):
    """A command, or a parameter of one, this vehicle does not implement."""


def _f(x: float, default: float = math.nan) -> float:
    return default if x is None or math.isnan(x) else float(x)


class CommandService:
    def __init__(self, fcu: "Fcu", clock_s: Callable[[], float] = time.monotonic):
        self.fcu = fcu
        self.clock_s = clock_s
        self._recent: dict[tuple, tuple[float, tuple, int]] = {}
        self._oldest_s = math.inf          # the oldest time in _recent
        self.duplicates = 0
        self._table = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._land,
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: self._hold,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._rtl,
            mavlink.MAV_CMD_DO_SET_MODE: self._set_mode,
            mavlink.MAV_CMD_DO_SET_STANDARD_MODE: self._set_standard_mode,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._request_capabilities,
            mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: self._request_protocol_version,
            mavlink.MAV_CMD_MISSION_START: self._mission_start,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self._set_mission_current,
            mavlink.MAV_CMD_DO_REPOSITION: self._reposition,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._change_speed,
            mavlink.MAV_CMD_INJECT_FAILURE: self._inject_failure,
        }

    def extend(self, command: int, handler) -> None:
        """Register another command: handler(ep, msg, is_int) -> MAV_RESULT or None (accepted)."""
        self._table[command] = handler

    # ------------------------------------------------------------------ service
    def handle(self, ep: "MavEndpoint", msg) -> bool:
        kind = msg.get_type()
        if kind not in ("COMMAND_LONG", "COMMAND_INT"):
            return False
        cfg = self.fcu.cfg
        if msg.target_system not in (0, cfg.sysid) or msg.target_component not in (0, cfg.compid):
            return True
        is_int = kind == "COMMAND_INT"
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.command)
        params = self._params(msg, is_int)
        now = self.clock_s()
        prev = self._recent.get(key)
        confirmation = 0 if is_int else msg.confirmation
        if prev is not None and confirmation > 0 and prev[1] == params and now - prev[0] < DUPLICATE_WINDOW_S:
            self.duplicates += 1
            self._ack(ep, msg, prev[2])
            return True
        result = self._execute(ep, msg, is_int)
        self._recent[key] = (now, params, result)
        self._oldest_s = min(self._oldest_s, now)
        self._ack(ep, msg, result)
        return True

    def service(self, t_us: int) -> None:
        if not self._recent:               # (at every tick: nothing to forget, no clock read)
            return
        now = self.clock_s()
        if now - self._oldest_s <= DUPLICATE_WINDOW_S:     # nothing old enough yet
            return
        for k in [k for k, v in self._recent.items() if now - v[0] > DUPLICATE_WINDOW_S]:
            del self._recent[k]
        self._oldest_s = min((v[0] for v in self._recent.values()), default=math.inf)

    @staticmethod
    def _params(msg, is_int: bool) -> tuple:
        if is_int:
            return (msg.frame, msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        return (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)

    def _ack(self, ep, msg, result: int) -> None:
        ep.send(ep.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _execute(self, ep, msg, is_int: bool) -> int:
        handler = self._table.get(msg.command)
        if handler is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        try:
            result = handler(ep, msg, is_int)
            return mavlink.MAV_RESULT_ACCEPTED if result is None else result
        except CommandRefused as exc:
            self.fcu.statustext(str(exc), mavlink.MAV_SEVERITY_WARNING)
            log.info("vehicle %d: %s", self.fcu.cfg.sysid, exc)
            return mavlink.MAV_RESULT_DENIED
        except Unsupported as exc:
            log.info("vehicle %d: command %d: %s", self.fcu.cfg.sysid, msg.command, exc)
            return mavlink.MAV_RESULT_UNSUPPORTED
        except Exception:                         # a bug must not take the vehicle down
            log.exception("vehicle %d: command %d failed", self.fcu.cfg.sysid, msg.command)
            return mavlink.MAV_RESULT_FAILED

    # ------------------------------------------------------------------ commands
    def _arm_disarm(self, ep, msg, is_int):
        force = _f(msg.param2, 0.0) == FORCE_MAGIC
        nav = self.fcu.nav_inputs()
        if _f(msg.param1, 0.0) >= 0.5:
            self.fcu.commander.arm(nav, force=force)
        else:
            self.fcu.commander.disarm(force=force)

    def _takeoff(self, ep, msg, is_int):
        # param7 is the altitude AMSL, as PX4 reads it; NaN = MIS_TAKEOFF_ALT. MAVSDK talking to an
        # autopilot that is not PX4 sends ArduPilot's relative height instead: a value below the home
        # altitude cannot be an AMSL take-off target, so it is read as a height above home.
        alt = _f(msg.z if is_int else msg.param7)
        home_alt = self.fcu.cfg.home.alt_amsl_m
        if math.isnan(alt):
            height = math.nan
        elif alt >= home_alt or alt <= 0.0:
            height = alt - home_alt
        else:
            height = alt
        self.fcu.commander.takeoff(self.fcu.nav_inputs(), height)

    def _land(self, ep, msg, is_int):
        self.fcu.commander.land(self.fcu.nav_inputs())

    def _hold(self, ep, msg, is_int):
        self.fcu.commander.set_mode(FlightMode.HOLD, self.fcu.nav_inputs())

    def _rtl(self, ep, msg, is_int):
        self.fcu.commander.set_mode(FlightMode.RTL, self.fcu.nav_inputs())

    def _set_mode(self, ep, msg, is_int):
        base = int(_f(msg.param1, 0.0))
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            raise Unsupported("only custom modes (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) are supported")
        mode = FlightMode.from_custom(int(_f(msg.param2, 0.0)), int(_f(msg.param3, 0.0)))
        if mode is None:
            raise CommandRefused(f"Mode change denied: unknown mode {int(_f(msg.param2, 0))}/{int(_f(msg.param3, 0))}")
        self.fcu.commander.set_mode(mode, self.fcu.nav_inputs())

    def _set_standard_mode(self, ep, msg, is_int):
        mode = FlightMode.from_standard(int(_f(msg.param1, 0.0)))
        if mode is None:
            raise CommandRefused(f"Mode change denied: standard mode {int(_f(msg.param1, 0))} not available")
        self.fcu.commander.set_mode(mode, self.fcu.nav_inputs())

    def _set_message_interval(self, ep, msg, is_int):
        msg_id, interval_us = int(_f(msg.param1, -1)), int(_f(msg.param2, 0))
        if not self.fcu.streams_for(ep).set_interval(msg_id, interval_us):
            raise Unsupported(f"message {msg_id} cannot be streamed")

    def _get_message_interval(self, ep, msg, is_int):
        msg_id = int(_f(msg.param1, -1))
        interval = self.fcu.streams_for(ep).interval_us(msg_id)
        if interval is None:
            raise Unsupported(f"message {msg_id} cannot be streamed")
        ep.send(ep.mav.message_interval_encode(msg_id, interval))

    def _request_message(self, ep, msg, is_int):
        msg_id = int(_f(msg.param1, -1))
        if not self.fcu.send_requested(ep, msg_id, _f(msg.param2, 0.0)):
            raise Unsupported(f"message {msg_id} cannot be requested")

    def _request_capabilities(self, ep, msg, is_int):
        self.fcu.send_requested(ep, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0.0)

    def _request_protocol_version(self, ep, msg, is_int):
        self.fcu.send_requested(ep, mavlink.MAVLINK_MSG_ID_PROTOCOL_VERSION, 0.0)

    def _mission_start(self, ep, msg, is_int):
        first = int(_f(msg.param1, 0.0))
        self.fcu.commander.start_mission(self.fcu.nav_inputs(), first)

    def _set_mission_current(self, ep, msg, is_int):
        return self.fcu.missions.command_result(msg)

    def _reposition(self, ep, msg, is_int):
        h = self.fcu.cfg.home
        nav = self.fcu.nav_inputs()
        if is_int:
            if msg.frame not in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
                                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                raise Unsupported(f"reposition frame {msg.frame}")
            lat, lon, alt = msg.x * 1e-7, msg.y * 1e-7, _f(msg.z)            # 1e7 deg -> deg
            relative = msg.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        else:
            lat, lon, alt = _f(msg.param5), _f(msg.param6), _f(msg.param7)
            relative = False
        p_now = nav.p_ned_m
        if math.isnan(lat) or math.isnan(lon) or (is_int and msg.x == 0 and msg.y == 0):
            n, e = p_now[0], p_now[1]
        else:                       # home's NED, then the local frame (which may have moved: fcu.reframe)
            n, e, _ = self.fcu.local_from_home_ned(
                geodesy.geodetic_to_ned(lat, lon, h.alt_amsl_m, h.lat_deg, h.lon_deg, h.alt_amsl_m))
        d = p_now[2] if math.isnan(alt) else (-alt if relative else h.alt_amsl_m - alt) + self.fcu.frame.t_m[2]
        yaw = _f(msg.param4)
        self.fcu.commander.reposition(nav, (float(n), float(e), float(d)),
                                      math.radians(yaw) if not math.isnan(yaw) else math.nan)

    def _change_speed(self, ep, msg, is_int):
        speed = _f(msg.param2, -1.0)
        if speed > 0:
            self.fcu.set_cruise_speed(speed)

    def _inject_failure(self, ep, msg, is_int):
        """MAV_CMD_INJECT_FAILURE as PX4 and MAVSDK's failure plugin send it: the physical world breaks,
        so the command goes on to the simulator over the HIL link; the FCU must find out by itself."""
        if not self.fcu.params.get("SYS_FAILURE_EN"):
            raise CommandRefused("Failure injection denied: SYS_FAILURE_EN is 0")
        unit, kind, instance = int(_f(msg.param1, -1)), int(_f(msg.param2, -1)), int(_f(msg.param3, 0))
        if unit != mavlink.FAILURE_UNIT_SYSTEM_MOTOR:
            raise Unsupported(f"failure unit {unit}: only FAILURE_UNIT_SYSTEM_MOTOR can be injected")
        if kind not in (mavlink.FAILURE_TYPE_OK, mavlink.FAILURE_TYPE_OFF, mavlink.FAILURE_TYPE_STUCK):
            raise Unsupported(f"failure type {kind} for motors")
        if not 0 <= instance <= len(self.fcu.airframe.rotors):
            raise CommandRefused(f"Failure injection denied: no motor {instance}")
        sim = self.fcu.sim
        sim.send(sim.mav.command_long_encode(0, 0, mavlink.MAV_CMD_INJECT_FAILURE, 0, unit, kind, instance, 0, 0, 0, 0))
        self.fcu.statustext(f"Injected failure: motor {instance or 'all'} "
                            f"{ {0: 'ok', 1: 'off', 2: 'stuck'}[kind] }", mavlink.MAV_SEVERITY_WARNING)
