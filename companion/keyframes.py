"""The VO's keyframes as the companion hands them on: to a recording (`mav0/vo0/` beside the
EuRoC sensors) and, in a mission, over the ground link to the ground station.

A keyframe leaves the companion once the VO's local bundle adjustment no longer moves it
(it has fallen out of the window), or at the end of the run. What it carries is what the
ground station needs for place recognition, loop closure and mapping, and nothing the
ground station could not have from the air:

- its pose in the VO's own world (the first keyframe's camera frame, up to scale) and the
  6x6 covariance of (rotation, translation) of T_cam_world, as the VO estimated it;
- its features: pixel positions in the raw (distorted) cam0 image, ORB descriptors, and the
  VO map point each one measures (-1: none); the VO's tracked corners come first, extra
  ORB corners for place recognition after them;
- the 3-D positions (VO world, VO units) of the map points it measures;
- IMU metadata: the gyro's rotation since the previous keyframe (R_cam_this_cam_prev, the
  paper's lesson: it predicts matches), and the mean specific force in the body frame
  around the keyframe (gravity's direction: the ground station's maps are gravity-aligned).

`KeyframeRecord.to_bytes()` is an uncompressed NumPy `.npz` (no pickles) with a format
version; `from_bytes` checks every field's shape and type and raises KeyframeError in one
line. On disk (`KeyframeFolderWriter`):

    mav0/vo0/sensor.yaml        what this is, the camera, the format version
    mav0/vo0/data.csv           every cam0 frame: #timestamp [ns],state,p_x,p_y,p_z,q_w,q_x,q_y,q_z
                                (T_world_cam0 in the VO world; NaN pose while not tracking)
    mav0/vo0/keyframes.csv      #timestamp [ns],id,filename   (one row per keyframe, in order)
    mav0/vo0/keyframes/<id>.npz one KeyframeRecord each
"""
from __future__ import annotations

import io
import math
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import SflyError

FORMAT_VERSION = 1
FOLDER = "vo0"


class KeyframeError(SflyError):
    """A keyframe record or folder that cannot be read (wrong version, shapes, types, files)."""


@dataclass(frozen=True)
class KeyframeRecord:
    vehicle: str                  # the vehicle's data folder name (mav1, ...)
    id: int                       # the VO's keyframe id (increasing)
    t_ns: int                     # simulation time of its cam0 frame
    camera: str                   # cam0
    T_world_cam: np.ndarray       # (4, 4) float64, VO world, VO units
    cov: np.ndarray               # (6, 6) float64, (rotation rad, translation VO units) of T_cam_world
    px: np.ndarray                # (M, 2) float32 raw pixels
    desc: np.ndarray              # (M, 32) uint8 ORB
    point_ids: np.ndarray         # (M,) int64, -1 none
    points_id: np.ndarray         # (K,) int64, sorted unique ids of the map points measured
    points_X: np.ndarray          # (K, 3) float64, VO world
    prev_id: int = -1             # keyframe the gyro rotation links to (-1 none)
    R_cam_prev: np.ndarray | None = None    # (3, 3) R_cam_this_cam_prev from the gyro
    gyro_dt_s: float = 0.0
    accel_body_mps2: np.ndarray | None = None   # (3,) mean specific force, body FRD, around t_ns

    def __post_init__(self):
        _check(self)

    @property
    def n_features(self) -> int:
        return len(self.px)

    def point_positions(self) -> np.ndarray:
        """(M, 3) map point per feature, NaN where the feature has none."""
        out = np.full((len(self.px), 3), np.nan)
        has = self.point_ids >= 0
        k = np.searchsorted(self.points_id, self.point_ids[has])
        out[has] = self.points_X[k]
        return out

    def to_bytes(self) -> bytes:
        arrays = dict(version=np.int64(FORMAT_VERSION), vehicle=np.array(self.vehicle), id=np.int64(self.id),
                      t_ns=np.int64(self.t_ns), camera=np.array(self.camera), T_world_cam=self.T_world_cam,
                      cov=self.cov, px=self.px, desc=self.desc, point_ids=self.point_ids, points_id=self.points_id,
                      points_X=self.points_X, prev_id=np.int64(self.prev_id), gyro_dt_s=np.float64(self.gyro_dt_s))
        if self.R_cam_prev is not None:
            arrays["R_cam_prev"] = self.R_cam_prev
        if self.accel_body_mps2 is not None:
            arrays["accel_body_mps2"] = self.accel_body_mps2
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, what: str = "keyframe") -> KeyframeRecord:
        try:
            _check_archive(data)
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                f = {k: z[k] for k in z.files}
        except Exception as exc:                    # zipfile, ValueError, EOFError: not an npz we wrote
            raise KeyframeError(f"{what}: not a keyframe record ({type(exc).__name__}: {exc})") from None
        try:
            version = int(f["version"])
            if version != FORMAT_VERSION:
                raise KeyframeError(f"{what}: keyframe format version {version}, this reads {FORMAT_VERSION}")
            return cls(vehicle=str(f["vehicle"]), id=int(f["id"]), t_ns=int(f["t_ns"]), camera=str(f["camera"]),
                       T_world_cam=f["T_world_cam"], cov=f["cov"], px=f["px"], desc=f["desc"],
                       point_ids=f["point_ids"], points_id=f["points_id"], points_X=f["points_X"],
                       prev_id=int(f["prev_id"]), R_cam_prev=f.get("R_cam_prev"), gyro_dt_s=float(f["gyro_dt_s"]),
                       accel_body_mps2=f.get("accel_body_mps2"))
        except KeyError as exc:
            raise KeyframeError(f"{what}: keyframe record has no field {exc}") from None
        except (TypeError, ValueError, OverflowError) as exc:       # OverflowError: int(inf)
            raise KeyframeError(f"{what}: {exc}") from None


