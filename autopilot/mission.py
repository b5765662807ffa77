"""The MAVLink mission protocol on the vehicle links: plans (missions), geofences and
rally points uploaded, downloaded and cleared by a GCS, the current mission item,
MISSION_CURRENT and MISSION_ITEM_REACHED. https://mavlink.io/en/services/mission.html

What this follows, and where it departs (PX4 = src/modules/mavlink/mavlink_mission.cpp,
ArduPilot = libraries/GCS_MAVLink/MissionItemProtocol.cpp):

* One transfer at a time per service. A second peer (another link, sysid or compid)
  that starts an upload, a download, a partial write or a clear while a transfer is
  running gets MISSION_ACK MAV_MISSION_DENIED (ArduPilot; PX4 answers MAV_MISSION_ERROR).
  The partner itself may restart at any time: a new MISSION_COUNT / MISSION_REQUEST_LIST
  from it abandons the running transfer (ArduPilot). A download whose items have all been
  sent counts as finished even if its final MISSION_ACK was lost (PX4).
* Upload: the vehicle pulls items with MISSION_REQUEST_INT. It re-requests after
  ITEM_TIMEOUT_S without the item, at most MAX_RETRIES times, then cancels: MISSION_ACK
  MAV_MISSION_OPERATION_CANCELLED to the partner (ArduPilot does this on its upload
  timeout) and STATUSTEXT "Operation timeout" (PX4), back to idle, the stored plan
  untouched. An item out of sequence is dropped and the expected one re-requested
  (spec), within the same retry budget; an item whose seq is outside the announced range,
  or a sixth wrong one in a row, is MAV_MISSION_INVALID_SEQUENCE.
  The new list replaces the old one only when complete and valid (spec: "fully uploaded
  and accepted before the old mission is replaced"); any error leaves it as it was.
  A peer that answers with legacy MISSION_ITEM is then asked with MISSION_REQUEST; a
  MISSION_ACK MAV_MISSION_UNSUPPORTED to our request toggles between the two once (PX4).
  If the final MISSION_ACK was lost and the partner repeats the last item, the ACK is
  repeated (PX4).
* Download: MISSION_COUNT carries the opaque id; items are answered in any order while
  the seq is in range, also to a request outside a download (ArduPilot; PX4 insists on
  seq or seq-1 and ignores strays); a seq out of range is MAV_MISSION_INVALID_SEQUENCE.
  An empty plan is answered with MISSION_COUNT 0 and no transfer. MISSION_REQUEST_INT is
  answered with MISSION_ITEM_INT and the deprecated MISSION_REQUEST with MISSION_ITEM, as
  PX4 does (the current spec text says MISSION_ITEM_INT to both; `int_reply_to_legacy=True`
  gives that). The vehicle does not retransmit during a download (the GCS drives it); it
  forgets the download after DEFAULT_TIMEOUT_S * (MAX_RETRIES + 1) without a request,
  i.e. longer than a GCS keeps retrying with the spec's figures.
* Partial write (MISSION_WRITE_PARTIAL_LIST, start..end): ArduPilot's rules (PX4 no
  longer handles the message): start must be <= the current count, end >= start; the
  items start..end replace the old ones, extending the list if end >= count. Partial
  download (MISSION_REQUEST_PARTIAL_LIST) is not standardised and not supported
  (MAV_MISSION_UNSUPPORTED), as in ArduPilot.
* Opaque ids: a CRC32 per plan type over (frame, command, autocontinue, param1..4, x, y, z)
  of every item in seq order, the algorithm of MAVLink FTP (NuttX crc32part, no
  pre/post inversion): the development dialect's MISSION_CHECKSUM definition. PX4 hashes
  the same fields with the same CRC for MISSION_ACK/MISSION_COUNT.opaque_id and
  MISSION_CURRENT's mission_id/fence_id/rally_points_id (a GCS only compares ids for
  equality, so bit-identity with PX4 does not matter). 0 means empty. An identical re-upload keeps the id
  and, as in PX4, counts as no change (the current item stays, on_change is not called).
  pymavlink 2.4.50's bundled XML does not define those extension fields (nor does its
  generated code), so MISSION_ACK, MISSION_COUNT and MISSION_CURRENT are sent
  by the subclasses below, which append them on the wire exactly as common.xml (mavlink
  PR #2012) places them; `opaque_id_of()` / `mission_ids_of()` read them back.
* Frames: global items are stored with the _INT frame variant (GLOBAL_INT,
  GLOBAL_RELATIVE_ALT_INT) whichever variant arrived, and sent with the variant that fits
  the message (PX4 does the same). In MISSION_ITEM_INT (and MissionItem) x, y are
  degrees * 1e7 for every global frame, metres * 1e4 for MAV_FRAME_LOCAL_NED, the raw
  integer for MAV_FRAME_MISSION; MISSION_ITEM carries them unscaled as floats. Terrain
  frames and everything else: MAV_MISSION_UNSUPPORTED_FRAME.

Timeouts run on `clock_s` (wall clock by default, the peer is a GCS); see services.py.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import struct
import time
import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterable

from pymavlink.dialects.v20 import development as mavlink

if TYPE_CHECKING:
    from common.mavlink_io import MavEndpoint

log = logging.getLogger(__name__)

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
FENCE = mavlink.MAV_MISSION_TYPE_FENCE
RALLY = mavlink.MAV_MISSION_TYPE_RALLY
ALL = mavlink.MAV_MISSION_TYPE_ALL
TYPES = (MISSION, FENCE, RALLY)
TYPE_NAMES = {MISSION: "mission", FENCE: "geofence", RALLY: "rally"}

# --- protocol figures ---------------------------------------------------------------
# mavlink.io/en/services/mission.html, "Timeouts and Retries": "Timeout (default):
# 1500 ms, Timeout (mission items): 250 ms, Retries (max): 5". PX4 re-requests an item
# after 250 ms too (MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT = 250000 us, mavlink_mission.h)
# but only gives up after 5 s of silence (MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT);
# ArduPilot re-requests after 1 s. Here: the spec's figures, so an upload whose peer has
# gone is cancelled (MAX_RETRIES + 1) * ITEM_TIMEOUT_S = 1.5 s after the last request
# that was answered.
ITEM_TIMEOUT_S = 0.25
DEFAULT_TIMEOUT_S = 1.5
MAX_RETRIES = 5
MAX_ITEMS_DEFAULT = 500

UINT16_MAX = 0xFFFF
INT32_MAX = 0x7FFFFFFF
MISSION_MODE_UNKNOWN, MISSION_MODE_ACTIVE, MISSION_MODE_SUSPENDED = 0, 1, 2   # MISSION_CURRENT.mission_mode

F = mavlink
GLOBAL_INT_FRAMES = frozenset({F.MAV_FRAME_GLOBAL_INT, F.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
GLOBAL_FLOAT_FRAMES = frozenset({F.MAV_FRAME_GLOBAL, F.MAV_FRAME_GLOBAL_RELATIVE_ALT})
GLOBAL_FRAMES = GLOBAL_INT_FRAMES | GLOBAL_FLOAT_FRAMES
RELATIVE_ALT_FRAMES = frozenset({F.MAV_FRAME_GLOBAL_RELATIVE_ALT, F.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
LOCAL_FRAMES = frozenset({F.MAV_FRAME_LOCAL_NED})
POSITION_FRAMES = GLOBAL_FRAMES | LOCAL_FRAMES
SUPPORTED_FRAMES = POSITION_FRAMES | {F.MAV_FRAME_MISSION}
_TO_INT_FRAME = {F.MAV_FRAME_GLOBAL: F.MAV_FRAME_GLOBAL_INT,
                 F.MAV_FRAME_GLOBAL_RELATIVE_ALT: F.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
_TO_FLOAT_FRAME = {v: k for k, v in _TO_INT_FRAME.items()}
LOCAL_SCALE = 1e4            # MISSION_ITEM_INT local x, y: metres * 1e4
DEG_SCALE = 1e7              # MISSION_ITEM_INT global x, y: degrees * 1e7

# the NAV commands the mission runner flies (mission_runner.py); other NAV_* are refused
FLOWN_NAV = frozenset({F.MAV_CMD_NAV_WAYPOINT, F.MAV_CMD_NAV_LOITER_UNLIM, F.MAV_CMD_NAV_LOITER_TIME,
                       F.MAV_CMD_NAV_RETURN_TO_LAUNCH, F.MAV_CMD_NAV_LAND, F.MAV_CMD_NAV_TAKEOFF})
NAV_NEEDS_POSITION = frozenset({F.MAV_CMD_NAV_WAYPOINT, F.MAV_CMD_NAV_LOITER_UNLIM, F.MAV_CMD_NAV_LOITER_TIME,
                                F.MAV_CMD_NAV_TAKEOFF})
FENCE_POLYGON = frozenset({F.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, F.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION})
FENCE_CIRCLE = frozenset({F.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, F.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION})
FENCE_COMMANDS = FENCE_POLYGON | FENCE_CIRCLE | {F.MAV_CMD_NAV_FENCE_RETURN_POINT}
RALLY_COMMANDS = frozenset({F.MAV_CMD_NAV_RALLY_POINT})

_MAV_CMD = mavlink.enums["MAV_CMD"]
_PLANNER_COMPIDS = (0, mavlink.MAV_COMP_ID_MISSIONPLANNER)


def command_name(command: int) -> str | None:
    """MAV_CMD_* name of a command id, None if the dialect does not know it."""
    entry = _MAV_CMD.get(command)
    if entry is None or entry.name.endswith("ENUM_END"):
        return None
    return entry.name


def _f32(v: float) -> float:
    """The value a float32 field carries (so items compare equal after a round trip)."""
    try:
        return struct.unpack("<f", struct.pack("<f", float(v)))[0]
    except OverflowError:
        return math.copysign(math.inf, v)


# --------------------------------------------------------------------------- items

@dataclass(frozen=True, eq=False)
class MissionItem:
    """One plan item as MISSION_ITEM_INT carries it. x, y: degrees * 1e7 (global frames),
    metres * 1e4 (MAV_FRAME_LOCAL_NED) or the raw param5/6 integer (MAV_FRAME_MISSION);
    INT32_MAX means "not given". Floats are held at float32 precision and equality is
    equality on the wire (NaN equals NaN)."""
    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION

    def __post_init__(self) -> None:
        for name in ("param1", "param2", "param3", "param4", "z"):
            object.__setattr__(self, name, _f32(getattr(self, name)))
        for name in ("seq", "frame", "command", "current", "autocontinue", "x", "y", "mission_type"):
            object.__setattr__(self, name, int(getattr(self, name)))

    # --- construction / encoding ---------------------------------------------------
    @classmethod
    def from_message(cls, msg) -> "MissionItem":
        """From MISSION_ITEM_INT, or from the deprecated MISSION_ITEM (float x, y: degrees
        or metres). Global frames are normalised to their _INT variant."""
        frame = int(msg.frame)
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            if frame in GLOBAL_FRAMES:
                scale = DEG_SCALE
            elif frame in LOCAL_FRAMES:
                scale = LOCAL_SCALE
            else:
                scale = 1.0
            x, y = _scaled_int(x, scale), _scaled_int(y, scale)
        frame = _TO_INT_FRAME.get(frame, frame)
        return cls(seq=msg.seq, frame=frame, command=msg.command, current=msg.current,
                   autocontinue=msg.autocontinue, param1=msg.param1, param2=msg.param2,
                   param3=msg.param3, param4=msg.param4, x=int(x), y=int(y), z=msg.z,
                   mission_type=getattr(msg, "mission_type", MISSION) or MISSION)

    def to_mission_item_int(self, mav, target_system: int, target_component: int,
                            current: int | None = None):
        return mav.mission_item_int_encode(
            target_system, target_component, self.seq, self.frame, self.command,
            self.current if current is None else current, self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, self.x, self.y, self.z, self.mission_type)

    def to_mission_item(self, mav, target_system: int, target_component: int,
                        current: int | None = None):
        """The deprecated float MISSION_ITEM (float32 latitude: ~0.5 m resolution)."""
        if self.frame in GLOBAL_FRAMES:
            scale = 1.0 / DEG_SCALE
        elif self.frame in LOCAL_FRAMES:
            scale = 1.0 / LOCAL_SCALE
        else:
            scale = 1.0
        x = math.nan if self.x == INT32_MAX else self.x * scale
        y = math.nan if self.y == INT32_MAX else self.y * scale
        return mav.mission_item_encode(
            target_system, target_component, self.seq, _TO_FLOAT_FRAME.get(self.frame, self.frame),
            self.command, self.current if current is None else current, self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, x, y, self.z, self.mission_type)

    def replace(self, **changes) -> "MissionItem":
        return dataclasses.replace(self, **changes)

    # --- views ---------------------------------------------------------------------
    @property
    def is_global(self) -> bool:
        return self.frame in GLOBAL_FRAMES

    @property
    def is_local(self) -> bool:
        return self.frame in LOCAL_FRAMES

    @property
    def has_xy(self) -> bool:
        """True when x, y name a place (global: not 0/0 and not INT32_MAX)."""
        if self.frame in LOCAL_FRAMES:
            return self.x != INT32_MAX and self.y != INT32_MAX
        if self.frame in GLOBAL_FRAMES:
            return INT32_MAX not in (self.x, self.y) and (self.x, self.y) != (0, 0)
        return False

    @property
    def lat_deg(self) -> float:
        return self.x / DEG_SCALE

    @property
    def lon_deg(self) -> float:
        return self.y / DEG_SCALE

    def checksum_bytes(self) -> bytes:
        """The fields MISSION_CHECKSUM covers, packed as PX4's CrcMissionItem_t."""
        return _CRC_ITEM.pack(self.frame, self.command, self.autocontinue, self.param1, self.param2,
                              self.param3, self.param4, self.x, self.y, self.z)

    def _key(self) -> tuple:
        return (self.seq, self.current, self.mission_type, self.checksum_bytes())

    def __eq__(self, other) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        name = (command_name(self.command) or str(self.command)).removeprefix("MAV_CMD_")
        return (f"MissionItem({self.seq}, {name}, frame={self.frame}, x={self.x}, y={self.y}, z={self.z:g}, "
                f"p=({self.param1:g}, {self.param2:g}, {self.param3:g}, {self.param4:g}), "
                f"type={self.mission_type}{', current' if self.current else ''})")


