"""The run folder's recordings: ground truth as TUM, and a Rerun recording of poses,
setpoints and motor commands. Samples are kept in arrays during the run and written
once at the end (Rerun's columnar `send_columns`), so recording costs the loop little."""
from __future__ import annotations

import logging
from array import array
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


class Rows:
    """Samples of `cols` values each, kept flat in a typed array (8 bytes a value: an hour of
    100 Hz truth is 23 MB, where a list of tuples of Python floats took five times that).
    List-like (len, truth value, iteration over rows, append, clear); np.asarray gives (n, cols)."""

    def __init__(self, cols: int):
        self.cols = cols
        self._a = array("d")

    def append(self, row) -> None:
        if len(row) != self.cols:
            raise ValueError(f"a row of {len(row)} values where {self.cols} are kept")
        self._a.extend(map(float, row))

    def clear(self) -> None:
        del self._a[:]

    def __len__(self) -> int:
        return len(self._a) // self.cols

    def __bool__(self) -> bool:
        return len(self._a) > 0

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        a = np.frombuffer(self._a, dtype=float).reshape(-1, self.cols).copy() if self._a else np.zeros((0, self.cols))
        return a if dtype is None else a.astype(dtype)

    def __iter__(self):
        return iter(map(tuple, np.asarray(self)))


class VehicleRecord:
    def __init__(self, sysid: int, n_motors: int):
        self.sysid = sysid
        self.n_motors = n_motors
        self.truth = Rows(8)                  # t, px, py, pz, qw, qx, qy, qz
        self.motors = Rows(1 + n_motors)      # t, u1..un
        self.setpoints = Rows(4)              # t, x, y, z

    def add_truth(self, t_s: float, p_ned_m, q_wxyz) -> None:
        self.truth.append((t_s, *p_ned_m, *q_wxyz))

    def add_motors(self, t_s: float, u) -> None:
        self.motors.append((t_s, *u))

    def add_setpoint(self, t_s: float, p_ned_m) -> None:
        self.setpoints.append((t_s, *p_ned_m))

    def truth_array(self) -> np.ndarray:
        return np.asarray(self.truth)


def write_tum(path: Path, traj: np.ndarray, frame: str = "local NED") -> None:
    """TUM format: `timestamp tx ty tz qx qy qz qw` (what evo reads), from rows t, p, q_wxyz."""
    with open(path, "w") as f:
        f.write(f"# timestamp tx ty tz qx qy qz qw  ({frame}, metres; body FRD; simulation seconds)\n")
        for t, x, y, z, qw, qx, qy, qz in traj:
            f.write(f"{t:.6f} {x:.6f} {y:.6f} {z:.6f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}\n")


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
    """run.rrd, written as the run goes: camera frames (JPEG, RERUN_FRAME_HZ per camera) and
    streamed poses as they come; each vehicle's recorded columns at the end (`add_vehicles`)."""

    def __init__(self, path: Path, application: str = "sfly-hil"):
        import rerun as rr
        from common.clock import Every
        self.rr, self._every = rr, Every
        self.rec = rr.RecordingStream(application)
        self.rec.save(str(path))
        self.rec.log("world", rr.ViewCoordinates.FRD, static=True)      # local NED: x north, y east, z down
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

    def add_vehicles(self, records: list[VehicleRecord], offsets_ned_m: list[tuple]) -> None:
        rr, rec = self.rr, self.rec
        for r, off in zip(records, offsets_ned_m):
            name = f"world/vehicle{r.sysid}"
            truth = r.truth_array()
            if len(truth):
                times = rr.TimeColumn("sim_time", duration=truth[:, 0])
                pos = truth[:, 1:4] + np.asarray(off)
                quat_xyzw = truth[:, [5, 6, 7, 4]]
                rec.send_columns(name, indexes=[times],
                                 columns=rr.Transform3D.columns(translation=pos, quaternion=quat_xyzw))
                rec.log(f"{name}/body", rr.Boxes3D(half_sizes=[[0.25, 0.25, 0.05]]), static=True)
                rec.log(f"world/path{r.sysid}", rr.LineStrips3D([pos[::10]]), static=True)
            if r.setpoints:
                sp = np.array(r.setpoints)
                rec.send_columns(f"world/setpoint{r.sysid}", indexes=[rr.TimeColumn("sim_time", duration=sp[:, 0])],
                                 columns=rr.Points3D.columns(positions=sp[:, 1:4] + np.asarray(off)))
            if r.motors:
                mo = np.array(r.motors)
                for i in range(r.n_motors):
                    rec.send_columns(f"vehicle{r.sysid}/motors/m{i + 1}",
                                     indexes=[rr.TimeColumn("sim_time", duration=mo[:, 0])],
                                     columns=rr.Scalars.columns(scalars=mo[:, 1 + i]))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def write_rerun(path: Path, records: list[VehicleRecord], offsets_ned_m: list[tuple]) -> None:
    r = RunRecording(path)
    r.add_vehicles(records, offsets_ned_m)
    r.close()