def _check_archive(data: bytes) -> None:
    """ValueError unless the record unpacks to no more than its own size, as np.savez's stored
    members do: a compressed member of a few kB may unpack to gigabytes, and numpy allocates
    what an array header claims before it reads a byte of it."""
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        members = zf.infolist()
        if sum(m.file_size for m in members) > len(data):
            raise ValueError(f"its members unpack to more than its {len(data)} bytes")
        for m in members:
            with zf.open(m) as f:
                version = np.lib.format.read_magic(f)
                if version not in ((1, 0), (2, 0)):
                    raise ValueError(f"{m.filename}: npy format version {version}")
                fmt = np.lib.format
                shape, _, dtype = (fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0)(f)
                if math.prod(shape) * dtype.itemsize > m.file_size:
                    raise ValueError(f"{m.filename}: an array of shape {shape} in {m.file_size} bytes")


def _check(r: KeyframeRecord) -> None:
    def arr(name, shape, kinds):
        a = getattr(r, name)
        if not isinstance(a, np.ndarray) or a.dtype.kind not in kinds:
            raise KeyframeError(f"keyframe {r.id}: {name} must be an array of kind {kinds}, got "
                                f"{type(a).__name__} {getattr(a, 'dtype', '')}")
        if len(shape) != a.ndim or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            raise KeyframeError(f"keyframe {r.id}: {name} has shape {a.shape}, expected "
                                f"{tuple('N' if s is None else s for s in shape)}")
        return a
    if r.t_ns < 0:
        raise KeyframeError(f"keyframe {r.id}: negative timestamp {r.t_ns}")
    T = arr("T_world_cam", (4, 4), "f")
    arr("cov", (6, 6), "f")
    px = arr("px", (None, 2), "f")
    desc = arr("desc", (None, 32), "u")
    pid = arr("point_ids", (None,), "i")
    ids = arr("points_id", (None,), "i")
    X = arr("points_X", (None, 3), "f")
    if not (len(px) == len(desc) == len(pid)):
        raise KeyframeError(f"keyframe {r.id}: {len(px)} pixels, {len(desc)} descriptors, {len(pid)} point ids")
    if len(ids) != len(X):
        raise KeyframeError(f"keyframe {r.id}: {len(ids)} point ids but {len(X)} positions")
    if len(ids) > 1 and np.any(np.diff(ids) <= 0):
        raise KeyframeError(f"keyframe {r.id}: point ids not sorted and unique")
    used = pid[pid >= 0]
    if len(used) and (len(ids) == 0 or not np.all(np.isin(used, ids))):
        raise KeyframeError(f"keyframe {r.id}: a feature names a map point the record does not hold")
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(X)) and np.all(np.isfinite(px))):
        raise KeyframeError(f"keyframe {r.id}: non-finite pose, pixel or point")
    if not np.allclose(T[3], (0, 0, 0, 1)) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise KeyframeError(f"keyframe {r.id}: T_world_cam is not a rigid transform")
    if r.R_cam_prev is not None:
        arr("R_cam_prev", (3, 3), "f")
    if r.accel_body_mps2 is not None:
        arr("accel_body_mps2", (3,), "f")
    if not math.isfinite(r.gyro_dt_s):
        raise KeyframeError(f"keyframe {r.id}: gyro_dt_s is not finite")


