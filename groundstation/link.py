"""The ground link: the wire format, the ground station's server and the companion's client.

Every vehicle's companion streams selected VO keyframes (features, descriptors, 3-D points,
local pose with covariance, IMU metadata, stamped with simulation time) to the ground
station; the ground station answers each one with a global pose, or a refusal (the paper's
Fig. 8). The link is lossy by design: nothing that keeps a vehicle airborne waits for it.

Wire format (version 1), little-endian, over a byte stream (TCP):

    offset  size  field
    0       4     magic b"SFGL"
    4       1     version = 1
    5       1     type (MSG_*)
    6       2     flags = 0 (reserved)
    8       4     seq: the sender's message counter (uint32, wraps)
    12      8     t_ns: the sender's simulation time when it sent the message (int64, ns);
                  POSE: the keyframe's
    20      4     n: payload length (uint32, at most MAX_PAYLOAD)
    24      n     payload
    24+n    4     CRC-32 (zlib's, the IEEE 802.3 polynomial) of bytes 4 .. 24+n

Types and payloads:

    1 HELLO      vehicle -> ground, first on every connection: UTF-8 JSON {"vehicle": "mav1",
                 "sysid": 1, "camera": {"name", "width", "height", "intrinsics" [fx, fy, cx, cy],
                 "distortion" [k1, k2, p1, p2], "T_body_cam" (16, row-major)}}
    2 KEYFRAME   vehicle -> ground: companion.keyframes.KeyframeRecord.to_bytes() (an .npz, no
                 pickles: format version, shapes and types checked on reading)
    3 POSE       ground -> vehicle, one per KEYFRAME localised or refused: struct POSE_FORMAT
                 keyframe_id int64, status uint8 (POSE_*), 3 pad bytes, inliers uint32,
                 T_map_body 16 float64 (row-major), cov 36 float64 (6x6 of (rotation rad, position
                 m) of the body in the map frame, row-major), T_map_vo 16 float64 (the similarity
                 sR|t, row-major, from the vehicle's VO world - the frame of its keyframes'
                 T_world_cam - into the map frame, the VO scale's correction included; zeros while
                 unknown); t_ns is the keyframe's
    4 HEARTBEAT  either way, empty payload: the link is alive (sent every HEARTBEAT_S of wall time,
                 and by a vehicle whenever its simulation time has advanced CLOCK_STEP_S since its
                 last one: t_ns is then its clock, and everything it sent before is stamped no later)
    5 IMAGE      vehicle -> ground: a camera frame for the mapper (the keyframes' cam0 images for
                 the texture, the stereo pair for scale and the dense map): uint32 n, n bytes of
                 UTF-8 JSON {"camera": "cam1", "t_ns": the frame's stamp, "T_world_cam0": 16
                 floats (cam0's VO pose at that stamp, row-major, VO units) or null}, then the
                 image as PNG (8-bit grey)
    6 PLAN       ground -> vehicle: UTF-8 JSON {"id": int, "kind": "cao", "frame": "map",
                 "due_ns": simulation time from which the vehicle flies it, "waypoints_ned_m":
                 [[n, e, d], ...] in the map frame, "yaw_rad": the heading to hold at the end,
                 "speed_mps": float, "land_ns": when to land (-1: not said)}; t_ns is due_ns

A receiver resynchronises on the magic after any bad frame; each bad frame is counted by its
kind (crc, version, type, length, payload), never raised. Queues are bounded and drop their
oldest entry (counted) when full.

URLs (pymavlink's spelling): `tcpin:HOST:PORT` listens (the ground station), `tcp:HOST:PORT`
connects (a vehicle). The client reconnects every `retry_s` after the link drops.
"""
from __future__ import annotations

import json
import logging
import math
import re
import selectors
import socket
import struct
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.errors import SflyError
from common.framelink import MAX_PIXELS, skip_to_magic

log = logging.getLogger(__name__)

MAGIC = b"SFGL"
VERSION = 1
HEADER = struct.Struct("<4sBBHIqI")          # magic, version, type, flags, seq, t_ns, n
CRC = struct.Struct("<I")
MAX_PAYLOAD = 4 << 20
MSG_HELLO, MSG_KEYFRAME, MSG_POSE, MSG_HEARTBEAT, MSG_IMAGE, MSG_PLAN = 1, 2, 3, 4, 5, 6
MSG_NAMES = {MSG_HELLO: "HELLO", MSG_KEYFRAME: "KEYFRAME", MSG_POSE: "POSE", MSG_HEARTBEAT: "HEARTBEAT",
             MSG_IMAGE: "IMAGE", MSG_PLAN: "PLAN"}
POSE_FORMAT = struct.Struct("<qB3xI16d36d16d")
POSE_ACCEPTED, POSE_REFUSED, POSE_DROPPED = 0, 1, 2     # dropped: the ground station fell behind
HEARTBEAT_S = 1.0
CLOCK_STEP_S = 0.05
VEHICLE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")     # a folder name on the ground station
CAMERA_NAME = re.compile(r"cam[0-9]{1,3}")                       # EuRoC's camera folder name
# what a payload's JSON may fail with: not UTF-8 or JSON, missing keys, wrong types, values no
# number can hold (int(inf)), nesting deeper than the decoder recurses
_BAD_JSON = (KeyError, TypeError, ValueError, OverflowError, RecursionError)