_CRC_ITEM = struct.Struct("<BHBffffiif")


def _scaled_int(v: float, scale: float) -> int:
    if not math.isfinite(v):
        return INT32_MAX
    return max(-INT32_MAX - 1, min(INT32_MAX, int(round(v * scale))))


def plan_checksum(items: Iterable[MissionItem]) -> int:
    """CRC32 of a plan as MISSION_CHECKSUM defines it (MAVLink FTP's crc32, i.e. NuttX
    crc32part from 0 without inversion: zlib's CRC with the inversions undone)."""
    crc = 0
    for item in items:
        crc = zlib.crc32(item.checksum_bytes(), crc ^ 0xFFFFFFFF) ^ 0xFFFFFFFF
    return crc


def check_item(item: MissionItem) -> int:
    """MAV_MISSION_RESULT for one item of its plan type (MAV_MISSION_ACCEPTED if it is fine)."""
    cmd, frame, t = item.command, item.frame, item.mission_type
    if t == MISSION:
        if cmd in FENCE_COMMANDS or cmd in RALLY_COMMANDS:
            return mavlink.MAV_MISSION_UNSUPPORTED
        name = command_name(cmd)
        if name is None:
            return mavlink.MAV_MISSION_UNSUPPORTED
        if cmd in FLOWN_NAV:
            allowed = POSITION_FRAMES if cmd in NAV_NEEDS_POSITION else SUPPORTED_FRAMES
            if frame not in allowed:
                return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
            if cmd in NAV_NEEDS_POSITION and cmd != F.MAV_CMD_NAV_TAKEOFF and not item.has_xy:
                return mavlink.MAV_MISSION_INVALID_PARAM5_X
            if cmd in (F.MAV_CMD_NAV_WAYPOINT, F.MAV_CMD_NAV_LOITER_TIME) and not item.param1 >= 0.0:
                return mavlink.MAV_MISSION_INVALID_PARAM1          # hold / loiter time
            if cmd == F.MAV_CMD_NAV_WAYPOINT and not item.param2 >= 0.0:
                return mavlink.MAV_MISSION_INVALID_PARAM2          # acceptance radius
        elif name.startswith("MAV_CMD_NAV_"):
            return mavlink.MAV_MISSION_UNSUPPORTED                 # a NAV item we cannot fly
        elif frame not in SUPPORTED_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    elif t == FENCE:
        if cmd not in FENCE_COMMANDS:
            return mavlink.MAV_MISSION_UNSUPPORTED
        if frame not in GLOBAL_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        if cmd in FENCE_POLYGON and not (item.param1 >= 3 and item.param1 == int(item.param1)):
            return mavlink.MAV_MISSION_INVALID_PARAM1              # vertex count, >= 3
        if cmd in FENCE_CIRCLE and not item.param1 > 0.0:
            return mavlink.MAV_MISSION_INVALID_PARAM1              # radius
    elif t == RALLY:
        if cmd not in RALLY_COMMANDS:
            return mavlink.MAV_MISSION_UNSUPPORTED
        if frame not in GLOBAL_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    else:
        return mavlink.MAV_MISSION_INVALID
    if frame in GLOBAL_FRAMES and item.has_xy:
        if abs(item.x) > 90 * DEG_SCALE:
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
        if abs(item.y) > 180 * DEG_SCALE:
            return mavlink.MAV_MISSION_INVALID_PARAM6_Y
    return mavlink.MAV_MISSION_ACCEPTED


