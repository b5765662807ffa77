"""EuRoC MAV ("ASL") data-set folders: the companion's data-set I/O (format code only).

The layout is the one the EuRoC MAV data sets are published in (Burri et al., "The EuRoC
micro aerial vehicle datasets", IJRR 2016), file by file and header by header, so that
third-party loaders (evo, OpenVINS, ORB-SLAM3, VINS, Kimera, Basalt, ...) read what
`EurocWriter` writes, and `EurocReader` reads the published sequences::

    DIR/
      groundtruth.tum                        sfly-hil addition (not in EuRoC): the ground truth as TUM
      mav0/
        body.yaml                            comment: ...
        cam0/data.csv                        #timestamp [ns],filename
        cam0/data/<t_ns>.png                 8-bit PNG named by its timestamp
        cam0/sensor.yaml                     sensor_type camera, T_BS, rate_hz, resolution, pinhole
                                             intrinsics [fu, fv, cu, cv], radial-tangential [k1, k2, p1, p2]
        cam1/...                             (stereo)
        imu0/data.csv                        #timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]
        imu0/sensor.yaml                     sensor_type imu, T_BS, rate_hz, noise densities, random walks
        state_groundtruth_estimate0/data.csv #timestamp, p_RS_R_x [m], ..., b_a_RS_S_z [m s^-2] (17 columns)
        state_groundtruth_estimate0/sensor.yaml

Frames. EuRoC's letters: R the reference (world) frame, S the sensor, B the body.
`p_RS_R` is the position of S in R, `q_RS` the rotation from S to R (Hamilton w, x, y, z),
`T_BS` the pose of S in B (row-major 4 x 4, p_B = T_BS p_S). In EuRoC, B is the IMU frame
(imu0 T_BS = identity) and the ground truth is the pose of B. What sfly-hil writes:

- R = the vehicle's local NED frame, as is (x north, y east, z DOWN). EuRoC's own worlds have
  z up (gravity along -z); nothing in the format says so, and evo or any SE(3)/Sim(3)
  (Umeyama) alignment does not care, but a 4-DoF position + yaw alignment against a z-up
  estimate (rpg_trajectory_evaluation's `posyaw`) cannot flip z: rotate one side first.
  The ground-truth sensor.yaml and body.yaml repeat this in their comments.
- B = the body frame FRD (x forward, y right, z down); the ground truth is its pose:
  q_RS is the project's body -> NED quaternion unchanged, v_RS_R the NED velocity, b_w/b_a
  the simulated IMU's true biases in its own axes.
- imu0 T_BS = the IMU in the body (identity for the simulated IMU at the centre of gravity,
  so S = B exactly as in EuRoC); imu0 rows are the IMU's readings in its own axes.
- camN T_BS = the project's T_body_camera, the camera frame being OpenCV's (x right, y down,
  z forward), which is also EuRoC's.
No axis or quaternion is converted on writing or on reading.

Time. Integer nanoseconds everywhere (the simulation's integer microseconds times 1000);
files carry them as integers, never through a float. groundtruth.tum writes seconds as
`<s>.<9 digits>`, exact to the nanosecond (tools.recorder.write_tum writes 6 decimals, i.e.
microseconds, and 6 digits on positions; it is not reused here). evo turns timestamps into
float seconds: exact to the ns for simulation times (below ~100 days), not for EuRoC's
epoch stamps (1.4e9 s, float64 steps of 0.24 us there); that is evo's limit, not the files'.

Images: 8-bit PNG, mono H x W as EuRoC, or H x W x 3 in OpenCV's BGR order (as cv2.imread
returns). Written by our own encoder (`encode_png`): every row PNG filter "Up", the filtered rows
deflated by zlib-ng with Huffman coding only (no string matching: a simulated sensor's noise
leaves little for it to find). Per 752 x 480 frame of the default world that takes ~2 ms and
~200 kB, where Pillow at compress_level 1 took ~20 ms and ~220 kB and OpenCV's imencode ~11-19
ms (level 0: 8 ms and 362 kB). The bytes are a function of the pixels alone (no time, no
encoder state). Read with Pillow (a dependency of matplotlib).

A writer made with `frame_queue=N` (N > 0) encodes and writes frames on its own thread behind
a queue of N frames: write_frame checks the frame, copies it and returns; it blocks while the
queue is full (back-pressure: nothing is dropped), and each frame's data.csv row is appended
once its PNG is on disk, in the order given. zlib releases the GIL, so the encoding overlaps
the caller's work. An encoding or disk error is raised by the next write_frame or by close().

Numbers are written with Python's shortest round-trip repr, so a reader gets back the very
float64 that was written. YAML floats always carry a '.' (PyYAML reads `1e-05` as a string).

Text quirks of published and third-party copies that the reader takes: CRLF line endings,
spaces after commas (the ground-truth header has them), a UTF-8 BOM, a trailing comma,
blank lines, the `%YAML:1.0` first line that pipelines built on older OpenCV FileStorage add
to the sensor.yaml files (the EuRoC release has none; PyYAML rejects it), OpenCV `!!opencv-matrix`
tags, and ground-truth files with only the 8 pose columns (velocity and biases are NaN then).
"""
from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

import numpy as np
import yaml

from common.errors import SflyError
from common.files import LineFile, atomic_write, cut_at_page

log = logging.getLogger(__name__)

CAM_HEADER = "#timestamp [ns],filename"
IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], "
             "q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
             "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
             "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
             "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]")
TUM_HEADER = ("# timestamp tx ty tz qx qy qz qw  (seconds, exact to the ns; local NED, metres; "
              "pose of the body FRD)")

IMU_DIR = "imu0"
GT_DIR = "state_groundtruth_estimate0"
TUM_NAME = "groundtruth.tum"
_CAM_NAME = re.compile(r"cam\d+")
MAX_IMAGE_PIXELS = 4096 * 4096      # a frame larger than any camera's is refused before it is decoded

