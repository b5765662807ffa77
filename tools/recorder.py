"""The run folder's recordings: ground truth as TUM, and a Rerun recording of poses,
setpoints and motor commands.

With a run folder, samples go to their files as they come: groundtruth.tum a second of rows at a
time (whole lines only, so a killed run leaves a file evo reads to its last line), run.rrd 20 s
of Rerun columns at a time (`send_columns`; fewer, larger chunks keep the recording's footer
index small). What stays in memory is bounded: a decimated
copy of each series for the figures (Rows with a cap) and the summary's running figures
(HoverStats, the altitudes). Without a run folder the record is the only copy and is kept whole."""
from __future__ import annotations

import logging
import math
from array import array
from pathlib import Path

import numpy as np

from common.files import LineFile, atomic_write

log = logging.getLogger(__name__)

FIGURE_ROWS = 8192          # the rows of each series kept for the figures when the files hold the rest
FLUSH_S = 1.0               # how much of the run a flush to groundtruth.tum carries
RERUN_FLUSH_S = 20.0        # ... and to run.rrd: each send_columns is a chunk, and a recording keeps an
                            # index entry per chunk in memory for its footer (~0.5 kB: measured 0.27 MB
                            # a vehicle-minute with 1 s chunks, 0.035 MB with 10 s)


class Rows:
    """Samples of `cols` values each, kept flat in a typed array (8 bytes a value: an hour of
    100 Hz truth is 23 MB, where a list of tuples of Python floats took five times that).
    List-like (len, truth value, iteration over rows, append, clear); np.asarray gives (n, cols).

    `cap`: at most that many rows are kept: when full, every second row is dropped and from then
    on only every second sample is kept (and so on), so the rows stay evenly spaced over the
    whole run at a resolution that halves as the run doubles."""

    def __init__(self, cols: int, cap: int | None = None):
        if cap is not None and cap < 2:
            raise ValueError(f"a cap of {cap} rows: at least 2")
        self.cols = cols
        self.cap = cap
        self.stride = 1             # every stride-th sample is kept
        self._seen = 0
        self._a = array("d")

    def append(self, row) -> None:
        if len(row) != self.cols:
            raise ValueError(f"a row of {len(row)} values where {self.cols} are kept")
        seen, self._seen = self._seen, self._seen + 1
        if seen % self.stride:
            return
        self._a.extend(map(float, row))
        if self.cap is not None and len(self._a) >= self.cap * self.cols:
            kept = np.frombuffer(self._a, dtype=float).reshape(-1, self.cols)[::2].tobytes()
            self._a = array("d")
            self._a.frombytes(kept)
            self.stride *= 2

    def clear(self) -> None:
        del self._a[:]
        self._seen, self.stride = 0, 1

    def __len__(self) -> int:
        return len(self._a) // self.cols

    def __bool__(self) -> bool:
        return len(self._a) > 0

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        a = np.frombuffer(self._a, dtype=float).reshape(-1, self.cols).copy() if self._a else np.zeros((0, self.cols))
        return a if dtype is None else a.astype(dtype)

    def __iter__(self):
        return iter(map(tuple, np.asarray(self)))


