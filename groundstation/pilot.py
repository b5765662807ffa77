"""A scripted ground-station pilot: sends a scenario's plan as MAVLink commands.

It is an ordinary MAVLink peer on a vehicle link. Its clock is the vehicle's
`time_boot_ms` as telemetry reports it, so it runs on simulation time without
reading the wall clock. Commands are retransmitted until acknowledged, as
MAVSDK does (0.5 s, three tries). An arm the vehicle refuses (its pre-arm checks
not passed yet: a companion still starting, no position fix) is tried again
every 0.5 s for up to ARM_WAIT_S, as a pilot waits for the checks before
arming; the steps after it follow once it is armed.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import development as mavlink

from common.config import PlanStep
from common.mavlink_io import MavEndpoint

log = logging.getLogger(__name__)

RETRY_S = 0.5
TRIES = 3
ARM_WAIT_S = 30.0          # a refused arm is tried again for this long (simulation time)


@dataclass
class _Pending:
    step: PlanStep
    command: int
    sent_s: float
    tries: int
    first_s: float             # when the step was first sent
    refusals: int = 0


class ScriptedPilot:
    def __init__(self, endpoint: MavEndpoint, target_sysid: int, plan: tuple[PlanStep, ...],
                 home_alt_amsl_m: float, on_message: Callable[[object], None] | None = None):
        self.ep = endpoint
        self.target = target_sysid
        self.plan = sorted(plan, key=lambda s: s.t_s)
        self.home_alt_amsl_m = home_alt_amsl_m
        self.on_message = on_message
        self.t_s = 0.0
        self.results: list[tuple[float, str, int]] = []     # (time, command, MAV_RESULT)
        self.statustext: list[tuple[float, str]] = []
        self._next = 0
        self._pending: _Pending | None = None

    def spin(self) -> None:
        for msg in self.ep.receive():
            if msg.get_srcSystem() != self.target:
                continue
            kind = msg.get_type()
            if hasattr(msg, "time_boot_ms"):
                self.t_s = max(self.t_s, msg.time_boot_ms * 1e-3)
            if kind == "COMMAND_ACK" and self._pending and msg.command == self._pending.command:
                self._on_ack(self._pending, msg.result)
            elif kind == "STATUSTEXT":
                self.statustext.append((self.t_s, msg.text))
            if self.on_message is not None:
                self.on_message(msg)
        p = self._pending
        if p is not None and self.t_s - p.sent_s >= RETRY_S:
            if p.tries >= TRIES:
                log.warning("vehicle %d: no COMMAND_ACK for %s after %d tries", self.target, p.step.command, p.tries)
                self.results.append((self.t_s, p.step.command, -1))
                self._pending = None
            else:
                self._send(p.step, confirmation=p.tries)
        if self._pending is None and self._next < len(self.plan) and self.t_s >= self.plan[self._next].t_s:
            self._send(self.plan[self._next], confirmation=0)
            self._next += 1

    def _on_ack(self, p: _Pending, result: int) -> None:
        refused = result not in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS)
        if refused and p.step.command == "arm" and self.t_s - p.first_s < ARM_WAIT_S:
            if p.refusals == 0:
                log.info("vehicle %d refused arm (result %d): trying again every %.1f s for up to %.0f s",
                         self.target, result, RETRY_S, ARM_WAIT_S)
            p.refusals += 1
            p.sent_s, p.tries = self.t_s, 0          # a new command after RETRY_S, not a retransmission
            return
        self.results.append((self.t_s, p.step.command, result))
        if refused:
            extra = f" after {p.refusals + 1} tries over {self.t_s - p.first_s:.1f} s" if p.refusals else ""
            log.warning("vehicle %d refused %s (result %d)%s", self.target, p.step.command, result, extra)
        elif p.refusals:
            log.info("vehicle %d armed at t = %.1f s after %d refusals", self.target, self.t_s, p.refusals)
        self._pending = None

    @property
    def done(self) -> bool:
        return self._next >= len(self.plan) and self._pending is None

    def _send(self, step: PlanStep, confirmation: int) -> None:
        nan = math.nan
        m = self.ep.mav
        if step.command in ("arm", "disarm"):
            cmd, params = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if step.command == "arm" else 0.0, 0, 0, 0, 0, 0, 0)
        elif step.command == "takeoff":
            alt = nan if math.isnan(step.altitude_m) else self.home_alt_amsl_m + step.altitude_m   # param7 is AMSL
            cmd, params = mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, nan, nan, nan, alt)
        else:
            cmd, params = mavlink.MAV_CMD_NAV_LAND, (0, 0, 0, nan, nan, nan, nan)
        self.ep.send(m.command_long_encode(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, cmd, confirmation, *params))
        p = self._pending
        if p is None:
            self._pending = _Pending(step, cmd, self.t_s, 1, first_s=self.t_s)
        else:
            p.sent_s, p.tries = self.t_s, p.tries + 1