BODY_COMMENT = "sfly-hil simulated AscTec FireFly hexacopter"
GT_COMMENT = ("sfly-hil simulation truth: pose of the body FRD in the local NED frame (z down, "
              "not up as in the EuRoC recordings)")
IMU_COMMENT = "sfly-hil simulated IMU"


class EurocError(SflyError):
    """A EuRoC folder or file is missing or malformed, or a writer was misused."""


# --------------------------------------------------------------------------- records

def _ns(t, what: str = "timestamp") -> int:
    if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, np.integer)):
        raise EurocError(f"{what} must be an integer number of nanoseconds, got {t!r}")
    return int(t)


def _vec(v, n: int, what: str) -> tuple[float, ...]:
    if isinstance(v, np.ndarray):
        v = v.reshape(-1).tolist()
    try:
        out = tuple(map(float, v))
    except (TypeError, ValueError):
        raise EurocError(f"{what} must be {n} numbers, got {v!r}") from None
    if len(out) != n:
        raise EurocError(f"{what} must be {n} numbers, got {len(out)}")
    return out


def _matrix4(m, what: str) -> np.ndarray:
    try:
        a = np.array(m, dtype=float)
    except (TypeError, ValueError):
        raise EurocError(f"{what} must be a 4 x 4 matrix of numbers") from None
    if a.shape != (4, 4):
        raise EurocError(f"{what} must be a 4 x 4 matrix, got shape {a.shape}")
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class ImuSample:
    """One imu0 row: the IMU's readings in its own axes (S)."""
    t_ns: int
    gyro_rps: tuple[float, float, float]      # w_RS_S [rad/s]
    accel_mps2: tuple[float, float, float]    # a_RS_S [m/s^2], specific force

    def __post_init__(self):
        object.__setattr__(self, "t_ns", _ns(self.t_ns))
        object.__setattr__(self, "gyro_rps", _vec(self.gyro_rps, 3, "gyro_rps"))
        object.__setattr__(self, "accel_mps2", _vec(self.accel_mps2, 3, "accel_mps2"))


@dataclass(frozen=True)
class GroundTruthSample:
    """One state_groundtruth_estimate0 row: the pose of B in R (see the module docstring)."""
    t_ns: int
    p: tuple[float, float, float]             # p_RS_R [m]
    q_wxyz: tuple[float, float, float, float]  # q_RS, S -> R, Hamilton
    v: tuple[float, float, float]             # v_RS_R [m/s]
    bg: tuple[float, float, float]            # b_w_RS_S [rad/s]
    ba: tuple[float, float, float]            # b_a_RS_S [m/s^2]

    def __post_init__(self):
        object.__setattr__(self, "t_ns", _ns(self.t_ns))
        for name, n in (("p", 3), ("q_wxyz", 4), ("v", 3), ("bg", 3), ("ba", 3)):
            object.__setattr__(self, name, _vec(getattr(self, name), n, name))


@dataclass(frozen=True, eq=False)
class CameraInfo:
    """A camN/sensor.yaml. T_BS = T_body_camera (camera frame OpenCV's: x right, y down, z forward)."""
    name: str                                 # folder name: cam0, cam1, ...
    width: int
    height: int
    rate_hz: float
    intrinsics: tuple[float, float, float, float]   # fu, fv, cu, cv [px]
    distortion: tuple[float, ...]             # k1, k2, p1, p2 for radial-tangential
    T_BS: np.ndarray
    comment: str = ""
    camera_model: str = "pinhole"
    distortion_model: str = "radial-tangential"

    def __post_init__(self):
        if not isinstance(self.name, str) or not _CAM_NAME.fullmatch(self.name):
            raise EurocError(f"camera name must be cam<N> (the EuRoC folder name), got {self.name!r}")
        for k in ("width", "height"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise EurocError(f"{self.name}: {k} must be a positive integer, got {v!r}")
            object.__setattr__(self, k, int(v))
        object.__setattr__(self, "rate_hz", float(self.rate_hz))
        object.__setattr__(self, "intrinsics", _vec(self.intrinsics, 4, f"{self.name} intrinsics"))
        object.__setattr__(self, "distortion", tuple(float(x) for x in self.distortion))
        object.__setattr__(self, "T_BS", _matrix4(self.T_BS, f"{self.name} T_BS"))

    def camera_matrix(self) -> np.ndarray:
        fu, fv, cu, cv = self.intrinsics
        return np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])

    def __eq__(self, other):
        if not isinstance(other, CameraInfo):
            return NotImplemented
        return (self.name, self.width, self.height, self.rate_hz, self.intrinsics, self.distortion,
                self.comment, self.camera_model, self.distortion_model) == (
                other.name, other.width, other.height, other.rate_hz, other.intrinsics,
                other.distortion, other.comment, other.camera_model, other.distortion_model) \
            and bool(np.array_equal(self.T_BS, other.T_BS))

    __hash__ = None


@dataclass(frozen=True, eq=False)
class ImuInfo:
    """imu0/sensor.yaml: Kalibr-style continuous-time noise figures."""
    rate_hz: float
    gyro_noise_density: float                 # rad / s / sqrt(Hz)
    gyro_random_walk: float                   # rad / s^2 / sqrt(Hz)
    accel_noise_density: float                # m / s^2 / sqrt(Hz)
    accel_random_walk: float                  # m / s^3 / sqrt(Hz)
    T_BS: np.ndarray = field(default_factory=lambda: np.eye(4))
    comment: str = IMU_COMMENT

    def __post_init__(self):
        for k in ("rate_hz", "gyro_noise_density", "gyro_random_walk", "accel_noise_density",
                  "accel_random_walk"):
            object.__setattr__(self, k, float(getattr(self, k)))
        object.__setattr__(self, "T_BS", _matrix4(self.T_BS, "imu0 T_BS"))

    def __eq__(self, other):
        if not isinstance(other, ImuInfo):
            return NotImplemented
        keys = ("rate_hz", "gyro_noise_density", "gyro_random_walk", "accel_noise_density",
                "accel_random_walk", "comment")
        return all(getattr(self, k) == getattr(other, k) for k in keys) \
            and bool(np.array_equal(self.T_BS, other.T_BS))

    __hash__ = None


