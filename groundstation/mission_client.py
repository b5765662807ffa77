"""The ground station's side of the MAVLink mission micro-service, for one vehicle.

Upload as the protocol has it (the GCS pushes, the vehicle pulls): MISSION_COUNT, then a
MISSION_ITEM_INT for every MISSION_REQUEST_INT (or MISSION_REQUEST) until the vehicle's
MISSION_ACK; MISSION_COUNT is sent again after `timeout_s` without a request, at most `tries`
times. Then MAV_CMD_MISSION_START (COMMAND_LONG, retried until its COMMAND_ACK, as MAVSDK does).
The client runs on the vehicle's clock (its telemetry's time_boot_ms), one `spin()` per
exchange, so a lockstep run does not read the wall clock. It also keeps what a GCS keeps of the
vehicle: its global position (GLOBAL_POSITION_INT), the items reached (MISSION_ITEM_REACHED),
the mission's current item and whether it is armed.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import development as mavlink

from autopilot.mission import DEG_SCALE, MissionItem
from common.errors import SflyError
from common.mavlink_io import MavEndpoint

log = logging.getLogger(__name__)


class MissionClientError(SflyError):
    """A mission the vehicle did not take."""


@dataclass
class VehicleView:
    t_s: float = 0.0
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    rel_alt_m: float = math.nan
    armed: bool = False
    current: int = -1


def waypoint_items(points_lat_lon_alt, acceptance_m: float = 0.3, hold_s: float = 0.0) -> list[MissionItem]:
    """NAV_WAYPOINT items (GLOBAL_RELATIVE_ALT_INT: heights above home) through (lat, lon, alt)
    points; the last one held for hold_s."""
    items = []
    n = len(points_lat_lon_alt)
    for k, (lat, lon, alt) in enumerate(points_lat_lon_alt):
        items.append(MissionItem(seq=k, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 command=mavlink.MAV_CMD_NAV_WAYPOINT, current=1 if k == 0 else 0, autocontinue=1,
                                 param1=hold_s if k == n - 1 else 0.0, param2=acceptance_m, param3=0.0,
                                 param4=math.nan, x=int(round(lat * DEG_SCALE)), y=int(round(lon * DEG_SCALE)),
                                 z=float(alt)))   # deg -> 1e7 deg
    return items


class MissionClient:
    def __init__(self, endpoint: MavEndpoint, target_sysid: int, *, timeout_s: float = 1.0, tries: int = 5,
                 on_message=None):
        self.ep, self.target = endpoint, target_sysid
        self.on_message = on_message   # every message from the vehicle, for a GCS that reads more than missions
        self.timeout_s, self.tries = timeout_s, tries
        self.view = VehicleView()
        self.reached: list[int] = []
        self.items: list[MissionItem] = []
        self.state = "idle"          # idle, uploading, uploaded, starting, started, failed
        self.error: str | None = None
        self._sent_s = -math.inf
        self._count_tries = 0
        self._start_tries = 0

    # ------------------------------------------------------------------ commands
    def upload(self, items: list[MissionItem]) -> None:
        self.items = list(items)
        self.state = "uploading"
        self._count_tries = 0
        self._send_count()

    def start(self) -> None:
        if self.state != "uploaded":
            raise MissionClientError(f"vehicle {self.target}: no mission uploaded to start ({self.state})")
        self.state = "starting"
        self._start_tries = 0
        self._send_start()

    @property
    def finished(self) -> bool:
        """The last item reached."""
        return bool(self.items) and (len(self.items) - 1) in self.reached

    # ------------------------------------------------------------------ the loop
    def spin(self) -> None:
        for msg in self.ep.receive():
            if msg.get_srcSystem() == self.target:
                self._on_message(msg)
                if self.on_message is not None:
                    self.on_message(msg)
        late = self.view.t_s - self._sent_s >= self.timeout_s
        if self.state == "uploading" and late:
            if self._count_tries >= self.tries:
                self._fail(f"vehicle {self.target}: no MISSION_REQUEST after {self.tries} MISSION_COUNTs")
            else:
                self._send_count()
        elif self.state == "starting" and late:
            if self._start_tries >= self.tries:
                self._fail(f"vehicle {self.target}: no COMMAND_ACK for MISSION_START after {self.tries} tries")
            else:
                self._send_start()

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        v = self.view
        if hasattr(msg, "time_boot_ms"):
            v.t_s = max(v.t_s, msg.time_boot_ms * 1e-3)
        if kind == "GLOBAL_POSITION_INT":
            v.lat_deg, v.lon_deg, v.rel_alt_m = msg.lat / DEG_SCALE, msg.lon / DEG_SCALE, msg.relative_alt * 1e-3  # mm -> m
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
            v.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "MISSION_CURRENT":
            v.current = msg.seq
        elif kind == "MISSION_ITEM_REACHED":
            if msg.seq not in self.reached:
                self.reached.append(msg.seq)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and self.state == "uploading":
            if getattr(msg, "mission_type", 0) != 0 or not 0 <= msg.seq < len(self.items):
                return
            it = self.items[msg.seq]
            self.ep.send(it.to_mission_item_int(self.ep.mav, self.target, mavlink.MAV_COMP_ID_AUTOPILOT1))
            self._sent_s = v.t_s
        elif kind == "MISSION_ACK" and self.state == "uploading" and getattr(msg, "mission_type", 0) == 0:
            if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                self.state = "uploaded"
            else:
                self._fail(f"vehicle {self.target} refused the mission (MAV_MISSION_RESULT {msg.type})")
        elif kind == "COMMAND_ACK" and self.state == "starting" and msg.command == mavlink.MAV_CMD_MISSION_START:
            if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                self.state = "started"
            elif msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
                self._fail(f"vehicle {self.target} refused MISSION_START (MAV_RESULT {msg.result})")

    def _send_count(self) -> None:
        self.ep.send(self.ep.mav.mission_count_encode(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, len(self.items), 0))
        self._sent_s = self.view.t_s
        self._count_tries += 1

    def _send_start(self) -> None:
        n = len(self.items)
        self.ep.send(self.ep.mav.command_long_encode(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1,
                                                     mavlink.MAV_CMD_MISSION_START, self._start_tries, 0, n - 1,
                                                     0, 0, 0, 0, 0))
        self._sent_s = self.view.t_s
        self._start_tries += 1

    def _fail(self, why: str) -> None:
        self.state = "failed"
        self.error = why
        log.error("%s", why)