class LinkError(SflyError):
    """A ground-link URL or message that cannot be used as asked."""


@dataclass(frozen=True)
class Message:
    type: int
    seq: int
    t_ns: int
    payload: bytes


def encode(type_: int, payload: bytes = b"", *, seq: int = 0, t_ns: int = 0) -> bytes:
    if type_ not in MSG_NAMES:
        raise LinkError(f"ground link: unknown message type {type_}")
    if len(payload) > MAX_PAYLOAD:
        raise LinkError(f"ground link: payload of {len(payload)} bytes, more than {MAX_PAYLOAD}")
    head = HEADER.pack(MAGIC, VERSION, type_, 0, seq & 0xFFFFFFFF, int(t_ns), len(payload))
    crc = zlib.crc32(payload, zlib.crc32(head[4:]))
    return head + payload + CRC.pack(crc)


class Parser:
    """Frames out of a byte stream; bad frames counted in `drops` by kind, never raised."""

    def __init__(self):
        self._buf = bytearray()
        self.drops: dict[str, int] = {}
        self.messages = 0

    def _drop(self, why: str, skip: int) -> None:
        self.drops[why] = self.drops.get(why, 0) + 1
        del self._buf[:skip]

    def feed(self, data: bytes) -> list[Message]:
        self._buf += data
        out = []
        buf = self._buf
        while True:
            skipped, found = skip_to_magic(buf, MAGIC)
            if skipped:
                self.drops["bytes"] = self.drops.get("bytes", 0) + skipped
            if not found:
                return out
            if len(buf) < HEADER.size:
                return out
            _, version, type_, _, seq, t_ns, n = HEADER.unpack_from(buf)
            if version != VERSION:
                self._drop("version", 1)
                continue
            if n > MAX_PAYLOAD:
                self._drop("length", 1)
                continue
            end = HEADER.size + n + CRC.size
            if len(buf) < end:
                return out
            (crc,) = CRC.unpack_from(buf, HEADER.size + n)
            if zlib.crc32(memoryview(buf)[4:HEADER.size + n]) != crc:
                self._drop("crc", 1)
                continue
            if type_ not in MSG_NAMES:
                self._drop("type", end)
                continue
            out.append(Message(type_, seq, t_ns, bytes(buf[HEADER.size:HEADER.size + n])))
            self.messages += 1
            del buf[:end]


# ------------------------------------------------------------------------------- payloads

@dataclass(frozen=True)
class Hello:
    vehicle: str
    sysid: int
    camera: dict          # name, width, height, intrinsics, distortion, T_body_cam (rate_hz optional)
    stereo: tuple = ()    # the mapping stereo pair's two camera dicts, when the vehicle sends IMAGEs

    def to_bytes(self) -> bytes:
        d = {"vehicle": self.vehicle, "sysid": self.sysid, "camera": self.camera}
        if self.stereo:
            d["stereo"] = list(self.stereo)
        return json.dumps(d).encode()

    @classmethod
    def from_bytes(cls, data: bytes) -> Hello:
        """The HELLO, every field checked: the vehicle's name becomes a folder name on the ground
        station and its cameras become EuRoC cameras there."""
        try:
            d = _json_object(data)
            cams = [d["camera"], *d.get("stereo", [])]
            if len(cams) not in (1, 3):
                raise ValueError("stereo needs two cameras")
            for cam in cams:
                _check_camera(cam)
            vehicle, sysid = d["vehicle"], int(d["sysid"])
            if not isinstance(vehicle, str) or not VEHICLE_NAME.fullmatch(vehicle):
                raise ValueError(f"vehicle name {vehicle!r:.40} is not a plain name (mav1, ...)")
            if not 1 <= sysid <= 255:
                raise ValueError(f"sysid {sysid} outside 1..255")
            return cls(vehicle, sysid, cams[0], tuple(cams[1:]))
        except _BAD_JSON as exc:
            raise LinkError(f"HELLO: not a vehicle's hello ({type(exc).__name__}: {_one_line(exc)})") from None

    @staticmethod
    def camera_dict(info) -> dict:
        """The HELLO camera of a companion.euroc.CameraInfo (or airframes' CameraSpec via camera_info)."""
        return {"name": info.name, "width": int(info.width), "height": int(info.height),
                "intrinsics": [float(x) for x in info.intrinsics], "distortion": [float(x) for x in info.distortion],
                "T_body_cam": [float(x) for x in np.asarray(info.T_BS, float).reshape(16)],
                "rate_hz": float(info.rate_hz)}

    @staticmethod
    def camera_info(d: dict):
        """A HELLO camera dict back into a companion.euroc.CameraInfo."""
        from companion.euroc import CameraInfo
        return CameraInfo(d["name"], int(d["width"]), int(d["height"]), float(d.get("rate_hz", 30.0)),
                          tuple(d["intrinsics"]), tuple(d["distortion"]),
                          np.asarray(d["T_body_cam"], float).reshape(4, 4), "received over the ground link")