# --------------------------------------------------------------------------- text helpers

def _num(x: float, what: str) -> str:
    """Shortest round-trip text of a float (CSV)."""
    x = float(x)
    if not math.isfinite(x):
        raise EurocError(f"{what}: {x} is not a finite number")
    return repr(x)


def _yaml_num(x: float, what: str) -> str:
    """A float PyYAML and OpenCV read back as the same float: always with a '.'."""
    s = _num(x, what)
    if "e" in s:
        mant, exp = s.split("e")
        if "." not in mant:
            mant += ".0"
        s = f"{mant}e{exp}"
    return s


def _yaml_rate(x: float, what: str) -> str:
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else _yaml_num(x, what)


_PLAIN = re.compile(r"[A-Za-z][A-Za-z0-9 ()._/+,-]*")
_YAML_WORDS = {"y", "n", "yes", "no", "true", "false", "on", "off", "null"}


def _yaml_str(s: str) -> str:
    if "\n" in s or "\r" in s:
        raise EurocError(f"a YAML comment must be one line, got {s!r}")
    if _PLAIN.fullmatch(s) and not s.endswith(" ") and s.lower() not in _YAML_WORDS:
        return s
    return json.dumps(s)      # a JSON string is a YAML double-quoted scalar


def _yaml_matrix(T: np.ndarray, what: str) -> str:
    rows = [", ".join(_yaml_num(v, what) for v in r) for r in T]
    return ("T_BS:\n  cols: 4\n  rows: 4\n  data: [" + ",\n         ".join(rows) + "]\n")


def ns_to_seconds_text(t_ns: int) -> str:
    """Exact decimal seconds of an integer ns timestamp: 1005000007 -> '1.005000007'."""
    t = _ns(t_ns)
    sign = "-" if t < 0 else ""
    s, f = divmod(abs(t), 1_000_000_000)
    return f"{sign}{s}.{f:09d}"


def seconds_text_to_ns(text: str) -> int:
    """Inverse of ns_to_seconds_text, exact for up to 9 decimals (no float on the way)."""
    m = re.fullmatch(r"([-+]?)([0-9]*)(?:\.([0-9]{0,9}))?", text.strip())
    if not m or not (m.group(2) or m.group(3)) or len(m.group(2)) > 10:
        raise EurocError(f"{text[:40]!r} is not a time in seconds with at most 9 decimals")
    ns = int(m.group(2) or 0) * 1_000_000_000 + int((m.group(3) or "").ljust(9, "0"))
    if ns > _INT64_MAX:
        raise EurocError(f"{text!r} seconds is beyond int64 nanoseconds")
    return -ns if m.group(1) == "-" else ns


# --------------------------------------------------------------------------- TUM

def write_tum_ns(path: Path, samples: Iterable[GroundTruthSample], header: str = TUM_HEADER) -> None:
    """TUM `timestamp tx ty tz qx qy qz qw` (what evo reads), ns-exact seconds."""
    with open(path, "w", newline="\n", encoding="ascii") as f:
        f.write(header.rstrip("\n") + "\n")
        f.writelines(_tum_row(s) for s in samples)


def _tum_row(s: GroundTruthSample) -> str:
    w, x, y, z = s.q_wxyz
    vals = (*s.p, x, y, z, w)
    return ns_to_seconds_text(s.t_ns) + " " + " ".join(_num(v, "pose") for v in vals) + "\n"