def check_plan(mission_type: int, items: list[MissionItem]) -> int:
    """Whole-list rules: a fence polygon is a run of exactly param1 vertices of one kind."""
    if mission_type != FENCE:
        return mavlink.MAV_MISSION_ACCEPTED
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in FENCE_POLYGON:
            n = int(it.param1)
            run = items[i:i + n]
            if len(run) != n or any(v.command != it.command or int(v.param1) != n for v in run):
                return mavlink.MAV_MISSION_INVALID_PARAM1
            i += n
        else:
            i += 1
    return mavlink.MAV_MISSION_ACCEPTED


# --------------------------------------------------------------------------- store

class MissionStore:
    """The vehicle's three plans, the current mission item and their opaque ids.

    on_change(mission_type) runs after a plan's content changed (upload, partial write,
    clear); on_current(seq) after a GCS moved the current mission item (set_current).
    Progress reported by the runner (MissionService.current_changed) calls neither."""

    def __init__(self, on_change: Callable[[int], None] | None = None,
                 on_current: Callable[[int], None] | None = None) -> None:
        self._items: dict[int, tuple[MissionItem, ...]] = {t: () for t in TYPES}
        self._ids: dict[int, int] = {t: 0 for t in TYPES}
        self.current = 0
        self.on_change = on_change
        self.on_current = on_current

    def items(self, mission_type: int = MISSION) -> tuple[MissionItem, ...]:
        return self._items[mission_type]

    def count(self, mission_type: int = MISSION) -> int:
        return len(self._items[mission_type])

    def opaque_id(self, mission_type: int = MISSION) -> int:
        return self._ids[mission_type]

    def replace(self, mission_type: int, items: Iterable[MissionItem], current: int | None = None) -> bool:
        """Store a whole plan (items renumbered 0.., given this type). Returns True if the
        content changed; an identical plan keeps its id and the current item (PX4)."""
        new = tuple(it.replace(seq=i, mission_type=mission_type, current=0) for i, it in enumerate(items))
        new_id = plan_checksum(new) if new else 0
        if new and new_id == 0:
            new_id = 1                                   # 0 is reserved for "no plan"
        if new_id == self._ids[mission_type] and len(new) == len(self._items[mission_type]):
            return False
        self._items[mission_type] = new
        self._ids[mission_type] = new_id
        if mission_type == MISSION:
            self.current = current if current is not None and 0 <= current < len(new) else 0
        if self.on_change is not None:
            self.on_change(mission_type)
        return True

    def clear(self, mission_type: int) -> None:
        for t in (TYPES if mission_type == ALL else (mission_type,)):
            self.replace(t, ())

    def set_current(self, seq: int, *, notify: bool = True) -> bool:
        if not 0 <= seq < len(self._items[MISSION]):
            return False
        self.current = seq
        if notify and self.on_current is not None:
            self.on_current(seq)
        return True