class HoverStats:
    """hover_stats() as the samples come, in constant memory: the longest run of an unchanged
    setpoint (by its count of setpoints, the first of equals), and the RMS error of the truth
    samples from 3 s after its first setpoint to its last; None unless that is 5 s or more.

    Truth is recorded before the setpoint of the same moment reaches the pilot, so a truth sample
    after the run's last setpoint waits (`_pending`) for the next one; samples more than 1 s
    older than the newest are summed into one (a setpoint is never a second late)."""

    SETTLE_S = 3.0
    MIN_S = 5.0
    SAME_M = 1e-6
    PENDING_S = 1.0

    def __init__(self):
        self._best = None           # (transitions, t_first, t_last, target, n, sum_h2, sum_v2)
        self._run = None            # [transitions, t_first, t_last, target, prev, n, sum_h2, sum_v2]
        self._pending: list = []    # [t_max, n, sum_h2, sum_v2], oldest first

    def setpoint(self, t_s: float, p_ned_m) -> None:
        p = (float(p_ned_m[0]), float(p_ned_m[1]), float(p_ned_m[2]))
        r = self._run
        if r is not None and all(abs(a - b) < self.SAME_M for a, b in zip(p, r[4])):
            r[0] += 1
            r[2] = t_s
            r[4] = p
            keep = []
            for e in self._pending:
                if e[0] <= t_s:
                    r[5] += e[1]
                    r[6] += e[2]
                    r[7] += e[3]
                else:
                    keep.append(e)
            self._pending = keep
            return
        self._best = self._better(self._best, r)
        self._run = [0, t_s, t_s, p, p, 0, 0.0, 0.0]
        self._pending = []

    def truth(self, t_s: float, p_ned_m) -> None:
        r = self._run
        if r is None or t_s < r[1] + self.SETTLE_S:
            return
        dx, dy, dz = p_ned_m[0] - r[3][0], p_ned_m[1] - r[3][1], p_ned_m[2] - r[3][2]
        h2, v2 = dx * dx + dy * dy, dz * dz
        if t_s <= r[2]:
            r[5] += 1
            r[6] += h2
            r[7] += v2
            return
        pend = self._pending
        pend.append([t_s, 1, h2, v2])
        if len(pend) > 2 and pend[1][0] < t_s - self.PENDING_S:
            a, b = pend[0], pend.pop(1)
            a[0], a[1], a[2], a[3] = b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]

    @staticmethod
    def _better(best, run):
        if run is None or (best is not None and run[0] <= best[0]):
            return best
        return (run[0], run[1], run[2], run[3], run[5], run[6], run[7])

    def result(self) -> dict | None:
        best = self._better(self._best, self._run)
        if best is None:
            return None
        _, t_first, t_last, target, n, h2, v2 = best
        t0, t1 = t_first + self.SETTLE_S, t_last
        if t1 - t0 < self.MIN_S:
            return None
        return {"from_s": round(float(t0), 2), "to_s": round(float(t1), 2),
                "target_ned_m": [round(float(x), 3) for x in target],
                "rms_horizontal_m": math.sqrt(h2 / n) if n else math.nan,
                "rms_vertical_m": math.sqrt(v2 / n) if n else math.nan}


class VehicleRecord:
    """One vehicle's truth (100 Hz), motor commands and setpoints.

    `folder`: stream truth to folder/groundtruth.tum; `recording` (a RunRecording): stream the
    three series to run.rrd, at `offset_ned_m` in the world. With either, the in-memory series
    are decimated copies of at most FIGURE_ROWS rows (for the figures); truth_array() reads the
    whole truth back from the file. Call close() at the end of the run."""

    def __init__(self, sysid: int, n_motors: int, *, folder: Path | None = None, recording=None,
                 offset_ned_m=(0.0, 0.0, 0.0)):
        self.sysid = sysid
        self.n_motors = n_motors
        streamed = folder is not None or recording is not None
        cap = FIGURE_ROWS if streamed else None
        self.truth = Rows(8, cap)                   # t, px, py, pz, qw, qx, qy, qz
        self.motors = Rows(1 + n_motors, cap)       # t, u1..un
        self.setpoints = Rows(4, cap)               # t, x, y, z
        self.hover = HoverStats()
        self.samples = 0                            # truth samples recorded
        self.max_altitude_m = -math.inf
        self.final_altitude_m = math.nan
        self.tum = TumWriter(Path(folder) / "groundtruth.tum") if folder is not None else None
        self.recording = recording
        self.offset_ned_m = tuple(float(x) for x in offset_ned_m)
        self._rr = (Rows(8), Rows(1 + n_motors), Rows(4)) if recording is not None else None
        self._flush_at_s = FLUSH_S
        self._rr_flush_at_s = RERUN_FLUSH_S

    def add_truth(self, t_s: float, p_ned_m, q_wxyz) -> None:
        row = (t_s, p_ned_m[0], p_ned_m[1], p_ned_m[2], q_wxyz[0], q_wxyz[1], q_wxyz[2], q_wxyz[3])
        self.truth.append(row)
        self.samples += 1
        alt = -float(p_ned_m[2])
        self.max_altitude_m = max(self.max_altitude_m, alt)
        self.final_altitude_m = alt
        self.hover.truth(t_s, p_ned_m)
        if self.tum is not None:
            self.tum.add(row)
        if self._rr is not None:
            self._rr[0].append(row)
        if t_s >= self._flush_at_s:
            self._flush_at_s = t_s + FLUSH_S
            rerun = t_s >= self._rr_flush_at_s
            if rerun:
                self._rr_flush_at_s = t_s + RERUN_FLUSH_S
            self.flush(rerun=rerun)

    def add_motors(self, t_s: float, u) -> None:
        self.motors.append((t_s, *u))
        if self._rr is not None:
            self._rr[1].append((t_s, *u))

    def add_setpoint(self, t_s: float, p_ned_m) -> None:
        self.setpoints.append((t_s, *p_ned_m))
        self.hover.setpoint(t_s, p_ned_m)
        if self._rr is not None:
            self._rr[2].append((t_s, *p_ned_m))

    def flush(self, rerun: bool = True) -> None:
        """What has come so far to groundtruth.tum and (`rerun`) run.rrd."""
        if self.tum is not None:
            self.tum.flush()
        if rerun and self._rr is not None:
            truth, motors, setpoints = (np.asarray(r) for r in self._rr)
            for r in self._rr:
                r.clear()
            self.recording.vehicle_columns(self.sysid, self.offset_ned_m, truth, motors, setpoints)
            self.recording.flush()

    def close(self) -> None:
        """Flush, close groundtruth.tum, and give run.rrd the vehicle's path and body."""
        self.flush()
        if self.tum is not None:
            self.tum.close()
        if self.recording is not None and self.truth:
            self.recording.vehicle_path(self.sysid, self.offset_ned_m, np.asarray(self.truth))

    def truth_array(self) -> np.ndarray:
        """Every truth sample: from groundtruth.tum when it is streamed there, else from memory."""
        if self.tum is None:
            return np.asarray(self.truth)
        self.tum.flush()
        return read_tum(self.tum.path) if self.tum.path.exists() else np.zeros((0, 8))


