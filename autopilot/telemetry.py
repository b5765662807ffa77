"""Telemetry streams on a vehicle link, scheduled on simulation time (PX4-like default rates)."""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable

from common.clock import Every

if TYPE_CHECKING:
    from autopilot.fcu import Fcu
    from common.mavlink_io import MavEndpoint

# message name -> default rate in Hz (PX4 "normal" GCS stream set, approximately)
DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 20.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 5.0,
    "HOME_POSITION": 0.5,
    "HIGHRES_IMU": 50.0,
    "BATTERY_STATUS": 0.5,
    "POSITION_TARGET_LOCAL_NED": 10.0,
}


class LinkStreams:
    """The streams of one vehicle link: each message on its own integer-µs schedule."""

    def __init__(self, endpoint: "MavEndpoint", builders: dict[str, Callable[[], object]],
                 rates_hz: dict[str, float] | None = None):
        self.endpoint = endpoint
        self._builders = builders
        self._sched = {name: Every(rate) for name, rate in (rates_hz or DEFAULT_RATES_HZ).items()}

    def service(self, t_us: int) -> None:
        for name, every in self._sched.items():
            if every.due(t_us):
                msg = self._builders[name]()
                if msg is not None:
                    self.endpoint.send(msg)