# --------------------------------------------------------------------------- wire extensions
# MISSION_ACK.opaque_id, MISSION_COUNT.opaque_id (uint32 after mission_type) and
# MISSION_CURRENT.mission_id/fence_id/rally_points_id (uint32 after mission_mode) are
# MAVLink 2 extensions missing from pymavlink 2.4.50's XML. Extensions do not enter
# CRC_EXTRA, so these subclasses are wire-compatible with every receiver.

class MissionAckExt(mavlink.MAVLink_mission_ack_message):
    _ext = struct.Struct("<BBBBI")

    def __init__(self, target_system: int, target_component: int, type: int, mission_type: int = 0,
                 opaque_id: int = 0):
        super().__init__(target_system, target_component, type, mission_type)
        self.opaque_id = opaque_id

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        if force_mavlink1:
            return super().pack(mav, force_mavlink1)
        return self._pack(mav, self.crc_extra, self._ext.pack(
            self.target_system, self.target_component, self.type, self.mission_type, self.opaque_id))


class MissionCountExt(mavlink.MAVLink_mission_count_message):
    _ext = struct.Struct("<HBBBI")

    def __init__(self, target_system: int, target_component: int, count: int, mission_type: int = 0,
                 opaque_id: int = 0):
        super().__init__(target_system, target_component, count, mission_type)
        self.opaque_id = opaque_id

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        if force_mavlink1:
            return super().pack(mav, force_mavlink1)
        return self._pack(mav, self.crc_extra, self._ext.pack(
            self.count, self.target_system, self.target_component, self.mission_type, self.opaque_id))


