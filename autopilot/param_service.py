"""The MAVLink parameter protocol of one vehicle (https://mavlink.io/en/services/parameter.html),
as PX4's mavlink_parameters.cpp speaks it, over the FCU's ParamStore.

- PARAM_REQUEST_LIST (target this sysid or 0, this compid or 0): every parameter as
  PARAM_VALUE with param_count and param_index, streamed on the requesting link from
  service() at a limited rate (a token bucket on the wall clock: `rate_hz` a second,
  bursts of at most `burst`; on a serial link at most a third of its bandwidth). A new
  REQUEST_LIST restarts that link's stream from index 0; other links are unaffected.
- PARAM_REQUEST_READ by name (param_index < 0) or by index: one PARAM_VALUE on the
  requesting link; an unknown name or index gets PARAM_ERROR MAV_PARAM_ERROR_DOES_NOT_EXIST
  and nothing else (PX4 stays silent; PARAM_ERROR is the newer standard).
- PARAM_SET: applied through ParamStore.set. Accepted or not, the value in force then goes
  out as PARAM_VALUE (declared type, its index, the count) on every link, as the spec and
  PX4 do, so every ground station stays in step. A refusal also sends PARAM_ERROR
  (MAV_PARAM_ERROR_DOES_NOT_EXIST / _VALUE_OUT_OF_RANGE) to the requester and is logged;
  peers without PARAM_ERROR (QGroundControl, MAVSDK) see from the echo that nothing changed.
  PARAM_SET "_HASH_CHECK" (QGroundControl's "I have your list cached") stops the stream on
  that link, as in PX4.

Values: param_value is a float field. REAL32 parameters travel as that float; INT32 ones
bytewise (the int32's four bytes read as a float32: MAVLink's PARAM_ENCODE_BYTEWISE, used
by PX4, MAVSDK and QGroundControl; AUTOPILOT_VERSION should advertise
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE). An incoming PARAM_SET is decoded by its
param_type: an integer type bytewise, REAL32 as a float; the store then converts to the
parameter's declared type (a float for an INT32 parameter must be integral, so pymavlink's
`param_set_send(name, 1)`, which says REAL32, still works).

param_id is 16 characters with a NUL only when shorter; pymavlink's encoder pads and its
decoder stops at the first NUL, so a 16-character name round-trips.
"""
from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from pymavlink.dialects.v20 import development as mavlink

from autopilot.params import REAL32, ParamError, ParamStore, ParamValueError, UnknownParamError

if TYPE_CHECKING:
    from common.mavlink_io import MavEndpoint

log = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 500.0          # PARAM_VALUE messages per second and link while streaming
DEFAULT_BURST = 10               # at most this many per service() call
SERIAL_SHARE = 0.3               # of a serial link's bytes per second, at most
PARAM_VALUE_FRAME_BYTES = 37     # MAVLink 2: 25-byte payload + 12 framing
HASH_CHECK = "_HASH_CHECK"

# wire type -> struct format of its bytes at the start of the float's 4 (mavlink_param_union_t)
_INT_FORMATS = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B3x",
    mavlink.MAV_PARAM_TYPE_INT8: "<b3x",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H2x",
    mavlink.MAV_PARAM_TYPE_INT16: "<h2x",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value, param_type: int) -> float:
    """The float to put in param_value for `value` of `param_type` (bytewise for integers)."""
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        return float(value)
    try:
        return struct.unpack("<f", struct.pack(fmt, int(value)))[0]
    except (struct.error, OverflowError, ValueError):
        raise ParamValueError(f"{value!r} does not fit MAV_PARAM_TYPE {param_type}") from None


def decode_param_value(raw: float, param_type: int) -> float | int:
    """The value carried in param_value according to param_type; ParamValueError for 64-bit types."""
    if param_type == REAL32:
        return raw
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        raise ParamValueError(f"param_type {param_type} does not fit in PARAM_SET (use REAL32 or INT32)")
    try:
        return struct.unpack(fmt, struct.pack("<f", raw))[0]
    except (OverflowError, struct.error):
        raise ParamValueError(f"param_value {raw!r} cannot be decoded as type {param_type}") from None


def error_name(code: int) -> str:
    e = mavlink.enums["MAV_PARAM_ERROR"].get(code)
    return e.name.removeprefix("MAV_PARAM_ERROR_") if e is not None else str(code)


@dataclass
class _Stream:
    ep: "MavEndpoint"
    next_index: int
    tokens: float
    last_s: float
    rate_hz: float
    started_s: float