# ---------------------------------------------------------------------------------------
# on disk
# ---------------------------------------------------------------------------------------

_SENSOR_YAML = """\
# sfly-hil: the companion's monocular VO on {camera}: per-frame poses (data.csv) and keyframes
# (keyframes.csv, keyframes/<id>.npz). Poses are T_world_{camera} in the VO's world (its first
# keyframe's camera frame), in VO units (up to scale). Format: docs/formats.md.
sensor_type: visual_odometry
camera: {camera}
format_version: {version}
"""


class KeyframeFolderWriter:
    """`mav0/vo0/` of a EuRoC folder: frame poses and keyframes, appended as they come."""

    def __init__(self, mav0: Path | str, camera: str = "cam0"):
        self.root = Path(mav0) / FOLDER
        (self.root / "keyframes").mkdir(parents=True, exist_ok=True)
        (self.root / "sensor.yaml").write_text(_SENSOR_YAML.format(camera=camera, version=FORMAT_VERSION))
        self._poses = open(self.root / "data.csv", "w")
        self._poses.write("#timestamp [ns],state,p_x,p_y,p_z,q_w,q_x,q_y,q_z\n")
        self._kfs = open(self.root / "keyframes.csv", "w")
        self._kfs.write("#timestamp [ns],id,filename\n")
        self.keyframes = 0

    def write_pose(self, t_ns: int, state: str, T_world_cam: np.ndarray | None) -> None:
        from common.rotations import dcm_to_quat
        if T_world_cam is None:
            vals = [math.nan] * 7
        else:
            q = dcm_to_quat(T_world_cam[:3, :3])
            vals = [*T_world_cam[:3, 3], *q]
        self._poses.write(f"{t_ns},{state}," + ",".join(f"{v:.9g}" for v in vals) + "\n")

    def write_keyframe(self, rec: KeyframeRecord) -> None:
        name = f"{rec.id}.npz"
        tmp = self.root / "keyframes" / (name + ".part")
        tmp.write_bytes(rec.to_bytes())
        tmp.replace(self.root / "keyframes" / name)        # whole or absent
        self._kfs.write(f"{rec.t_ns},{rec.id},{name}\n")
        self._kfs.flush()
        self.keyframes += 1

    def close(self) -> None:
        self._poses.close()
        self._kfs.close()