class TumWriter:
    """A TUM file written as the samples come (rows t, p, q_wxyz), in whole lines (common.files.
    LineFile): a process killed at any moment leaves a file evo reads to its last line."""

    def __init__(self, path: Path, frame: str = "local NED"):
        self.path = Path(path)
        self.header = f"# timestamp tx ty tz qx qy qz qw  ({frame}, metres; body FRD; simulation seconds)\n"
        self._file = LineFile(self.path, header=self.header)

    @property
    def rows(self) -> int:
        return self._file.lines

    def add(self, row) -> None:
        t, x, y, z, qw, qx, qy, qz = row
        self._file.add(f"{t:.6f} {x:.6f} {y:.6f} {z:.6f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}\n")

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def write_tum(path: Path, traj: np.ndarray, frame: str = "local NED") -> None:
    """TUM format: `timestamp tx ty tz qx qy qz qw` (what evo reads), from rows t, p, q_wxyz
    (whole lines only, as TumWriter; a header alone when there are no rows)."""
    w = TumWriter(path, frame)
    if not len(traj):
        atomic_write(Path(path), w.header)
        return
    for i, row in enumerate(traj):
        w.add(row)
        if i % 1000 == 999:
            w.flush()
    w.close()


def read_tum(path: Path) -> np.ndarray:
    """Rows t, p_ned, q_wxyz from a TUM file."""
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)          # "input contained no data": handled below
        data = np.loadtxt(path, comments="#", ndmin=2)
    if data.size == 0:
        return np.zeros((0, 8))                    # a header alone: no estimate (e.g. never aligned)
    return np.column_stack([data[:, 0:4], data[:, 7], data[:, 4:7]])


RERUN_FRAME_HZ = 5          # camera frames in run.rrd: each camera at 5 Hz, JPEG, so an hour stays a few hundred MB