def read_tum_ns(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns int64 (N,), p (N, 3), q_wxyz (N, 4)) from a TUM file, timestamps exact to the ns."""
    ts, ps, qs = [], [], []
    for lineno, line in _lines(Path(path)):
        tok = line.split()
        if len(tok) != 8:
            raise EurocError(f"{path}:{lineno}: expected 8 space-separated fields "
                             f"(timestamp tx ty tz qx qy qz qw), got {len(tok)}")
        try:
            ts.append(seconds_text_to_ns(tok[0]))
        except EurocError:
            raise EurocError(f"{path}:{lineno}: timestamp {tok[0]!r} is not seconds with at most 9 "
                             "decimals") from None
        v = [_float(t, path, lineno, i + 2) for i, t in enumerate(tok[1:])]
        ps.append(v[0:3])
        qs.append([v[6], v[3], v[4], v[5]])
    return (np.array(ts, dtype=np.int64), np.array(ps, dtype=float).reshape(-1, 3),
            np.array(qs, dtype=float).reshape(-1, 4))


# --------------------------------------------------------------------------- writer

class _Stream:
    """One data.csv being appended to, with its timestamps kept strictly increasing."""

    def __init__(self, path: Path, header: str):
        self.path = path
        # whole lines (no padding comments: the published layout has none; see common.files)
        self.out = LineFile(path, header=header + "\n", pad_pages=False)
        self.out.create()
        self.last_ns: int | None = None
        self.count = 0

    def write(self, text: str) -> None:
        """Rows (text of whole lines) to the file now."""
        self.out.add(text)
        self.out.flush()

    def check_time(self, t_ns: int, what: str) -> None:
        if self.last_ns is not None and t_ns <= self.last_ns:
            raise EurocError(f"{what}: timestamp {t_ns} ns is not after the previous one "
                             f"({self.last_ns} ns)")
        self.last_ns = t_ns

    def close(self) -> None:
        self.out.close()


class EurocWriter:
    """Writes a EuRoC ASL folder as data arrives (see the module docstring for the layout).

    Frames, IMU and ground-truth rows go to disk as they are handed over (each call writes its
    data.csv rows, whole lines: common.files.LineFile); each PNG is written whole before its
    row; every sensor.yaml and body.yaml is written as soon as it is known (and again on
    close()). A process killed at any moment leaves a folder our reader and evo read to its
    last row. groundtruth.tum is written alongside the ground-truth data.csv, row for row.
    Usable as a context manager. Refuses a folder that already holds a mav0/.
    """

    def __init__(self, root: Path | str, *, imu: ImuInfo | None = None,
                 body_comment: str = BODY_COMMENT, groundtruth_comment: str = GT_COMMENT, frame_queue: int = 0):
        self.root = Path(root)
        self.mav0 = self.root / "mav0"
        if self.mav0.exists():
            raise EurocError(f"{self.mav0} exists: will not write a data set over another one")
        self.mav0.mkdir(parents=True)
        self._imu_info = imu
        self._body_comment = body_comment
        self._gt_comment = groundtruth_comment
        _yaml_str(body_comment)
        _yaml_str(groundtruth_comment)
        _write_text(self.mav0 / "body.yaml", _body_yaml(body_comment))   # each sensor.yaml too, when known:
        self._cameras: dict[str, CameraInfo] = {}
        self._cam_streams: dict[str, _Stream] = {}
        self._imu: _Stream | None = None
        self._gt: _Stream | None = None
        self._tum: LineFile | None = None
        self._closed = False
        self._frames = _FrameWriter(frame_queue) if frame_queue > 0 else None
        self.encode_s = 0.0                   # time spent encoding PNGs (on the writer's thread if any)
        self.encode_cpu_s = 0.0               # ... CPU time of the thread that encoded

    # ---- set-up

    def add_camera(self, info: CameraInfo) -> None:
        self._check_open()
        if not isinstance(info, CameraInfo):
            raise EurocError(f"add_camera takes a CameraInfo, got {type(info).__name__}")
        if info.name in self._cameras:
            raise EurocError(f"camera {info.name} was already added")
        R = info.T_BS[:3, :3]
        if not np.allclose(info.T_BS[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0:
            raise EurocError(f"{info.name} T_BS is not a rigid transform (rotation + translation)")
        _yaml_str(info.comment)
        d = self.mav0 / info.name
        (d / "data").mkdir(parents=True)
        self._cameras[info.name] = info
        self._cam_streams[info.name] = _Stream(d / "data.csv", CAM_HEADER)
        _write_text(d / "sensor.yaml", _camera_yaml(info))      # now: a killed recording still reads

    def set_imu_info(self, info: ImuInfo) -> None:
        self._check_open()
        if not isinstance(info, ImuInfo):
            raise EurocError(f"set_imu_info takes an ImuInfo, got {type(info).__name__}")
        _yaml_str(info.comment)
        self._imu_info = info
        if (self.mav0 / IMU_DIR).is_dir():
            _write_text(self.mav0 / IMU_DIR / "sensor.yaml", _imu_yaml(info))

    # ---- data

    def write_frame(self, cam_name: str, t_ns: int, image: np.ndarray) -> Path:
        """Writes camN/data/<t_ns>.png and appends its data.csv row; returns the PNG's path.

        image: uint8, height x width (mono, as EuRoC) or height x width x 3 in OpenCV's BGR
        order (what cv2.imread gives back for the file)."""
        self._check_open()
        if cam_name not in self._cameras:
            raise EurocError(f"no camera {cam_name!r} was added (cameras: {', '.join(self._cameras) or 'none'})")
        info = self._cameras[cam_name]
        stream = self._cam_streams[cam_name]
        t = _ns(t_ns, f"{cam_name} frame timestamp")
        if t < 0:
            raise EurocError(f"{cam_name}: frame timestamp {t} ns is negative")
        img = np.asarray(image)
        if img.dtype != np.uint8:
            raise EurocError(f"{cam_name}: image must be uint8, got {img.dtype}")
        if img.shape[:2] != (info.height, info.width) or img.ndim not in (2, 3) \
                or (img.ndim == 3 and img.shape[2] not in (1, 3)):
            raise EurocError(f"{cam_name}: image shape {img.shape} does not match the sensor.yaml "
                             f"resolution {info.width} x {info.height} (mono or 3 channels)")
        if self._frames is not None:
            self._frames.check()
        stream.check_time(t, cam_name)
        name = f"{t}.png"
        path = stream.path.parent / "data" / name
        if self._frames is not None:
            self._frames.put((self, stream, t, name, path, np.array(img, copy=True)))
        else:
            self._store_frame(stream, t, name, path, img)
        return path

    def _store_frame(self, stream: _Stream, t: int, name: str, path: Path, img: np.ndarray) -> None:
        import time
        w0, c0 = time.perf_counter(), time.thread_time()
        data = encode_png(img)
        self.encode_s += time.perf_counter() - w0
        self.encode_cpu_s += time.thread_time() - c0
        atomic_write(path, data, fsync=False)      # the PNG whole, then its row: a killed run lists only whole frames
        stream.write(f"{t},{name}\n")
        stream.count += 1

    def write_imu(self, samples: ImuSample | Iterable[ImuSample]) -> None:
        self._check_open()
        if isinstance(samples, ImuSample):
            samples = (samples,)
        if self._imu is None:
            (self.mav0 / IMU_DIR).mkdir()
            self._imu = _Stream(self.mav0 / IMU_DIR / "data.csv", IMU_HEADER)
            if self._imu_info is not None:
                _write_text(self.mav0 / IMU_DIR / "sensor.yaml", _imu_yaml(self._imu_info))
        out = io.StringIO()
        last, count = self._imu.last_ns, self._imu.count
        try:
            for s in samples:
                if not isinstance(s, ImuSample):
                    raise EurocError(f"write_imu takes ImuSample records, got {type(s).__name__}")
                self._imu.check_time(s.t_ns, IMU_DIR)
                out.write(f"{s.t_ns}," + ",".join(_num(v, f"imu0 at {s.t_ns} ns")
                                                 for v in (*s.gyro_rps, *s.accel_mps2)) + "\n")
                self._imu.count += 1
        except BaseException:
            self._imu.last_ns, self._imu.count = last, count    # nothing of this batch was written
            raise
        self._imu.write(out.getvalue())

    def write_groundtruth(self, samples: GroundTruthSample | Iterable[GroundTruthSample]) -> None:
        self._check_open()
        if isinstance(samples, GroundTruthSample):
            samples = (samples,)
        if self._gt is None:
            (self.mav0 / GT_DIR).mkdir()
            self._gt = _Stream(self.mav0 / GT_DIR / "data.csv", GT_HEADER)
            self._tum = LineFile(self.root / TUM_NAME, header=TUM_HEADER + "\n")
            _write_text(self.mav0 / GT_DIR / "sensor.yaml", _gt_yaml(self._gt_comment))
        rows, tum = io.StringIO(), io.StringIO()
        last, count = self._gt.last_ns, self._gt.count
        try:
            for s in samples:
                if not isinstance(s, GroundTruthSample):
                    raise EurocError(f"write_groundtruth takes GroundTruthSample records, "
                                     f"got {type(s).__name__}")
                self._gt.check_time(s.t_ns, GT_DIR)
                what = f"ground truth at {s.t_ns} ns"
                rows.write(f"{s.t_ns}," + ",".join(_num(v, what) for v in
                                                  (*s.p, *s.q_wxyz, *s.v, *s.bg, *s.ba)) + "\n")
                tum.write(_tum_row(s))
                self._gt.count += 1
        except BaseException:
            self._gt.last_ns, self._gt.count = last, count      # nothing of this batch was written
            raise
        self._gt.write(rows.getvalue())
        self._tum.add(tum.getvalue())
        self._tum.flush()

    # ---- end

    def close(self) -> None:
        """Closes the data.csv files and writes every sensor.yaml and body.yaml. Idempotent."""
        if self._closed:
            return
        self._closed = True
        error = self._frames.close() if self._frames is not None else None
        for s in (*self._cam_streams.values(), self._imu, self._gt):
            if s is not None:
                s.close()
        if self._tum is not None:
            self._tum.close()
        for info in self._cameras.values():
            _write_text(self.mav0 / info.name / "sensor.yaml", _camera_yaml(info))
        if self._imu is not None or self._imu_info is not None:
            if self._imu_info is None:
                raise EurocError(f"{self.mav0 / IMU_DIR}: IMU samples were written but no ImuInfo was "
                                 "given (its sensor.yaml needs the noise figures)")
            (self.mav0 / IMU_DIR).mkdir(exist_ok=True)
            _write_text(self.mav0 / IMU_DIR / "sensor.yaml", _imu_yaml(self._imu_info))
        if self._gt is not None:
            _write_text(self.mav0 / GT_DIR / "sensor.yaml", _gt_yaml(self._gt_comment))
        _write_text(self.mav0 / "body.yaml", _body_yaml(self._body_comment))
        if error is not None:
            raise error

    def _check_open(self) -> None:
        if self._closed:
            raise EurocError(f"{self.root}: the EuRoC writer is closed")

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _FrameWriter:
    """The writer thread of EurocWriter(frame_queue=N): frames in order, behind a bounded queue."""

    def __init__(self, size: int):
        import queue
        import threading
        self.q: queue.Queue = queue.Queue(maxsize=size)
        self.error: EurocError | None = None
        self.thread = threading.Thread(target=self._run, name="euroc-frames", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            job = self.q.get()
            if job is None:
                return
            if self.error is not None:
                continue                              # after a failure: drain, so the producer never blocks
            writer, stream, t, name, path, img = job
            try:
                writer._store_frame(stream, t, name, path, img)
            except Exception as exc:                  # noqa: BLE001 (handed to the caller's thread)
                self.error = EurocError(f"{path}: could not write the frame ({type(exc).__name__}: {exc})")

    def check(self) -> None:
        if self.error is not None:
            raise self.error

    def put(self, job) -> None:
        self.q.put(job)                               # blocks while the queue is full

    def close(self) -> EurocError | None:
        self.q.put(None)
        self.thread.join()
        return self.error


def _write_text(path: Path, text: str) -> None:
    """A whole file or none (a killed writer leaves the previous one or nothing)."""
    atomic_write(path, text, fsync=False)


def _camera_yaml(c: CameraInfo) -> str:
    w = f"{c.name} sensor.yaml"
    return ("# General sensor definitions.\n"
            "sensor_type: camera\n"
            f"comment: {_yaml_str(c.comment)}\n"
            "\n"
            "# Sensor extrinsics wrt. the body-frame.\n"
            "# sfly-hil: T_body_camera; body FRD, camera frame OpenCV's (x right, y down, z forward).\n"
            + _yaml_matrix(c.T_BS, w) +
            "\n"
            "# Camera specific definitions.\n"
            f"rate_hz: {_yaml_rate(c.rate_hz, w)}\n"
            f"resolution: [{c.width}, {c.height}]\n"
            f"camera_model: {_yaml_str(c.camera_model)}\n"
            f"intrinsics: [{', '.join(_yaml_num(v, w) for v in c.intrinsics)}] #fu, fv, cu, cv\n"
            f"distortion_model: {_yaml_str(c.distortion_model)}\n"
            f"distortion_coefficients: [{', '.join(_yaml_num(v, w) for v in c.distortion)}]\n")


def _imu_yaml(m: ImuInfo) -> str:
    w = "imu0 sensor.yaml"
    return ("#Default imu sensor yaml file\n"
            "sensor_type: imu\n"
            f"comment: {_yaml_str(m.comment)}\n"
            "\n"
            "# Sensor extrinsics wrt. the body-frame.\n"
            "# sfly-hil: the IMU in the body FRD.\n"
            + _yaml_matrix(m.T_BS, w) +
            f"rate_hz: {_yaml_rate(m.rate_hz, w)}\n"
            "\n"
            "# inertial sensor noise model parameters (static)\n"
            + "".join(f"{k}: {_yaml_num(v, w)}".ljust(40) + f"# {unit}\n" for k, v, unit in (
                ("gyroscope_noise_density", m.gyro_noise_density,
                 '[ rad / s / sqrt(Hz) ]   ( gyro "white noise" )'),
                ("gyroscope_random_walk", m.gyro_random_walk,
                 "[ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )"),
                ("accelerometer_noise_density", m.accel_noise_density,
                 '[ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )'),
                ("accelerometer_random_walk", m.accel_random_walk,
                 "[ m / s^3 / sqrt(Hz) ]   ( accel bias diffusion )"))))


def _gt_yaml(comment: str) -> str:
    return ("# General sensor definitions.\n"
            "sensor_type: visual-inertial\n"
            f"comment: {_yaml_str(comment)}\n"
            "# sfly-hil: p_RS_R, v_RS_R in the local NED frame R (x north, y east, z down); q_RS\n"
            "# Hamilton w, x, y, z from the body FRD to NED; b_w, b_a the simulated IMU's true biases.\n"
            "\n"
            "# Sensor extrinsics wrt. the body-frame. This is the transformation of the\n"
            "# tracking prima to the body frame.\n"
            + _yaml_matrix(np.eye(4), "ground-truth sensor.yaml"))


def _body_yaml(comment: str) -> str:
    return ("# sfly-hil: body frame B = body FRD (x forward, y right, z down) = the IMU frame imu0;\n"
            "# world frame R = the vehicle's local NED (z down). Time: simulation time, integer ns.\n"
            f"comment: {_yaml_str(comment)}\n")


# --------------------------------------------------------------------------- PNG

def _png_chunk(tag: bytes, data: bytes) -> bytes:
    import zlib
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


def encode_png(img: np.ndarray) -> bytes:
    """An 8-bit PNG of a mono (H x W) or BGR (H x W x 3) image: filter Up on every row, deflated
    by zlib-ng with Huffman coding only (see the module docstring for why, and what it costs)."""
    from zlib_ng import zlib_ng

    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    h, w = img.shape[:2]
    if img.ndim == 2:
        rows, colour_type = img, 0
    else:
        rows, colour_type = img[:, :, ::-1].reshape(h, w * 3), 2          # BGR -> RGB
    filtered = np.empty((h, rows.shape[1] + 1), np.uint8)
    filtered[:, 0] = 2                                                     # filter type Up
    filtered[0, 1:] = rows[0]                                              # (the row above the first is zeros)
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])                 # modulo 256
    z = zlib_ng.compressobj(1, zlib_ng.DEFLATED, 15, 9, zlib_ng.Z_HUFFMAN_ONLY)
    idat = z.compress(filtered) + z.flush()
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0))
            + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b""))


def load_image(path: Path | str) -> np.ndarray:
    """A EuRoC PNG as uint8: H x W for mono, H x W x 3 BGR for colour (as cv2.imread gives)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            if im.width * im.height > MAX_IMAGE_PIXELS:     # decoding allocates what the header says
                raise EurocError(f"{path}: a {im.width} x {im.height} image, more than {MAX_IMAGE_PIXELS} px")
            im.load()
            mode = im.mode
            if mode in ("L", "P", "1", "LA"):
                arr = np.asarray(im.convert("L"))
            elif mode in ("RGB", "RGBA"):
                arr = np.asarray(im.convert("RGB"))[:, :, ::-1]
            else:
                raise EurocError(f"{path}: a {mode} image, not an 8-bit mono or colour PNG")
    except FileNotFoundError:
        raise EurocError(f"{path}: missing PNG") from None
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as e:
        raise EurocError(f"{path}: not a readable image ({' '.join(str(e).split())[:200]})") from None
    return np.ascontiguousarray(arr, dtype=np.uint8)