@dataclass(frozen=True)
class PoseUpdate:
    keyframe_id: int
    t_ns: int
    status: int
    inliers: int = 0
    T_map_body: np.ndarray | None = None       # (4, 4)
    cov: np.ndarray | None = None              # (6, 6) (rotation, position)
    T_map_vo: np.ndarray | None = None      # (4, 4) sR|t

    @property
    def accepted(self) -> bool:
        return self.status == POSE_ACCEPTED

    def to_bytes(self) -> bytes:
        z16, z36 = np.zeros(16), np.zeros(36)
        T = z16 if self.T_map_body is None else np.asarray(self.T_map_body, float).reshape(16)
        C = z36 if self.cov is None else np.asarray(self.cov, float).reshape(36)
        S = z16 if self.T_map_vo is None else np.asarray(self.T_map_vo, float).reshape(16)
        return POSE_FORMAT.pack(int(self.keyframe_id), int(self.status), int(self.inliers), *T, *C, *S)

    @classmethod
    def from_message(cls, m: Message) -> PoseUpdate:
        if len(m.payload) != POSE_FORMAT.size:
            raise LinkError(f"POSE: {len(m.payload)} bytes, expected {POSE_FORMAT.size}")
        v = POSE_FORMAT.unpack(m.payload)
        kid, status, inliers = v[0], v[1], v[2]
        if status not in (POSE_ACCEPTED, POSE_REFUSED, POSE_DROPPED):
            raise LinkError(f"POSE: unknown status {status}")
        T = np.array(v[3:19]).reshape(4, 4)
        C = np.array(v[19:55]).reshape(6, 6)
        S = np.array(v[55:71]).reshape(4, 4)
        ok = status == POSE_ACCEPTED
        return cls(kid, m.t_ns, status, inliers, T if ok else None, C if ok else None, S if S[3, 3] == 1.0 else None)