def read_keyframes(mav0: Path | str, vehicle: str | None = None) -> Iterator[KeyframeRecord]:
    """The keyframes of a `mav0/vo0/` folder, in order (an iterator: a stage takes one)."""
    root = Path(mav0) / FOLDER
    index = root / "keyframes.csv"
    if not index.is_file():
        raise KeyframeError(f"{Path(mav0)}: no VO keyframes ({index} is missing)")
    for lineno, line in enumerate(index.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split(",")
        if len(parts) != 3:
            raise KeyframeError(f"{index}:{lineno}: expected 3 fields, got {len(parts)}")
        path = root / "keyframes" / parts[2].strip()
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise KeyframeError(f"{index}:{lineno}: {path}: {exc.strerror or exc}") from None
        rec = KeyframeRecord.from_bytes(data, str(path))
        if vehicle is not None and rec.vehicle != vehicle:
            rec = _renamed(rec, vehicle)
        yield rec


def _renamed(rec: KeyframeRecord, vehicle: str) -> KeyframeRecord:
    import dataclasses
    return dataclasses.replace(rec, vehicle=vehicle)


def read_frame_poses(mav0: Path | str) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(t_ns (N,), state per frame, T_world_cam (N, 4, 4) with NaN where not tracking) of `vo0/data.csv`."""
    from common.rotations import quat_to_dcm
    path = Path(mav0) / FOLDER / "data.csv"
    if not path.is_file():
        raise KeyframeError(f"{Path(mav0)}: no VO poses ({path} is missing)")
    ts, states, Ts = [], [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split(",")
        if len(parts) != 9:
            raise KeyframeError(f"{path}:{lineno}: expected 9 fields, got {len(parts)}")
        try:
            t = int(parts[0])
            v = np.array([float(x) for x in parts[2:]])
        except ValueError:
            raise KeyframeError(f"{path}:{lineno}: not a number") from None
        T = np.full((4, 4), np.nan)
        if np.all(np.isfinite(v)):
            T = np.eye(4)
            T[:3, :3] = quat_to_dcm(v[3:] / np.linalg.norm(v[3:]))
            T[:3, 3] = v[:3]
        ts.append(t)
        states.append(parts[1])
        Ts.append(T)
    return np.array(ts, np.int64), states, np.array(Ts).reshape(-1, 4, 4)


# ---------------------------------------------------------------------------------------
# from the VO
# ---------------------------------------------------------------------------------------

def record_from_vo(vo, kf, vehicle: str, *, extra_px: np.ndarray | None = None, extra_desc: np.ndarray | None = None,
                   accel_body_mps2: np.ndarray | None = None, cov: np.ndarray | None = None,
                   camera: str = "cam0") -> KeyframeRecord:
    """A KeyframeRecord of companion.vo.VisualOdometry's keyframe `kf` as the VO holds it now:
    its described features (with their map points) first, then the extra ORB corners given; `cov`
    the covariance the VO gave its frame (VoResult.cov)."""
    has = kf.has_desc
    px = kf.px[has].astype(np.float32)
    desc = kf.desc[has]
    pids = kf.point_ids[has].astype(np.int64)
    pids = np.where(np.isin(pids, np.fromiter(vo.points.keys(), np.int64, len(vo.points))), pids, -1)
    if extra_px is not None and len(extra_px):
        px = np.vstack([px, np.asarray(extra_px, np.float32).reshape(-1, 2)])
        desc = np.vstack([desc, np.asarray(extra_desc, np.uint8).reshape(-1, 32)])
        pids = np.concatenate([pids, np.full(len(extra_px), -1, np.int64)])
    ids = np.unique(pids[pids >= 0])
    X = np.array([vo.points[int(i)].X for i in ids], float).reshape(-1, 3)
    T = np.eye(4)
    T[:3, :3] = kf.R_cw.T
    T[:3, 3] = kf.center
    cov = np.asarray(cov, float) if cov is not None and np.all(np.isfinite(cov)) else np.full((6, 6), np.nan)
    return KeyframeRecord(vehicle=vehicle, id=int(kf.id), t_ns=int(kf.t_ns), camera=camera, T_world_cam=T, cov=cov,
                          px=px, desc=desc, point_ids=pids, points_id=ids, points_X=X, prev_id=int(kf.gyro_prev_id),
                          R_cam_prev=None if kf.R_gyro_prev is None else np.asarray(kf.R_gyro_prev, float),
                          gyro_dt_s=float(kf.gyro_dt_s),
                          accel_body_mps2=None if accel_body_mps2 is None else np.asarray(accel_body_mps2, float))