# --------------------------------------------------------------------------- reader

def _lines(path: Path) -> Iterator[tuple[int, str]]:
    """(line number, stripped text) of the data lines: no blanks, no '#' comments; any line ending."""
    try:
        f = open(path, encoding="utf-8-sig", newline=None)  # noqa: SIM115 (with f below)
    except FileNotFoundError:
        raise EurocError(f"{path}: missing") from None
    except OSError as exc:
        raise EurocError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    lineno = 0
    with f:
        try:
            size = os.fstat(f.fileno()).st_size
            for lineno, line in enumerate(f, 1):
                s = line.strip()
                if s and not s.startswith("#"):
                    if cut_at_page(size, line):             # (only the last line can lack its newline)
                        log.warning("%s:%d: the last line is cut (its writer was killed): skipped", path, lineno)
                        return
                    yield lineno, s
        except UnicodeDecodeError:
            raise EurocError(f"{path}:{lineno + 1}: not UTF-8 text") from None


def _csv_rows(path: Path, counts: Sequence[int], what: str) -> Iterator[tuple[int, list[str]]]:
    for lineno, s in _lines(path):
        fields = [x.strip() for x in s.split(",")]
        if len(fields) > 1 and fields[-1] == "":
            fields.pop()                           # a trailing comma
        if len(fields) not in counts:
            raise EurocError(f"{path}:{lineno}: expected {what}, got {len(fields)} field"
                             f"{'s' if len(fields) != 1 else ''}")
        yield lineno, fields