class MissionCurrentExt(mavlink.MAVLink_mission_current_message):
    _ext = struct.Struct("<HHBBIII")

    def __init__(self, seq: int, total: int = 0, mission_state: int = 0, mission_mode: int = 0,
                 mission_id: int = 0, fence_id: int = 0, rally_points_id: int = 0):
        super().__init__(seq, total, mission_state, mission_mode)
        self.mission_id, self.fence_id, self.rally_points_id = mission_id, fence_id, rally_points_id

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        if force_mavlink1:
            return super().pack(mav, force_mavlink1)
        return self._pack(mav, self.crc_extra, self._ext.pack(
            self.seq, self.total, self.mission_state, self.mission_mode,
            self.mission_id, self.fence_id, self.rally_points_id))


def _payload(msg) -> bytes:
    """The message's payload as received, zero-extended (MAVLink 2 trims trailing zeros).
    (pymavlink's get_payload() is offset by four header bytes for MAVLink 2 frames.)"""
    buf = bytes(msg.get_msgbuf())
    start = 10 if buf[0] == mavlink.PROTOCOL_MARKER_V2 else 6
    return buf[start:start + buf[1]] + bytes(32)


def opaque_id_of(msg) -> int:
    """opaque_id of a received MISSION_ACK or MISSION_COUNT (0 if the sender has none)."""
    off = {"MISSION_ACK": 4, "MISSION_COUNT": 5}[msg.get_type()]
    return struct.unpack_from("<I", _payload(msg), off)[0]


def mission_ids_of(msg) -> tuple[int, int, int]:
    """(mission_id, fence_id, rally_points_id) of a received MISSION_CURRENT."""
    return struct.unpack_from("<III", _payload(msg), 6)


# --------------------------------------------------------------------------- service

Peer = tuple  # (endpoint, sysid, compid)


@dataclass
class _Transfer:
    kind: str                       # "upload" | "download"
    peer: Peer
    mission_type: int
    count: int = 0                  # download: items on offer; upload: announced count
    start: int = 0                  # upload: first seq requested (partial write: start_index)
    end: int = -1                   # upload: last seq requested
    expected: int = 0               # upload: next seq wanted
    received: list = dataclasses.field(default_factory=list)
    partial: bool = False
    int_mode: bool = True           # upload: request with MISSION_REQUEST_INT
    toggled: bool = False           # upload: int/float mode switched once after MAV_MISSION_UNSUPPORTED
    retries: int = 0
    last_sent_s: float = 0.0
    last_recv_s: float = 0.0
    sent: set = dataclasses.field(default_factory=set)   # download: seqs answered