@dataclass(frozen=True)
class ImageFrame:
    """An IMAGE: one camera frame for the mapper, as PNG."""
    camera: str
    t_ns: int
    png: bytes
    T_world_cam0: np.ndarray | None = None     # (4, 4) cam0's VO pose at t_ns, VO units

    def to_bytes(self) -> bytes:
        T = None if self.T_world_cam0 is None else [float(x) for x in np.asarray(self.T_world_cam0, float).reshape(16)]
        head = json.dumps({"camera": self.camera, "t_ns": int(self.t_ns), "T_world_cam0": T}).encode()
        return struct.pack("<I", len(head)) + head + self.png

    @classmethod
    def from_bytes(cls, data: bytes) -> ImageFrame:
        try:
            (n,) = struct.unpack_from("<I", data)
            if not 0 < n <= len(data) - 4:
                raise ValueError(f"header of {n} bytes in a payload of {len(data)}")
            d = _json_object(data[4:4 + n])
            T = d["T_world_cam0"]
            if T is not None:
                T = np.asarray(T, float).reshape(4, 4)
                if not np.all(np.isfinite(T)):
                    raise ValueError("T_world_cam0 not finite")
            png = bytes(data[4 + n:])
            if not png.startswith(b"\x89PNG\r\n\x1a\n") or png[12:16] != b"IHDR":
                raise ValueError("not a PNG image")
            w, h = struct.unpack_from(">II", png, 16)       # decoding allocates what the header says
            if w * h > MAX_PIXELS:
                raise ValueError(f"a PNG of {w} x {h} px, more than {MAX_PIXELS}")
            return cls(str(d["camera"]), int(d["t_ns"]), png, T)
        except (struct.error, *_BAD_JSON) as exc:
            raise LinkError(f"IMAGE: not a camera frame ({type(exc).__name__}: {_one_line(exc)})") from None

    def image(self) -> np.ndarray:
        import cv2
        try:
            img = cv2.imdecode(np.frombuffer(self.png, np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error:                                   # OpenCV refuses some broken headers itself
            img = None
        if img is None or img.ndim != 2 or img.dtype != np.uint8:
            raise LinkError(f"IMAGE {self.camera} at {self.t_ns} ns: not an 8-bit grey PNG")
        return img


@dataclass(frozen=True)
class Plan:
    """A PLAN: where the ground station sends a vehicle (CAO's surveillance pose, through its path)."""
    id: int
    kind: str
    due_ns: int
    waypoints_ned_m: np.ndarray                # (n, 3) map frame
    yaw_rad: float
    speed_mps: float
    land_ns: int = -1                          # land then (-1: not said)
    frame: str = "map"
    climb_mps: float | None = None             # the vertical speed limit along the path (None: speed_mps alone)

    def to_bytes(self) -> bytes:
        return json.dumps({"id": int(self.id), "kind": self.kind, "frame": self.frame, "due_ns": int(self.due_ns),
                           "land_ns": int(self.land_ns),
                           "waypoints_ned_m": np.asarray(self.waypoints_ned_m, float).round(6).tolist(),
                           "yaw_rad": float(self.yaw_rad), "speed_mps": float(self.speed_mps),
                           "climb_mps": None if self.climb_mps is None else float(self.climb_mps)}).encode()

    @classmethod
    def from_bytes(cls, data: bytes) -> Plan:
        try:
            d = _json_object(data)
            w = np.asarray(d["waypoints_ned_m"], float).reshape(-1, 3)
            if not len(w) or not np.all(np.isfinite(w)):
                raise ValueError("no finite waypoints")
            speed = float(d["speed_mps"])
            if not 0.0 < speed <= 10.0:
                raise ValueError(f"speed {speed} m/s out of (0, 10]")
            if d["frame"] != "map":
                raise ValueError(f"frame {d['frame']!r} (only 'map')")
            climb = d.get("climb_mps")
            if climb is not None and not 0.0 < float(climb) <= 10.0:
                raise ValueError(f"climb rate {climb} m/s out of (0, 10]")
            yaw = float(d["yaw_rad"])
            if not math.isfinite(yaw):
                raise ValueError(f"yaw {yaw} rad")
            return cls(int(d["id"]), str(d["kind"]), int(d["due_ns"]), w, yaw, speed,
                       int(d.get("land_ns", -1)), "map", None if climb is None else float(climb))
        except _BAD_JSON as exc:
            raise LinkError(f"PLAN: not a plan ({type(exc).__name__}: {_one_line(exc)})") from None


def _json_object(data: bytes) -> dict:
    d = json.loads(data.decode())
    if not isinstance(d, dict):
        raise TypeError(f"a JSON {type(d).__name__}, not an object")
    return d


def _check_camera(cam) -> None:
    """A HELLO camera: a EuRoC camera name, a size in pixels, 4 intrinsics, 4 distortion
    coefficients, 16 figures of T_body_cam, a positive rate if given; all numbers finite."""
    if not isinstance(cam, dict):
        raise TypeError(f"a camera is a JSON {type(cam).__name__}, not an object")
    if not isinstance(cam["name"], str) or not CAMERA_NAME.fullmatch(cam["name"]):
        raise ValueError(f"camera name {cam['name']!r:.40} (cam0, cam1, ...)")
    for k in ("width", "height"):
        if isinstance(cam[k], bool) or not isinstance(cam[k], int) or not 0 < cam[k] <= 65535:
            raise ValueError(f"camera {k} {cam[k]!r:.40}")
    for k, n in (("intrinsics", 4), ("distortion", 4), ("T_body_cam", 16)):
        v = cam[k]
        if not isinstance(v, list) or len(v) != n or not all(_finite(x) for x in v):
            raise ValueError(f"camera {k} needs {n} finite numbers")
    if "rate_hz" in cam and not (_finite(cam["rate_hz"]) and cam["rate_hz"] > 0):
        raise ValueError(f"camera rate_hz {cam['rate_hz']!r:.40}")


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200]


# ------------------------------------------------------------------------------- URLs

def parse_url(url: str, *, listen: bool) -> tuple[str, int]:
    """(host, port) of `tcpin:HOST:PORT` (listen) or `tcp:HOST:PORT` (connect)."""
    want = "tcpin" if listen else "tcp"
    parts = url.split(":")
    if len(parts) != 3 or parts[0] != want:
        raise LinkError(f"ground link URL {url!r}: expected {want}:HOST:PORT")
    try:
        port = int(parts[2])
    except ValueError:
        raise LinkError(f"ground link URL {url!r}: port {parts[2]!r} is not a number") from None
    if not (0 if listen else 1) <= port < 65536:       # listening on port 0: the OS picks one
        raise LinkError(f"ground link URL {url!r}: port {port} out of range")
    return parts[1], port


class DropQueue:
    """A bounded FIFO that drops its oldest entry when full, and counts what it dropped."""

    def __init__(self, maxlen: int):
        self._q: deque = deque()
        self.maxlen = int(maxlen)
        self.dropped = 0
        self._lock = threading.Lock()

    def put(self, item) -> None:
        with self._lock:
            if len(self._q) >= self.maxlen:
                self._q.popleft()
                self.dropped += 1
            self._q.append(item)

    def get(self):
        with self._lock:
            return self._q.popleft() if self._q else None

    def peek(self):
        with self._lock:
            return self._q[0] if self._q else None

    def drain(self) -> list:
        with self._lock:
            out = list(self._q)
            self._q.clear()
            return out

    def __len__(self) -> int:
        return len(self._q)


# ------------------------------------------------------------------------------- connections

class _Conn:
    """One TCP connection's byte buffers (non-blocking socket, driven by a selector thread)."""

    def __init__(self, sock: socket.socket, max_out: int = 64):
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        self.parser = Parser()
        self.out: DropQueue = DropQueue(max_out)     # whole frames waiting to be written
        self._pending = b""                          # the frame being written
        self.seq = 0
        self.closed = False

    def send(self, type_: int, payload: bytes = b"", t_ns: int = 0) -> None:
        self.out.put(encode(type_, payload, seq=self.seq, t_ns=t_ns))
        self.seq += 1

    def want_write(self) -> bool:
        return bool(self._pending) or len(self.out) > 0

    def flush(self) -> None:
        while True:
            if not self._pending:
                nxt = self.out.get()
                if nxt is None:
                    return
                self._pending = nxt
            try:
                n = self.sock.send(self._pending)
            except (BlockingIOError, InterruptedError):
                return
            self._pending = self._pending[n:]

    def read(self) -> list[Message]:
        try:
            data = self.sock.recv(1 << 16)
        except (BlockingIOError, InterruptedError):
            return []
        if not data:
            raise ConnectionResetError("closed by the peer")
        return self.parser.feed(data)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.sock.close()
            except OSError:
                pass


# ------------------------------------------------------------------------------- the vehicle's side

@dataclass
class ClientStats:
    connects: int = 0
    disconnects: int = 0
    keyframes_sent: int = 0
    images_sent: int = 0
    poses_received: int = 0
    plans_received: int = 0
    bad_poses: int = 0
    bad_plans: int = 0
    parser_drops: dict = field(default_factory=dict)
    send_dropped: int = 0
    receive_dropped: int = 0


class GroundLinkClient:
    """A vehicle's end of the ground link (`tcp:HOST:PORT`): a thread that connects (and
    reconnects every `retry_s` after the link drops), says HELLO, sends the keyframes and images
    queued with `send_keyframe` / `send_image` (a bounded queue, the oldest dropped), tells its
    simulation time (`set_time`) every CLOCK_STEP_S of it, and queues the POSE answers for
    `poses()` (the newest `answers` kept) and the PLANs for `plans()`. Never blocks the caller;
    never raises after construction (a bad URL raises)."""

    def __init__(self, url: str, hello: Hello, *, queue: int = 4, retry_s: float = 0.5, answers: int = 64):
        self.host, self.port = parse_url(url, listen=False)
        self.url = url
        self.hello = hello
        self.retry_s = float(retry_s)
        self.clock_ns = 0
        self._told_ns = -1                     # the clock last sent in a HEARTBEAT
        self._out = DropQueue(queue)
        self._in = DropQueue(answers)
        self._plans = DropQueue(16)
        self.stats = ClientStats()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._cut = threading.Event()          # tests and the fault injector: drop the link now
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._run, name=f"ground-link-{hello.vehicle}", daemon=True)
        self._thread.start()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        return self._connected.wait(timeout_s)

    def set_time(self, t_ns: int) -> None:
        """The vehicle's simulation time now (HELLO and HEARTBEAT carry it; a HEARTBEAT goes out
        whenever it has advanced CLOCK_STEP_S since the last)."""
        if t_ns > self.clock_ns:
            self.clock_ns = int(t_ns)
            if self.clock_ns - self._told_ns >= CLOCK_STEP_S * 1e9:
                self._wake()

    def send_image(self, frame: ImageFrame, now_ns: int | None = None) -> None:
        """Queue an ImageFrame, stamped with the vehicle's time now (default: its clock)."""
        t_ns = max(self.clock_ns, self.clock_ns if now_ns is None else int(now_ns))
        self.set_time(t_ns)
        self._out.put((MSG_IMAGE, t_ns, frame.to_bytes()))
        self._wake()

    def plans(self) -> list[Plan]:
        return self._plans.drain()

    def send_keyframe(self, record, now_ns: int | None = None) -> None:
        """Queue a KeyframeRecord (or raw payload bytes), stamped with the vehicle's time now
        (default: the record's own time)."""
        if isinstance(record, (bytes, bytearray)):
            t_ns, data = (self.clock_ns if now_ns is None else now_ns), bytes(record)
        else:
            t_ns, data = (record.t_ns if now_ns is None else now_ns), record.to_bytes()
        t_ns = max(int(t_ns), self.clock_ns)     # stamps never go back: a HEARTBEAT's clock covers all before it
        self.set_time(t_ns)
        self._out.put((MSG_KEYFRAME, int(t_ns), data))
        self._wake()

    def poses(self) -> list[PoseUpdate]:
        return self._in.drain()

    def cut(self) -> None:
        """Drop the connection now (it reconnects after retry_s)."""
        self._cut.set()
        self._wake()

    def close(self) -> None:
        self._stop.set()
        self._wake()
        self._thread.join(timeout=5.0)
        for s in (self._wake_r, self._wake_w):
            s.close()
        self._sel.close()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    def _run(self) -> None:
        conn: _Conn | None = None
        next_try = 0.0
        last_beat = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if conn is None and now >= next_try:
                try:
                    s = socket.create_connection((self.host, self.port), timeout=1.0)
                    if s.getsockname() == s.getpeername():
                        # TCP's simultaneous open: with nothing listening on a port in the ephemeral
                        # range, a connect can pick that very port as its source and reach itself
                        s.close()
                        raise ConnectionRefusedError("connected to itself")
                    conn = _Conn(s)
                    self._sel.register(s, selectors.EVENT_READ, conn)
                    conn.send(MSG_HELLO, self.hello.to_bytes(), self.clock_ns)
                    self.stats.connects += 1
                    self._connected.set()
                    log.info("ground link %s connected", self.url)
                except OSError:
                    conn = None
                    next_try = now + self.retry_s
            if conn is not None:
                clock = self.clock_ns                 # read before the queue: all it covers is queued
                # into the connection only while it has room (the socket drains it): what waits
                # stays in the queue the caller sized, where a drop is counted
                room = conn.out.maxlen - 2            # kept for a HEARTBEAT
                while len(conn.out) < room and (item := self._out.get()) is not None:
                    conn.send(item[0], item[2], item[1])
                    if item[0] == MSG_KEYFRAME:
                        self.stats.keyframes_sent += 1
                    else:
                        self.stats.images_sent += 1
                # a HEARTBEAT says everything stamped up to its clock has been sent: not while
                # frames queued before it still wait
                if len(self._out) == 0 and (now - last_beat >= HEARTBEAT_S
                                            or clock - self._told_ns >= CLOCK_STEP_S * 1e9):
                    conn.send(MSG_HEARTBEAT, b"", clock)
                    self._told_ns = clock
                    last_beat = now
                self._sel.modify(conn.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.want_write() else 0),
                                 conn)
            timeout = 0.1 if conn is not None else max(0.01, next_try - time.monotonic())
            try:
                events = self._sel.select(min(timeout, 0.25))
                if self._cut.is_set():
                    self._cut.clear()
                    raise ConnectionResetError("cut")
                for key, mask in events:
                    if key.data is None:
                        try:
                            self._wake_r.recv(4096)
                        except (BlockingIOError, OSError):
                            pass
                        continue
                    if mask & selectors.EVENT_READ:
                        for m in conn.read():
                            self._on_message(m)
                    if mask & selectors.EVENT_WRITE:
                        conn.flush()
                if conn is not None and conn.want_write():
                    conn.flush()
            except (ConnectionError, OSError) as exc:
                if conn is not None:
                    log.info("ground link %s lost (%s); retrying every %.1f s", self.url, exc, self.retry_s)
                    self._drop(conn)
                    conn = None
                    next_try = time.monotonic() + self.retry_s
        if conn is not None:
            self._drop(conn)

    def _drop(self, conn: _Conn) -> None:
        try:
            self._sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        for k, v in conn.parser.drops.items():
            self.stats.parser_drops[k] = self.stats.parser_drops.get(k, 0) + v
        self.stats.send_dropped += conn.out.dropped
        conn.close()
        self._connected.clear()
        self.stats.disconnects += 1

    def _on_message(self, m: Message) -> None:
        if m.type == MSG_PLAN:
            try:
                self._plans.put(Plan.from_bytes(m.payload))
                self.stats.plans_received += 1
            except LinkError as exc:
                self.stats.bad_plans += 1
                log.warning("ground link: %s", exc)
            return
        if m.type != MSG_POSE:
            return                                   # heartbeats; anything else from a ground station: ignored
        try:
            p = PoseUpdate.from_message(m)
        except LinkError:
            self.stats.bad_poses += 1
            return
        self.stats.poses_received += 1
        self._in.put(p)
        self.stats.receive_dropped = self._in.dropped

    def summary(self) -> dict:
        s = self.stats
        return {"url": self.url, "connects": s.connects, "disconnects": s.disconnects,
                "keyframes_sent": s.keyframes_sent, "images_sent": s.images_sent,
                "keyframes_dropped": self._out.dropped + s.send_dropped,
                "poses_received": s.poses_received, "bad_poses": s.bad_poses, "plans_received": s.plans_received,
                "bad_plans": s.bad_plans, "parser_drops": dict(s.parser_drops)}