_INT = re.compile(r"[-+]?[0-9]{1,19}")
_INT64_MAX = 2**63 - 1


def _int_ns(tok: str, path: Path, lineno: int) -> int:
    if not _INT.fullmatch(tok):
        raise EurocError(f"{path}:{lineno}: timestamp {tok[:40]!r} is not an integer number of nanoseconds")
    if abs(int(tok)) > _INT64_MAX:
        raise EurocError(f"{path}:{lineno}: timestamp {tok} ns is beyond int64")
    return int(tok)


def _float(tok: str, path: Path, lineno: int, col: int) -> float:
    try:
        return float(tok)
    except ValueError:
        raise EurocError(f"{path}:{lineno}: field {col} {tok!r} is not a number") from None


def _parse_table(path: Path, counts: Sequence[int], what: str, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns int64 (N,), values (N, width)) of a numeric data.csv; short rows padded with NaN."""
    ts, rows, linenos = [], [], []
    for lineno, f in _csv_rows(path, counts, what):
        ts.append(_int_ns(f[0], path, lineno))
        rows.append(f[1:] + ["nan"] * (width + 1 - len(f)))
        linenos.append(lineno)
    try:
        v = np.array([list(map(float, row)) for row in rows], dtype=float).reshape(-1, width)
    except ValueError:      # again, field by field, to name the culprit
        for lineno, row in zip(linenos, rows):
            for i, x in enumerate(row):
                _float(x, path, lineno, i + 2)
        raise
    return np.array(ts, dtype=np.int64), v


class _Loader(yaml.SafeLoader):
    """SafeLoader that also takes OpenCV's `!!opencv-matrix` (and other unknown tags) as plain nodes."""