class MissionService:
    """VehicleService for the mission protocol on any number of vehicle links.

    broadcast(build) sends build(ep.mav) on every vehicle link; the FCU passes
    `lambda build: [ep.send(build(ep.mav)) for ep in fcu.links]`. Without it the service
    broadcasts on the links it has heard mission traffic on."""

    def __init__(self, store: MissionStore, sysid: int, compid: int,
                 clock_s: Callable[[], float] = time.monotonic, max_items: int = MAX_ITEMS_DEFAULT, *,
                 broadcast: Callable[[Callable[[object], object]], None] | None = None,
                 item_timeout_s: float = ITEM_TIMEOUT_S, default_timeout_s: float = DEFAULT_TIMEOUT_S,
                 max_retries: int = MAX_RETRIES, int_reply_to_legacy: bool = False) -> None:
        self.store = store
        self.sysid = sysid
        self.compid = compid
        self.clock_s = clock_s
        self.max_items = max_items
        self.item_timeout_s = item_timeout_s
        self.default_timeout_s = default_timeout_s
        self.max_retries = max_retries
        self.int_reply_to_legacy = int_reply_to_legacy
        self._broadcast = broadcast
        self._links: list = []
        self._transfer: _Transfer | None = None
        self._last_upload: tuple | None = None    # (peer, mission_type, last seq, opaque_id)
        self._active = False
        self._finished = False
        self._reached = -1
        self.timeouts = 0                          # uploads cancelled for silence (diagnostics)
        self._handlers = {
            "MISSION_COUNT": self._on_count,
            "MISSION_WRITE_PARTIAL_LIST": self._on_write_partial,
            "MISSION_ITEM_INT": lambda ep, m: self._on_item(ep, m, True),
            "MISSION_ITEM": lambda ep, m: self._on_item(ep, m, False),
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_PARTIAL_LIST": self._on_request_partial,
            "MISSION_REQUEST_INT": lambda ep, m: self._on_request(ep, m, True),
            "MISSION_REQUEST": lambda ep, m: self._on_request(ep, m, False),
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear,
            "MISSION_SET_CURRENT": self._on_set_current,
        }

    # ------------------------------------------------------------------ VehicleService
    def handle(self, ep: "MavEndpoint", msg) -> bool:
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return False
        if msg.target_system != self.sysid or msg.target_component not in (self.compid, *_PLANNER_COMPIDS):
            return False
        if ep not in self._links:
            self._links.append(ep)
        handler(ep, msg)
        return True

    def service(self, t_us: int = 0) -> None:
        """Retransmissions and timeouts (wall clock); t_us is not used."""
        tr = self._transfer
        if tr is None:
            return
        now = self.clock_s()
        if tr.kind == "upload":
            if now - tr.last_sent_s < self.item_timeout_s:
                return
            if tr.retries >= self.max_retries:
                self._transfer = None
                self.timeouts += 1
                log.warning("mission: %s upload from %d/%d timed out waiting for item %d",
                            TYPE_NAMES[tr.mission_type], tr.peer[1], tr.peer[2], tr.expected)
                self._ack(tr.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED, tr.mission_type)
                self.statustext("Operation timeout", mavlink.MAV_SEVERITY_ERROR)
                return
            tr.retries += 1
            self._request(tr)
        elif now - tr.last_recv_s > self.default_timeout_s * (self.max_retries + 1):
            log.info("mission: %s download by %d/%d abandoned", TYPE_NAMES[tr.mission_type], tr.peer[1], tr.peer[2])
            self._transfer = None

    # ------------------------------------------------------------------ for the FCU
    @property
    def busy(self) -> bool:
        return self._transfer is not None

    def set_current(self, seq: int) -> bool:
        """A GCS asks for mission item seq (MISSION_SET_CURRENT, MAV_CMD_DO_SET_MISSION_CURRENT):
        on success MISSION_CURRENT is broadcast and store.on_current runs; on failure a
        STATUSTEXT is broadcast (spec). Refused while a mission upload is running."""
        tr = self._transfer
        if tr is not None and tr.kind == "upload" and tr.mission_type == MISSION:
            self.statustext("WPM: IGN WP CURR CMD: Busy", mavlink.MAV_SEVERITY_WARNING)
            return False
        if not self.store.set_current(int(seq)):
            self.statustext("WPM: WP CURR CMD: Not in list", mavlink.MAV_SEVERITY_ERROR)
            return False
        self._finished = False
        self.broadcast(self.mission_current_message)
        return True

    def command_result(self, msg) -> int | None:
        """MAV_RESULT for a COMMAND_LONG / COMMAND_INT this service owns
        (MAV_CMD_DO_SET_MISSION_CURRENT), None for any other command. The FCU sends the ACK."""
        if msg.command != mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return None
        p1, p2 = msg.param1, msg.param2
        if math.isnan(p2):
            p2 = 0.0                               # unset: no reset
        if math.isnan(p1) or p2 not in (0.0, 1.0) or p1 != int(p1) or p1 < -1:
            return mavlink.MAV_RESULT_DENIED
        seq = self.store.current if p1 == -1 else int(p1)
        if p2 == 1.0:
            self._finished = False                 # "reset": COMPLETE becomes PAUSED/ACTIVE
        return mavlink.MAV_RESULT_ACCEPTED if self.set_current(seq) else mavlink.MAV_RESULT_FAILED

    def current_changed(self, seq: int) -> None:
        """The runner moved on to item seq: store it and broadcast MISSION_CURRENT."""
        if seq != self.store.current and 0 <= seq < self.store.count(MISSION):
            self.store.current = seq
            self.broadcast(self.mission_current_message)

    def item_reached(self, seq: int) -> None:
        """Broadcast MISSION_ITEM_REACHED (the runner's RunnerOutput.reached)."""
        self._reached = seq
        self.broadcast(lambda mav: mav.mission_item_reached_encode(seq))

    def set_execution(self, active: bool, finished: bool | None = None) -> None:
        """Whether the vehicle is in a mode that executes the mission (AUTO.MISSION) and
        whether the runner has finished it; feeds MISSION_CURRENT's state and mode."""
        self._active = bool(active)
        if finished is not None:
            self._finished = bool(finished)

    @property
    def mission_state(self) -> int:
        if self.store.count(MISSION) == 0:
            return mavlink.MISSION_STATE_NO_MISSION
        if self._finished:
            return mavlink.MISSION_STATE_COMPLETE
        if self._active:
            return mavlink.MISSION_STATE_ACTIVE
        if self._reached >= 0:
            return mavlink.MISSION_STATE_PAUSED
        return mavlink.MISSION_STATE_NOT_STARTED

    def mission_current_message(self, mav):
        """MISSION_CURRENT with total (UINT16_MAX without a mission), state, mode and the three ids."""
        s = self.store
        n = s.count(MISSION)
        return MissionCurrentExt(s.current if n else 0, n if n else UINT16_MAX, self.mission_state,
                                 MISSION_MODE_ACTIVE if self._active else MISSION_MODE_SUSPENDED,
                                 s.opaque_id(MISSION), s.opaque_id(FENCE), s.opaque_id(RALLY))

    def mission_checksum_message(self, mav, mission_type: int = MISSION):
        """MISSION_CHECKSUM (development dialect) for MAV_CMD_REQUEST_MESSAGE param2 = type."""
        if mission_type == ALL:
            checksum = plan_checksum(it for t in TYPES for it in self.store.items(t))
        else:
            checksum = plan_checksum(self.store.items(mission_type))
        return mav.mission_checksum_encode(mission_type, checksum)

    def broadcast(self, build: Callable[[object], object]) -> None:
        if self._broadcast is not None:
            self._broadcast(build)
            return
        for ep in self._links:
            ep.send(build(ep.mav))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        data = text.encode()[:50]
        self.broadcast(lambda mav: mav.statustext_encode(severity, data))

    # ------------------------------------------------------------------ replies
    @staticmethod
    def _peer(ep, msg) -> Peer:
        return (ep, msg.get_srcSystem(), msg.get_srcComponent())

    def _ack(self, peer: Peer, result: int, mission_type: int, opaque_id: int = 0) -> None:
        ep, sysid, compid = peer
        ep.send(MissionAckExt(sysid, compid, result, mission_type, opaque_id))

    def _request(self, tr: _Transfer) -> None:
        ep, sysid, compid = tr.peer
        if tr.int_mode:
            ep.send(ep.mav.mission_request_int_encode(sysid, compid, tr.expected, tr.mission_type))
        else:
            ep.send(ep.mav.mission_request_encode(sysid, compid, tr.expected, tr.mission_type))
        tr.last_sent_s = self.clock_s()

    def _busy_for(self, peer: Peer) -> bool:
        """True (and a transfer kept) when another peer's transfer blocks this one; a
        transfer by this same peer, or a download already fully served, is ended."""
        tr = self._transfer
        if tr is None:
            return False
        if tr.peer == peer or (tr.kind == "download" and len(tr.sent) >= tr.count):
            self._transfer = None
            return False
        return True

    # ------------------------------------------------------------------ upload
    def _on_count(self, ep, msg) -> None:
        peer, t = self._peer(ep, msg), msg.mission_type
        if t not in TYPES:
            self._ack(peer, mavlink.MAV_MISSION_INVALID, t)
            return
        if self._busy_for(peer):
            self._ack(peer, mavlink.MAV_MISSION_DENIED, t)
            return
        self._last_upload = None
        if msg.count > self.max_items:
            self._ack(peer, mavlink.MAV_MISSION_NO_SPACE, t)
            return
        if msg.count == 0:                            # spec: same effect as clearing
            self.store.clear(t)
            self._plan_changed(t)
            self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, t, 0)
            return
        self._start_upload(peer, t, 0, msg.count - 1, partial=False)

    def _on_write_partial(self, ep, msg) -> None:
        peer, t = self._peer(ep, msg), msg.mission_type
        if t not in TYPES:
            self._ack(peer, mavlink.MAV_MISSION_INVALID, t)
            return
        if self._busy_for(peer):
            self._ack(peer, mavlink.MAV_MISSION_DENIED, t)
            return
        self._last_upload = None
        n, s, e = self.store.count(t), msg.start_index, msg.end_index
        if s < 0 or e < s or s > n:
            self._ack(peer, mavlink.MAV_MISSION_ERROR, t)
            return
        if max(n, e + 1) > self.max_items:
            self._ack(peer, mavlink.MAV_MISSION_NO_SPACE, t)
            return
        self._start_upload(peer, t, s, e, partial=True)

    def _start_upload(self, peer: Peer, t: int, start: int, end: int, partial: bool) -> None:
        now = self.clock_s()
        tr = _Transfer("upload", peer, t, count=end - start + 1, start=start, end=end, expected=start,
                       partial=partial, last_recv_s=now)
        self._transfer = tr
        self._request(tr)

    def _on_item(self, ep, msg, is_int: bool) -> None:
        peer = self._peer(ep, msg)
        tr = self._transfer
        if tr is None or tr.kind != "upload":
            last = self._last_upload
            if (tr is None and last is not None and last[0] == peer and last[1] == msg.mission_type
                    and last[2] == msg.seq):
                self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, last[1], last[3])   # our ACK was lost
            elif tr is None or tr.peer == peer:
                self._ack(peer, mavlink.MAV_MISSION_ERROR, msg.mission_type)      # no upload running
            else:
                self._ack(peer, mavlink.MAV_MISSION_DENIED, msg.mission_type)
            return
        if tr.peer != peer:
            self._ack(peer, mavlink.MAV_MISSION_DENIED, msg.mission_type)
            return
        if msg.mission_type != tr.mission_type:
            self._abort(tr, mavlink.MAV_MISSION_ERROR)
            return
        tr.last_recv_s = self.clock_s()
        tr.int_mode = is_int                  # answer in the peer's dialect from now on (PX4)
        if not tr.start <= msg.seq <= tr.end:
            self._abort(tr, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        if msg.seq != tr.expected:            # duplicate or out of order: drop, re-request (spec)
            if tr.retries >= self.max_retries:    # a peer that never sends the right one
                self._abort(tr, mavlink.MAV_MISSION_INVALID_SEQUENCE)
                return
            tr.retries += 1                       # counts against the same budget as silence
            self._request(tr)
            return
        item = MissionItem.from_message(msg)
        result = check_item(item)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            log.info("mission: refused %r: %s", item, mavlink.enums["MAV_MISSION_RESULT"][result].name)
            self._abort(tr, result)
            return
        tr.received.append(item)
        tr.expected += 1
        tr.retries = 0
        if tr.expected <= tr.end:
            self._request(tr)
        else:
            self._finish_upload(tr)

    def _finish_upload(self, tr: _Transfer) -> None:
        t, old = tr.mission_type, list(self.store.items(tr.mission_type))
        if tr.partial:
            new = old[:tr.start] + tr.received + old[tr.end + 1:]
            current = self.store.current
        else:
            new = tr.received
            flagged = [it.seq for it in new if it.current]
            current = flagged[0] if flagged else 0
        self._transfer = None
        result = check_plan(t, new)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._ack(tr.peer, result, t)
            return
        changed = self.store.replace(t, new, current)
        if changed:
            self._plan_changed(t)
        opaque = self.store.opaque_id(t)
        self._last_upload = (tr.peer, t, tr.end, opaque)
        self._ack(tr.peer, mavlink.MAV_MISSION_ACCEPTED, t, opaque)
        log.info("mission: %s of %d items accepted (%s), id %08x", TYPE_NAMES[t], len(new),
                 "changed" if changed else "unchanged", opaque)

    def _plan_changed(self, t: int) -> None:
        if t == MISSION:
            self._finished = False
            self._reached = -1
            self.broadcast(self.mission_current_message)

    def _abort(self, tr: _Transfer, result: int) -> None:
        self._transfer = None
        self._ack(tr.peer, result, tr.mission_type)

    # ------------------------------------------------------------------ download
    def _on_request_list(self, ep, msg) -> None:
        peer, t = self._peer(ep, msg), msg.mission_type
        if t not in TYPES:
            self._ack(peer, mavlink.MAV_MISSION_INVALID, t)
            return
        if self._busy_for(peer):
            self._ack(peer, mavlink.MAV_MISSION_DENIED, t)
            return
        n = self.store.count(t)
        ep.send(MissionCountExt(peer[1], peer[2], n, t, self.store.opaque_id(t)))
        if n:
            now = self.clock_s()
            self._transfer = _Transfer("download", peer, t, count=n, last_recv_s=now, last_sent_s=now)

    def _on_request_partial(self, ep, msg) -> None:
        self._ack(self._peer(ep, msg), mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)

    def _on_request(self, ep, msg, is_int: bool) -> None:
        peer, t = self._peer(ep, msg), msg.mission_type
        tr = self._transfer
        if tr is not None and tr.peer != peer and not (tr.kind == "download" and len(tr.sent) >= tr.count):
            self._ack(peer, mavlink.MAV_MISSION_DENIED, t)
            return
        if tr is not None and tr.kind == "upload":
            self._ack(peer, mavlink.MAV_MISSION_DENIED, t)    # the partner is uploading
            return
        if t not in TYPES:
            self._ack(peer, mavlink.MAV_MISSION_INVALID, t)
            return
        items = self.store.items(t)
        if not 0 <= msg.seq < len(items):
            if tr is not None and tr.peer == peer:
                self._transfer = None
            self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE, t)
            return
        item = items[msg.seq]
        current = int(t == MISSION and msg.seq == self.store.current)
        if is_int or self.int_reply_to_legacy:
            ep.send(item.to_mission_item_int(ep.mav, peer[1], peer[2], current))
        else:
            ep.send(item.to_mission_item(ep.mav, peer[1], peer[2], current))
        if tr is not None and tr.peer == peer and tr.mission_type == t:
            tr.sent.add(msg.seq)
            tr.last_recv_s = self.clock_s()

    def _on_ack(self, ep, msg) -> None:
        peer = self._peer(ep, msg)
        tr = self._transfer
        if tr is None or tr.peer != peer or msg.mission_type != tr.mission_type:
            return
        if tr.kind == "download":
            self._transfer = None                    # done (or the GCS gave up)
            if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                log.info("mission: download ended by the GCS with result %d", msg.type)
        elif msg.type == mavlink.MAV_MISSION_UNSUPPORTED and not tr.toggled:
            tr.toggled = True                        # the peer wants the other request flavour (PX4)
            tr.int_mode = not tr.int_mode
            tr.last_recv_s = self.clock_s()
            self._request(tr)
        elif msg.type != mavlink.MAV_MISSION_ACCEPTED:
            self._transfer = None                    # cancelled / failed by the GCS (spec)
            log.info("mission: upload ended by the GCS with result %d", msg.type)

    # ------------------------------------------------------------------ clear / current
    def _on_clear(self, ep, msg) -> None:
        peer, t = self._peer(ep, msg), msg.mission_type
        if t not in TYPES and t != ALL:
            self._ack(peer, mavlink.MAV_MISSION_INVALID, t)
            return
        if self._busy_for(peer):
            self._ack(peer, mavlink.MAV_MISSION_DENIED, t)
            return
        self._last_upload = None
        had_mission = self.store.count(MISSION) > 0
        self.store.clear(t)
        if t in (MISSION, ALL) and had_mission:
            self._plan_changed(MISSION)
        self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, t)

    def _on_set_current(self, ep, msg) -> None:
        self.set_current(msg.seq)