class ParamService:
    """VehicleService for the parameter protocol of one vehicle (one sysid/compid).

    broadcast(build) sends build(mav) on every vehicle link, `mav` being that link's
    pymavlink MAVLink object (Fcu.broadcast has that signature); without it the service
    broadcasts to the links it has seen messages on (every message reaches handle())."""

    def __init__(self, store: ParamStore, sysid: int, compid: int,
                 clock_s: Callable[[], float] = time.monotonic, *,
                 broadcast: Callable[[Callable[[mavlink.MAVLink], object]], None] | None = None,
                 rate_hz: float = DEFAULT_RATE_HZ, burst: int = DEFAULT_BURST):
        if rate_hz <= 0 or burst < 1:
            raise ParamError(f"parameter stream rate {rate_hz} /s and burst {burst} must be positive")
        self.store = store
        self.sysid = sysid
        self.compid = compid
        self.clock_s = clock_s
        self.broadcast = broadcast
        self.rate_hz = float(rate_hz)
        self.burst = int(burst)
        self._streams: dict[int, _Stream] = {}          # id(ep) -> stream in progress
        self._links: dict[int, "MavEndpoint"] = {}      # links seen, for the fallback broadcast
        self.refused = 0                                # PARAM_SETs refused (for stats)
        self.last_stream_s: float | None = None         # wall time of the last complete list

    # ------------------------------------------------------------------ VehicleService
    def handle(self, ep: "MavEndpoint", msg) -> bool:
        self._links.setdefault(id(ep), ep)
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            return False
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, self.compid):
            return False
        if kind == "PARAM_REQUEST_LIST":
            self._start_stream(ep)
        elif kind == "PARAM_REQUEST_READ":
            self._on_read(ep, msg)
        else:
            self._on_set(ep, msg)
        return True

    def service(self, t_us: int) -> None:
        if not self._streams:
            return
        now = self.clock_s()
        n_params = len(self.store)
        for key, st in list(self._streams.items()):
            st.tokens = min(float(self.burst), st.tokens + max(0.0, now - st.last_s) * st.rate_hz)
            st.last_s = now
            while st.tokens >= 1.0 and st.next_index < n_params:
                st.ep.send(self._value_msg(st.ep.mav, st.next_index))
                st.next_index += 1
                st.tokens -= 1.0
            if st.next_index >= n_params:
                del self._streams[key]
                self.last_stream_s = now - st.started_s
                log.debug("vehicle %d: sent %d parameters on %s in %.3f s",
                          self.sysid, n_params, st.ep.link.url, self.last_stream_s)

    @property
    def streaming(self) -> bool:
        return bool(self._streams)

    # ------------------------------------------------------------------ requests
    def _start_stream(self, ep: "MavEndpoint") -> None:
        now = self.clock_s()
        rate = self.rate_hz
        baud = getattr(ep.link, "baud", None)
        if baud:
            rate = min(rate, max(1.0, SERIAL_SHARE * baud / 10 / PARAM_VALUE_FRAME_BYTES))
        self._streams[id(ep)] = _Stream(ep, 0, float(self.burst), now, rate, now)

    def _on_read(self, ep: "MavEndpoint", msg) -> None:
        store = self.store
        if msg.param_index >= 0:
            if msg.param_index < len(store):
                ep.send(self._value_msg(ep.mav, msg.param_index))
            else:
                self._error(ep, msg, "", msg.param_index, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            return
        name = msg.param_id
        if name in store:
            ep.send(self._value_msg(ep.mav, store.index_of(name)))
        else:
            self._error(ep, msg, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)

    def _on_set(self, ep: "MavEndpoint", msg) -> None:
        name = msg.param_id
        if name == HASH_CHECK:
            self._streams.pop(id(ep), None)
            return
        store = self.store
        try:
            d = store.definition(name)
            value = decode_param_value(msg.param_value, msg.param_type)
            store.set(name, value)
        except ParamError as exc:
            self.refused += 1
            code = (mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST if isinstance(exc, UnknownParamError)
                    else mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            log.warning("vehicle %d: PARAM_SET %s = %s (type %d) from %d/%d refused: %s", self.sysid,
                        name, _requested(msg), msg.param_type, msg.get_srcSystem(), msg.get_srcComponent(), exc)
            self._error(ep, msg, name, -1, code)
            if code == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST:
                return
        else:
            log.info("vehicle %d: %s = %s (from %d/%d)", self.sysid, name, store.get(name),
                     msg.get_srcSystem(), msg.get_srcComponent())
        index = store.index_of(d.name)
        self._send_everywhere(ep, lambda mav: self._value_msg(mav, index))

    # ------------------------------------------------------------------ messages
    def _value_msg(self, mav: mavlink.MAVLink, index: int):
        d = self.store.by_index(index)
        raw = encode_param_value(self.store.get(d.name), d.type)
        return mav.param_value_encode(d.name.encode("ascii"), raw, d.type, len(self.store), index)

    def _error(self, ep: "MavEndpoint", req, name: str, index: int, code: int) -> None:
        ep.send(ep.mav.param_error_encode(req.get_srcSystem(), req.get_srcComponent(),
                                          name.encode("ascii", "replace")[:16], index, code))

    def _send_everywhere(self, origin: "MavEndpoint", build: Callable[[mavlink.MAVLink], object]) -> None:
        if self.broadcast is not None:
            self.broadcast(build)
            return
        self._links.setdefault(id(origin), origin)
        for ep in self._links.values():
            ep.send(build(ep.mav))


def _requested(msg) -> str:
    """The PARAM_SET value as the peer meant it, for the log."""
    try:
        v = decode_param_value(msg.param_value, msg.param_type)
    except ParamError:
        return repr(msg.param_value)
    return f"{v:g}" if isinstance(v, float) and math.isfinite(v) else str(v)