def _construct_any(loader: yaml.Loader, suffix, node):
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_Loader.add_multi_constructor("tag:yaml.org,2002:opencv", _construct_any)
_Loader.add_multi_constructor("!", _construct_any)

_DIRECTIVE = re.compile(r"^%YAML\b.*$", re.MULTILINE)


def _load_yaml(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise EurocError(f"{path}: missing") from None
    except OSError as exc:
        raise EurocError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise EurocError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    text = _DIRECTIVE.sub("", text.replace("\r\n", "\n").replace("\r", "\n"))
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise EurocError(f"{path}{where}: not valid YAML ({problem})") from None
    except RecursionError:
        raise EurocError(f"{path}: YAML nested too deeply") from None
    if not isinstance(data, dict):
        raise EurocError(f"{path}: not a YAML mapping of sensor fields")
    return data


def _get(d: dict, key: str, path: Path):
    if key not in d:
        raise EurocError(f"{path}: no '{key}' field")
    return d[key]


def _yaml_floats(v, n: int | None, key: str, path: Path) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)):
        raise EurocError(f"{path}: '{key}' must be a list of numbers")
    try:
        out = tuple(float(x) for x in v)
    except (TypeError, ValueError, OverflowError):       # OverflowError: an integer beyond any float
        raise EurocError(f"{path}: '{key}' must be a list of numbers") from None
    if n is not None and len(out) != n:
        raise EurocError(f"{path}: '{key}' must have {n} numbers, has {len(out)}")
    return out


def _yaml_float(v, key: str, path: Path) -> float:
    try:
        return float(v)
    except (TypeError, ValueError, OverflowError):
        raise EurocError(f"{path}: '{key}' must be a number, got {v!r:.40}") from None


def _yaml_T_BS(d: dict, path: Path) -> np.ndarray:
    node = _get(d, "T_BS", path)
    if not isinstance(node, dict):
        raise EurocError(f"{path}: 'T_BS' must have rows, cols and data")
    rows, cols = _get(node, "rows", path), _get(node, "cols", path)
    data = _yaml_floats(_get(node, "data", path), None, "T_BS data", path)
    if (rows, cols) != (4, 4) or len(data) != 16:
        raise EurocError(f"{path}: T_BS must be 4 x 4 (16 numbers, row-major), got rows {rows}, "
                         f"cols {cols}, {len(data)} numbers")
    return np.array(data, dtype=float).reshape(4, 4)


def _read_camera_yaml(name: str, path: Path) -> CameraInfo:
    d = _load_yaml(path)
    res = _get(d, "resolution", path)
    if not (isinstance(res, (list, tuple)) and len(res) == 2 and all(isinstance(x, int) for x in res)):
        raise EurocError(f"{path}: 'resolution' must be [width, height] in pixels")
    try:
        return CameraInfo(
            name=name, width=res[0], height=res[1],
            rate_hz=_yaml_float(_get(d, "rate_hz", path), "rate_hz", path),
            intrinsics=_yaml_floats(_get(d, "intrinsics", path), 4, "intrinsics", path),
            distortion=_yaml_floats(d.get("distortion_coefficients", []), None,
                                    "distortion_coefficients", path),
            T_BS=_yaml_T_BS(d, path),
            comment=str(d.get("comment", "") or ""),
            camera_model=str(d.get("camera_model", "pinhole")),
            distortion_model=str(d.get("distortion_model", "radial-tangential")))
    except EurocError as e:
        if str(e).startswith(str(path)):
            raise
        raise EurocError(f"{path}: {e}") from None


def _read_imu_yaml(path: Path) -> ImuInfo:
    d = _load_yaml(path)
    f = {k: _yaml_float(_get(d, k, path), k, path) for k in (
        "rate_hz", "gyroscope_noise_density", "gyroscope_random_walk",
        "accelerometer_noise_density", "accelerometer_random_walk")}
    T = _yaml_T_BS(d, path) if "T_BS" in d else np.eye(4)
    return ImuInfo(rate_hz=f["rate_hz"], gyro_noise_density=f["gyroscope_noise_density"],
                   gyro_random_walk=f["gyroscope_random_walk"],
                   accel_noise_density=f["accelerometer_noise_density"],
                   accel_random_walk=f["accelerometer_random_walk"], T_BS=T,
                   comment=str(d.get("comment", "") or ""))


