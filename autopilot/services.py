"""The HLP's MAVLink micro-services share one small interface, so the FCU node
dispatches every vehicle-link message to each service in turn.

Protocol timeouts (mission transfer, retransmissions) concern a peer that lives on
the wall clock (a GCS), so services take a `clock_s` callable for them: the FCU
passes `time.monotonic`, tests may pass a fake. Flight logic never uses it.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from common.mavlink_io import MavEndpoint


class VehicleService(Protocol):
    def handle(self, ep: "MavEndpoint", msg) -> bool:
        """Handle one message that arrived on vehicle link `ep`; True when it was this service's."""
        ...

    def service(self, t_us: int) -> None:
        """Periodic work (timeouts, streaming), called after every HIL exchange with simulation time."""
        ...