# ------------------------------------------------------------------------------- the ground station's side

@dataclass
class ServerStats:
    connections: int = 0
    hellos: int = 0
    keyframes: int = 0
    bad_hellos: int = 0
    bad_keyframes: int = 0
    images: int = 0
    bad_images: int = 0
    plans_sent: int = 0
    unknown_vehicle: int = 0          # a KEYFRAME before any HELLO on its connection, or naming another vehicle
    future_keyframes: int = 0         # stamped later than the vehicle's own clock when it sent it
    stale_keyframes: int = 0          # older than the vehicle's newest (out of order)
    dropped_behind: int = 0           # queued keyframes dropped because the localiser fell behind
    parser_drops: dict = field(default_factory=dict)


class GroundServer:
    """The ground station's end (`tcpin:HOST:PORT`): a selector thread that accepts vehicles,
    reads their HELLO and KEYFRAME messages into one bounded queue per vehicle (the oldest
    dropped and counted when the localiser falls behind), and a worker thread that hands the
    keyframes, vehicles in turn, to `handle(hello, record) -> PoseUpdate | None` and sends the
    answer back on that vehicle's current connection. A vehicle that reconnects (HELLO with the
    same name) takes its new connection; its queue and state stay. Bad input is counted in
    `stats`, never raised; the other vehicles are served on."""

    def __init__(self, url: str, handle: Callable, *, queue: int = 2, max_future_s: float = 0.5,
                 ready: Callable | None = None, on_keyframe: Callable | None = None,
                 on_image: Callable | None = None, on_clock: Callable | None = None, out_queue: int = 64):
        """`handle(hello, record)` answers a keyframe (None: no answer). For a run in simulation
        time (the mission) the worker instead takes, of the vehicles' oldest queued keyframes, the
        one of the earliest message stamp for which `ready(name, record, t_ns)` holds, and the IO
        thread hands every keyframe and image as it arrives to `on_keyframe(name, record, t_ns)` /
        `on_image(name, ImageFrame, t_ns)` and each vehicle's clock to `on_clock(name, t_ns)`
        (t_ns: the message's stamp; a vehicle's connection lost: on_clock(name, None))."""
        host, port = parse_url(url, listen=True)
        self.handle = handle
        self._out_queue = int(out_queue)          # frames waiting to be written per connection (oldest dropped)
        self.ready, self.on_keyframe, self.on_image, self.on_clock = ready, on_keyframe, on_image, on_clock
        self.max_future_ns = int(max_future_s * 1e9)
        self._lsock = socket.create_server((host, port), reuse_port=False)
        self._lsock.setblocking(False)
        self.address = self._lsock.getsockname()[:2]
        self.stats = ServerStats()
        self._queue_len = queue
        self._queues: dict[str, DropQueue] = {}
        self._hello: dict[str, Hello] = {}
        self._conn_of: dict[str, _Conn] = {}
        self._newest: dict[str, int] = {}
        self._rr = 0                               # the round robin's next vehicle (index into the sorted names)
        self._clock: dict[str, int] = {}          # each vehicle's simulation time, from its messages
        self._lock = threading.Lock()
        self._work = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._lsock, selectors.EVENT_READ, "listen")
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._conns: dict[_Conn, str | None] = {}
        self.answered: dict[str, int] = {}
        self._io = threading.Thread(target=self._io_loop, name="ground-server-io", daemon=True)
        self._worker = threading.Thread(target=self._work_loop, name="ground-server-localiser", daemon=True)
        self._io.start()
        self._worker.start()

    @property
    def url(self) -> str:
        return f"tcp:{self.address[0]}:{self.address[1]}"

    def vehicles(self) -> list[str]:
        with self._lock:
            return list(self._hello)

    def hello(self, name: str) -> Hello | None:
        """The vehicle's latest HELLO (None: it has not said one)."""
        with self._lock:
            return self._hello.get(name)

    def close(self) -> None:
        self._stop.set()
        with self._work:
            self._work.notify_all()
        self._wake()
        self._io.join(timeout=5.0)
        self._worker.join(timeout=30.0)
        for c in list(self._conns):
            c.close()
        self._lsock.close()
        for s in (self._wake_r, self._wake_w):
            s.close()
        self._sel.close()

    def __enter__(self) -> GroundServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    # ---- the selector thread

    def _io_loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                for c in self._conns:
                    if not c.closed:
                        self._sel.modify(c.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if c.want_write() else 0), c)
            for key, mask in self._sel.select(0.25):
                if key.data == "listen":
                    try:
                        s, _ = self._lsock.accept()
                    except OSError:
                        continue
                    c = _Conn(s, self._out_queue)
                    with self._lock:
                        self._conns[c] = None
                        self._sel.register(s, selectors.EVENT_READ, c)
                    self.stats.connections += 1
                    continue
                if key.data == "wake":
                    try:
                        self._wake_r.recv(4096)
                    except OSError:
                        pass
                    continue
                c = key.data
                try:
                    if mask & selectors.EVENT_READ:
                        for m in c.read():
                            self._on_message(c, m)
                    if mask & selectors.EVENT_WRITE:
                        with self._lock:
                            c.flush()
                except (ConnectionError, OSError):
                    self._close_conn(c)

    def _close_conn(self, c: _Conn) -> None:
        with self._lock:
            name = self._conns.pop(c, None)
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
            for k, v in c.parser.drops.items():
                self.stats.parser_drops[k] = self.stats.parser_drops.get(k, 0) + v
            lost = name is not None and self._conn_of.get(name) is c
            if lost:
                del self._conn_of[name]
        c.close()
        if lost and self.on_clock is not None:
            self.on_clock(name, None)

    def _on_message(self, c: _Conn, m: Message) -> None:
        from companion.keyframes import KeyframeError, KeyframeRecord
        if m.type == MSG_HELLO:
            try:
                h = Hello.from_bytes(m.payload)
            except LinkError as exc:
                self.stats.bad_hellos += 1
                log.warning("ground station: %s", exc)
                return
            with self._lock:
                self._conns[c] = h.vehicle
                self._conn_of[h.vehicle] = c
                self._hello[h.vehicle] = h
                self._queues.setdefault(h.vehicle, DropQueue(self._queue_len))
                self._clock[h.vehicle] = max(self._clock.get(h.vehicle, 0), m.t_ns)
            self.stats.hellos += 1
            if self.on_clock is not None:
                self.on_clock(h.vehicle, self._clock[h.vehicle])
            return
        name = self._conns.get(c)
        if m.type == MSG_HEARTBEAT:
            if name is not None:
                self._clock[name] = max(self._clock.get(name, 0), m.t_ns)
                if self.on_clock is not None:
                    self.on_clock(name, self._clock[name])
            return
        if m.type == MSG_IMAGE:
            if name is None:
                self.stats.unknown_vehicle += 1
                return
            try:
                img = ImageFrame.from_bytes(m.payload)
            except LinkError:
                self.stats.bad_images += 1
                return
            self.stats.images += 1
            if self.on_image is not None:
                self.on_image(name, img, m.t_ns)
            return
        if m.type != MSG_KEYFRAME:
            self.stats.parser_drops["unexpected"] = self.stats.parser_drops.get("unexpected", 0) + 1
            return
        if name is None:
            self.stats.unknown_vehicle += 1
            return
        try:
            rec = KeyframeRecord.from_bytes(m.payload)
        except KeyframeError:
            self.stats.bad_keyframes += 1
            return
        if rec.vehicle != name:
            self.stats.unknown_vehicle += 1
            return
        clock = max(self._clock.get(name, 0), m.t_ns)
        if rec.t_ns > clock + self.max_future_ns:
            self.stats.future_keyframes += 1          # later than the vehicle's own clock when it sent it
            return
        self._clock[name] = clock
        newest = self._newest.get(name)
        if newest is not None and rec.t_ns <= newest:
            self.stats.stale_keyframes += 1
            return
        self._newest[name] = rec.t_ns
        self.stats.keyframes += 1
        if self.on_keyframe is not None:
            self.on_keyframe(name, rec, m.t_ns)
        with self._work:
            q = self._queues[name]
            before = q.dropped
            q.put((rec, m.t_ns))
            self.stats.dropped_behind += q.dropped - before
            self._work.notify()

    # ---- the localiser's thread

    def _next(self):
        """The next keyframe: vehicles in turn (round robin over those with work), or with `ready`
        the earliest ready one."""
        names = sorted(self._queues)
        if not names:
            return None
        if self.ready is not None:
            best = None
            for name in names:
                head = self._queues[name].peek()
                if head is not None and (best is None or (head[1], name) < (best[1][1], best[0])) \
                        and self.ready(name, *head):
                    best = (name, head)
            if best is None:
                return None
            return best[0], self._queues[best[0]].get()
        start = self._rr
        for i in range(len(names)):
            name = names[(start + i) % len(names)]
            item = self._queues[name].get()
            if item is not None:
                self._rr = (start + i + 1) % len(names)
                return name, item
        return None

    def notify(self) -> None:
        """Something `ready` depends on has changed: look at the queues again."""
        with self._work:
            self._work.notify_all()

    def send_plan(self, name: str, plan: Plan) -> bool:
        """A PLAN to a vehicle's current connection; False if it has none."""
        with self._lock:
            c = self._conn_of.get(name)
            if c is None or c.closed:
                return False
            c.send(MSG_PLAN, plan.to_bytes(), plan.due_ns)
            self.stats.plans_sent += 1
        self._wake()
        return True

    def clocks(self) -> dict[str, int]:
        with self._lock:
            return dict(self._clock)

    def _work_loop(self) -> None:
        while not self._stop.is_set():
            with self._work:
                item = self._next()
                while item is None and not self._stop.is_set():
                    self._work.wait(0.25)
                    item = self._next()
                if item is None:
                    return
                hello = self._hello[item[0]]
            name, (rec, _t_msg) = item
            try:
                ans = self.handle(hello, rec, _t_msg) if self.ready is not None else self.handle(hello, rec)
            except SflyError as exc:
                log.warning("ground station: %s keyframe %d: %s", name, rec.id, exc)
                ans = PoseUpdate(rec.id, rec.t_ns, POSE_REFUSED)
            if ans is None:
                continue
            with self._lock:
                c = self._conn_of.get(name)
                if c is not None and not c.closed:
                    c.send(MSG_POSE, ans.to_bytes(), ans.t_ns)
                    self.answered[name] = self.answered.get(name, 0) + 1
            self._wake()

    def summary(self) -> dict:
        s = self.stats
        return {"connections": s.connections, "vehicles": sorted(self._hello), "keyframes": s.keyframes,
                "answered": dict(self.answered), "dropped_behind": s.dropped_behind, "bad_hellos": s.bad_hellos,
                "bad_keyframes": s.bad_keyframes, "images": s.images, "bad_images": s.bad_images,
                "plans_sent": s.plans_sent, "unknown_vehicle": s.unknown_vehicle,
                "future_keyframes": s.future_keyframes, "stale_keyframes": s.stale_keyframes,
                "parser_drops": dict(s.parser_drops)}