class EurocReader:
    """Reads a EuRoC ASL folder: the sequence folder (holding mav0/) or mav0/ itself.

    Opening checks the layout (a mav0/ with cam<N>/, imu0/ or state_groundtruth_estimate0/,
    each with its data.csv) and reads every camera's sensor.yaml; the data.csv files are read
    when asked for. Every problem is a one-line EurocError naming the file (and line).
    """

    def __init__(self, root: Path | str):
        root = Path(root)
        if not root.is_dir():
            raise EurocError(f"{root}: no such folder")
        if (root / "mav0").is_dir():
            mav0 = root / "mav0"
        elif root.name == "mav0" or (root / IMU_DIR).is_dir() or (root / "cam0").is_dir():
            mav0 = root
        else:
            raise EurocError(f"{root}: not a EuRoC ASL folder (no mav0/)")
        self.root = root
        self.mav0 = mav0
        cams = sorted((p for p in mav0.iterdir() if p.is_dir() and _CAM_NAME.fullmatch(p.name)),
                      key=lambda p: int(p.name[3:]))
        self._has_imu = (mav0 / IMU_DIR).is_dir()
        self._has_gt = (mav0 / GT_DIR).is_dir()
        if not cams and not self._has_imu and not self._has_gt:
            raise EurocError(f"{mav0}: not a EuRoC ASL folder (none of cam0/, {IMU_DIR}/, {GT_DIR}/)")
        for d in [*cams, *([mav0 / IMU_DIR] if self._has_imu else []),
                  *([mav0 / GT_DIR] if self._has_gt else [])]:
            if not (d / "data.csv").is_file():
                raise EurocError(f"{d / 'data.csv'}: missing (every EuRoC sensor folder has one)")
        self.cameras: dict[str, CameraInfo] = {
            p.name: _read_camera_yaml(p.name, p / "sensor.yaml") for p in cams}
        self._imu_info: ImuInfo | None | bool = False

    # ---- cameras

    def _cam_dir(self, cam_name: str) -> Path:
        if cam_name not in self.cameras:
            raise EurocError(f"{self.mav0}: no camera {cam_name!r} "
                             f"(cameras: {', '.join(self.cameras) or 'none'})")
        return self.mav0 / cam_name

    def frames(self, cam_name: str) -> Iterator[tuple[int, Path]]:
        """(t_ns, PNG path) per data.csv row, in file order; a missing PNG is an error."""
        d = self._cam_dir(cam_name)
        csv_path = d / "data.csv"
        for lineno, (t_tok, name) in _csv_rows(csv_path, (2,), "2 fields (timestamp [ns], filename)"):
            t = _int_ns(t_tok, csv_path, lineno)
            png = d / "data" / name
            try:
                present = png.is_file()
            except OSError as exc:                          # a name too long, ...
                raise EurocError(f"{csv_path}:{lineno}: {name[:40]!r}: {exc.strerror or exc}") from None
            if not present:
                raise EurocError(f"{csv_path}:{lineno}: {png} is missing (frame at {t} ns)")
            yield t, png

    @staticmethod
    def load(path: Path | str) -> np.ndarray:
        """The frame's image, uint8 (H x W mono; H x W x 3 BGR for colour)."""
        return load_image(path)

    # ---- IMU

    @property
    def imu_info(self) -> ImuInfo | None:
        """imu0/sensor.yaml, or None when the data set has no imu0/sensor.yaml."""
        if self._imu_info is False:
            p = self.mav0 / IMU_DIR / "sensor.yaml"
            self._imu_info = _read_imu_yaml(p) if p.is_file() else None
        return self._imu_info

    def _imu_csv(self) -> Path:
        if not self._has_imu:
            raise EurocError(f"{self.mav0}: no {IMU_DIR}/data.csv")
        return self.mav0 / IMU_DIR / "data.csv"

    def imu_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_ns int64 (N,), gyro rad/s (N, 3), accel m/s^2 (N, 3))."""
        path = self._imu_csv()
        t, v = _parse_table(path, (7,), "7 fields (timestamp [ns], w_RS_S xyz, a_RS_S xyz)", 6)
        return t, v[:, 0:3], v[:, 3:6]

    def imu(self) -> list[ImuSample]:
        t, g, a = self.imu_arrays()
        return [ImuSample(int(ti), tuple(gi), tuple(ai)) for ti, gi, ai in zip(t, g.tolist(), a.tolist())]

    # ---- ground truth

    def groundtruth_arrays(self) -> dict[str, np.ndarray]:
        """t_ns int64 (N,), p (N, 3), q_wxyz (N, 4), v, bg, ba (N, 3; NaN in 8-column files)."""
        if not self._has_gt:
            raise EurocError(f"{self.mav0}: no {GT_DIR}/data.csv")
        path = self.mav0 / GT_DIR / "data.csv"
        t, v = _parse_table(path, (17, 8), "17 fields (timestamp, p xyz, q wxyz, v xyz, b_w xyz, "
                                           "b_a xyz) or the 8 pose fields", 16)
        return {"t_ns": t, "p": v[:, 0:3], "q_wxyz": v[:, 3:7],
                "v": v[:, 7:10], "bg": v[:, 10:13], "ba": v[:, 13:16]}

    def groundtruth(self) -> list[GroundTruthSample]:
        a = self.groundtruth_arrays()
        rows = zip(a["t_ns"], a["p"].tolist(), a["q_wxyz"].tolist(), a["v"].tolist(),
                   a["bg"].tolist(), a["ba"].tolist())
        return [GroundTruthSample(int(t), tuple(p), tuple(q), tuple(v), tuple(bg), tuple(ba))
                for t, p, q, v, bg, ba in rows]