class RunRecording:
    """run.rrd, written as the run goes: camera frames (JPEG, RERUN_FRAME_HZ per camera), poses,
    and each vehicle's series a stretch at a time (`vehicle_columns`, from VehicleRecord.flush)."""

    def __init__(self, path: Path, application: str = "sfly-hil"):
        import rerun as rr
        from common.clock import Every
        self.rr, self._every = rr, Every
        self.rec = rr.RecordingStream(application)
        # logged before the file is opened (the stream keeps it until then): the SDK's first log
        # takes a quarter of a second, and a run folder with files in it is a run under way
        self.rec.log("world", rr.ViewCoordinates.FRD, static=True)      # local NED: x north, y east, z down
        self.rec.save(str(path))
        self._frame_due: dict[str, Every] = {}
        self._pose_due: dict[str, Every] = {}
        self.frames = 0

    def add_camera(self, vehicle_entity: str, spec) -> None:
        """A camera (airframes.spec.CameraSpec) fixed to a vehicle: pinhole and T_body_camera, static."""
        rr = self.rr
        entity = f"{vehicle_entity}/{spec.name}"
        K = [[spec.fx, 0, spec.cx], [0, spec.fy, spec.cy], [0, 0, 1]]
        self.rec.log(entity, rr.Pinhole(image_from_camera=K, resolution=[spec.width_px, spec.height_px],
                                        camera_xyz=rr.ViewCoordinates.RDF), static=True)
        T = np.array(spec.T_body_camera, dtype=float)
        self.rec.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        self._frame_due[entity] = self._every(RERUN_FRAME_HZ)

    def frame(self, vehicle_entity: str, camera: str, t_ns: int, image: np.ndarray) -> None:
        entity = f"{vehicle_entity}/{camera}"
        due = self._frame_due.get(entity)
        if due is None or not due.due(t_ns // 1000):
            return
        import cv2
        ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
        if ok:
            self.rec.set_time("sim_time", duration=t_ns * 1e-9)
            self.rec.log(entity, self.rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
            self.frames += 1

    def pose(self, vehicle_entity: str, t_us: int, p_ned, q_wxyz, rate_hz: float = 50.0) -> None:
        due = self._pose_due.setdefault(vehicle_entity, self._every(rate_hz))
        if due.due(t_us):
            self.rec.set_time("sim_time", duration=t_us * 1e-6)
            q = q_wxyz
            self.rec.log(vehicle_entity, self.rr.Transform3D(translation=p_ned, quaternion=[q[1], q[2], q[3], q[0]]))

    def vehicle_columns(self, sysid: int, offset_ned_m, truth: np.ndarray, motors: np.ndarray,
                        setpoints: np.ndarray) -> None:
        """A stretch of one vehicle's series (rows as VehicleRecord keeps them) as Rerun columns:
        its pose at world/vehicleN, setpoints at world/setpointN, motors at vehicleN/motors/mK."""
        rr, rec, off = self.rr, self.rec, np.asarray(offset_ned_m, dtype=float)
        if len(truth):
            rec.send_columns(f"world/vehicle{sysid}", indexes=[rr.TimeColumn("sim_time", duration=truth[:, 0])],
                             columns=rr.Transform3D.columns(translation=truth[:, 1:4] + off,
                                                            quaternion=truth[:, [5, 6, 7, 4]]))
        if len(setpoints):
            rec.send_columns(f"world/setpoint{sysid}", indexes=[rr.TimeColumn("sim_time", duration=setpoints[:, 0])],
                             columns=rr.Points3D.columns(positions=setpoints[:, 1:4] + off))
        if len(motors):
            times = rr.TimeColumn("sim_time", duration=motors[:, 0])
            for i in range(motors.shape[1] - 1):
                rec.send_columns(f"vehicle{sysid}/motors/m{i + 1}", indexes=[times],
                                 columns=rr.Scalars.columns(scalars=motors[:, 1 + i]))

    def vehicle_path(self, sysid: int, offset_ned_m, truth: np.ndarray) -> None:
        """The vehicle's body and its whole path (static), from truth rows evenly spaced over the run."""
        rr, rec = self.rr, self.rec
        pos = truth[:, 1:4] + np.asarray(offset_ned_m, dtype=float)
        step = max(1, len(pos) // 4096)
        rec.log(f"world/vehicle{sysid}/body", rr.Boxes3D(half_sizes=[[0.25, 0.25, 0.05]]), static=True)
        rec.log(f"world/path{sysid}", rr.LineStrips3D([pos[::step]]), static=True)

    def add_vehicles(self, records: list[VehicleRecord], offsets_ned_m: list[tuple]) -> None:
        """Records kept whole in memory (no streaming), written at once."""
        for r, off in zip(records, offsets_ned_m):
            truth = r.truth_array()
            self.vehicle_columns(r.sysid, off, truth, np.asarray(r.motors), np.asarray(r.setpoints))
            if len(truth):
                self.vehicle_path(r.sysid, off, truth)

    def flush(self) -> None:
        """Wait until what was logged is in the file. Without it, the SDK's queue to its encoder
        grows when the run logs faster than it encodes (measured: +0.4 MB a vehicle-minute)."""
        self.rec.flush()

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def write_rerun(path: Path, records: list[VehicleRecord], offsets_ned_m: list[tuple]) -> None:
    r = RunRecording(path)
    r.add_vehicles(records, offsets_ned_m)
    r.close()
