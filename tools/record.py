"""`sfly record`: fly surveys over a world and write EuRoC ASL data sets, one per vehicle.

One vehicle (`record`): it takes off on motion capture, a survey node on the companion link
flies its survey path in offboard mode (translation, rotation, altitude change), the bridge's
camera rig renders the airframe's cameras at their rates (sensor effects included) into the
EuRoC writer and run.rrd, and the IMU readings the bridge sent to the FCU (noise and bias walk
included) are written at 200 Hz (each row the mean of the HIL-rate readings since the previous
one, as an IMU's own decimation filter does, so the noise densities in sensor.yaml hold) beside
the ground truth. Timestamps are simulation time in ns. The ground truth is in the world frame
(vehicle 1's local NED): a vehicle's own local NED plus its pad's offset.

Onboard VO (`OnboardVo`): the companion's VisualOdometry runs on the cam0 frames as it does in
flight (companion.vision_nav: the same camera model, configuration and gyro samples - the
200 Hz IMU rows, the means of the readings the bridge sends, as the FCU's HIGHRES_IMU carries
them - a frame waiting until the IMU covers its stamp) and writes `mav0/vo0/`
(companion.keyframes): every frame's pose, and each keyframe once nothing in the VO changes it
any more (out of the local bundle adjustment's window and of the span in which new points
are still triangulated against old keyframes), the rest at the end, with ~1000 extra ORB
corners for place recognition, the mean specific force over +-0.5 s and the frame's pose
covariance. The flight is on motion capture: the VO's output goes to the files only.

Team (`record_team`, `sfly record --vehicles N`): N vehicles fly companion.survey.team_paths
(together covering the area; each path loops through its start, every pair crosses). Each
vehicle is simulated alone in a process of its own, built exactly as tools.sim.Simulation
builds vehicle k of a fleet (its pad offset, its seeds sc.seed * 1000 + k for the sensors and
+ 500 for the cameras), so its data are what it would record flying with the others; the
vehicles never interact in the simulation. Output: DIR/mav1/..., DIR/mav2/..., each a EuRoC
folder (mav0/cam0, cam1, cam2, imu0, state_groundtruth_estimate0, vo0) with groundtruth.tum and
run.rrd, and DIR/record.json (the paths in the world frame, each vehicle's summary). The files
are the same bit for bit whatever the number of worker processes (run.rrd aside: Rerun stamps
its recordings). A vehicle whose process fails stops the recording with one line naming it.

Where the time goes: the render (~20 ms per nadir view, accepted as it is), the exposure and
noise (~8 ms per frame), the physics and autopilot at 1 kHz, the VO; PNG encoding (~2-3 ms,
companion.euroc.encode_png) runs on the EuRoC writer's thread. `python -m tools.bench.record`
measures it.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from airframes.spec import Airframe, CameraSpec
from common.clock import Every
from common.config import PlanStep, Scenario
from common.errors import SflyError
from common.files import atomic_write, write_manifest
from common.links import memory_pair
from common.mavlink_io import MavEndpoint
from companion.euroc import CameraInfo, EurocWriter, GroundTruthSample, ImuInfo, ImuSample
from companion.survey import (ObstacleHeights, SurveyNode, SurveyPath, TeamSurvey, in_world, survey_path, team_paths,
                              track_crossings)
from tools.recorder import RunRecording

log = logging.getLogger(__name__)

IMU_RATE_HZ = 200
GT_RATE_HZ = 200
START_S = 8.0                    # the survey node takes over this long after the start (take-off at 1.5 s)
TEAM_START_S = 6.0               # ... in a team recording (the take-off's 3 m hold is reached by 5 s)
FRAME_QUEUE = 16                 # frames the EuRoC writer's thread may be behind
EXTRA_ORB = 1000                 # ORB corners per keyframe for place recognition
ACCEL_SPAN_NS = 500_000_000      # the keyframe's specific force: the mean over +- this
GT_COMMENT = ("sfly-hil simulation truth: pose of the body FRD in the world frame, vehicle 1's local NED "
              "(z down, not up as in the EuRoC recordings)")


class RecordError(SflyError):
    """A recording that cannot be made as asked, or a vehicle whose recording failed."""


def camera_info(spec: CameraSpec) -> CameraInfo:
    return CameraInfo(spec.name, spec.width_px, spec.height_px, spec.rate_hz, (spec.fx, spec.fy, spec.cx, spec.cy),
                      tuple(spec.dist), np.array(spec.T_body_camera, dtype=float),
                      f"sfly-hil {spec.name}: simulated, rendered by exact ray casting of the world's height field")


def imu_info(af: Airframe) -> ImuInfo:
    n = af.sensors.imu
    return ImuInfo(IMU_RATE_HZ, n.gyro_noise_density, n.gyro_random_walk, n.accel_noise_density, n.accel_random_walk,
                   np.eye(4), "sfly-hil imu0: simulated, ADIS16448 figures (EuRoC), at the CG")


# ------------------------------------------------------------------------------- onboard VO

class OnboardVo:
    """The companion's VO on one camera, fed as companion.vision_nav feeds it, writing vo0/."""

    def __init__(self, camera: CameraSpec, mav0: Path, vehicle: str, *, extra_orb: int = EXTRA_ORB,
                 imu_history_s: float = 2.0):
        from companion.keyframes import KeyframeFolderWriter
        from companion.vision_nav import camera_pinhole, default_vo_config
        from companion.vo import VisualOdometry
        T = np.asarray(camera.T_body_camera, dtype=float)
        self.camera = camera
        self.vehicle = vehicle
        self.vo = VisualOdometry(camera_pinhole(camera), T[:3, :3], default_vo_config())
        self.writer = KeyframeFolderWriter(mav0, camera.name)
        # the extra corners are the place-recognition features (groundstation.place.features): the
        # companion's own ORB (patch 19, 4 levels), as the vocabulary was trained on and as a
        # ground-station query extracts them; OpenCV's default ORB (patch 31) describes other patches
        from companion.vo.features import Describer
        self.orb = Describer(extra_orb) if extra_orb > 0 else None
        n = int(imu_history_s * IMU_RATE_HZ) + 8
        self._imu_t: deque[int] = deque(maxlen=n)
        self._imu_g: deque = deque(maxlen=n)
        self._imu_a: deque = deque(maxlen=n)
        self._frames: deque = deque()                 # (t_ns, image) waiting for the IMU to cover them
        self._pending: dict[int, dict] = {}           # keyframe id -> what its record needs besides the VO
        self._ref: tuple[int, np.ndarray] | None = None   # the VO's initialisation reference frame
        self._next_kf = 0                             # the next keyframe id to take in
        # a keyframe is final once out of the BA window and of the candidates' triangulation span
        cfg = self.vo.cfg
        self._settle = max(cfg.window, cfg.candidate_max_keyframes + 1)

    def on_imu(self, t_ns: int, gyro_rps, accel_mps2) -> None:
        self._imu_t.append(int(t_ns))
        self._imu_g.append(tuple(gyro_rps))
        self._imu_a.append(tuple(accel_mps2))
        self._drain()
        self._accel_ready(final=False)
        self._emit(final=False)

    def on_frame(self, t_ns: int, image: np.ndarray) -> None:
        """A frame; it is processed at the first IMU sample at or after its stamp (on_imu)."""
        self._frames.append((int(t_ns), image))

    def _drain(self) -> None:
        while self._frames and self._imu_t and self._imu_t[-1] >= self._frames[0][0]:
            self._process(*self._frames.popleft())

    def _process(self, t_ns: int, image: np.ndarray) -> None:
        vo = self.vo
        t_arr = np.fromiter(self._imu_t, dtype=np.int64, count=len(self._imu_t))
        g_arr = np.array(self._imu_g, dtype=float).reshape(-1, 3)
        res = vo.process(t_ns, image, t_arr if len(t_arr) else None, g_arr if len(t_arr) else None)
        self.writer.write_pose(t_ns, res.state.value, res.T_wc)
        if not vo.keyframes:
            # the VO's two-view start makes its reference frame keyframe 0: keep that frame
            # (what the VO itself keeps of it) for its extra corners
            ref = getattr(vo, "_ref", None)
            if ref is not None:
                self._ref = (ref["t"], ref["img"])
        newest = max(vo.keyframes) if vo.keyframes else -1
        for kid in range(self._next_kf, newest + 1):
            kf = vo.keyframes.get(kid)
            if kf is None:
                continue
            img = image if kf.t_ns == t_ns else (self._ref[1] if self._ref and self._ref[0] == kf.t_ns else None)
            px = desc = None
            if img is not None and self.orb is not None:
                p_orb, d = self.orb.detect_and_describe(img)
                if len(p_orb):
                    px, desc = p_orb, d
            self._pending[kid] = {"t_ns": kf.t_ns, "px": px, "desc": desc, "accel": None,
                                  "cov": res.cov if kf.t_ns == t_ns else None}
        self._next_kf = max(self._next_kf, newest + 1)
        if vo.keyframes:
            self._ref = None

    def _accel_ready(self, final: bool) -> None:
        if not self._imu_t:
            return
        t_last = self._imu_t[-1]
        for rec in self._pending.values():
            if rec["accel"] is None and (final or t_last >= rec["t_ns"] + ACCEL_SPAN_NS):
                t = np.fromiter(self._imu_t, dtype=np.int64, count=len(self._imu_t))
                sel = np.abs(t - rec["t_ns"]) <= ACCEL_SPAN_NS
                if sel.any():
                    rec["accel"] = np.array(self._imu_a, dtype=float)[sel].mean(axis=0)
                elif final:
                    rec["accel"] = False                  # no IMU around it: the record carries none

    def _emit(self, final: bool) -> None:
        from companion.keyframes import record_from_vo
        if not self._pending:
            return
        oldest_live = self._next_kf - self._settle          # (the VO numbers its keyframes 0, 1, 2, ...)
        for kid in sorted(self._pending):
            rec = self._pending[kid]
            if not final and (kid >= oldest_live or rec["accel"] is None):
                break                                     # in order: the next ones are newer still
            accel = rec["accel"] if isinstance(rec["accel"], np.ndarray) else None
            self.writer.write_keyframe(record_from_vo(self.vo, self.vo.keyframes[kid], self.vehicle,
                                                      extra_px=rec["px"], extra_desc=rec["desc"],
                                                      accel_body_mps2=accel, cov=rec["cov"],
                                                      camera=self.camera.name))
            del self._pending[kid]

    def close(self) -> dict:
        """The frames left (with the gyro there is), every keyframe not yet written; vo0/ closed."""
        while self._frames:
            self._process(*self._frames.popleft())
        self._accel_ready(final=True)
        self._emit(final=True)
        self.writer.close()
        return self.vo.summary() | {"keyframes_written": self.writer.keyframes}


# ------------------------------------------------------------------------------- one vehicle

def _one_vehicle_simulation(sc: Scenario, sysid: int, world):
    """tools.sim.Simulation with vehicle `sysid` alone, built as Simulation builds vehicle `sysid`
    of a fleet (the same pad offset, the same seeds), so what it records is what it would record
    flying with the others (they never interact)."""
    from tools.sim import Simulation

    class OneVehicle(Simulation):
        def _build_vehicle(self, i: int):
            return super()._build_vehicle(sysid - 1)

    return OneVehicle(sc, gcs_url=None, speed=0, world=world)


def record(out: Path, *, seed: int = 1, duration_s: float | None = None, stereo: bool = True,
           scenario: Scenario | None = None, path: SurveyPath | None = None, world: str | None = None,
           sysid: int = 1, vo: bool = False, terrain=None, stop_after_survey: bool = False,
           render_threads: int | None = None, start_s: float = START_S, path_seed: int | None = None,
           finish_folder: bool = True) -> dict:
    """Fly `path` (default: the seeded survey, planned clear of the world's structures) with vehicle
    `sysid` over the scenario's world (default: the firefighter area) and write the EuRoC folder
    `out`, with the onboard VO's vo0/ if `vo`. `path` is in the vehicle's local NED; the survey
    node takes over at `start_s`.
    The cameras are the bridge's (bridge.camera_rig): exposure, saturation, noise, motion blur and
    the camera-IMU time offset as the airframe has them. `terrain`: the world already built.
    `path_seed`: the default survey's seed if not `seed` (the world and the sensors keep `seed`).
    `stop_after_survey`: end once the survey node hands back (no landing) unless duration_s says."""
    from bridge.worldgen import scenario_world

    t_start = time.monotonic()
    base = scenario or Scenario()
    world_name = world or base.world or "firefighter"
    if terrain is None:
        terrain = scenario_world(world_name, seed, base.world_margin_m)
    if path is None:
        path = survey_path(seed if path_seed is None else path_seed,
                           heights=ObstacleHeights(terrain) if terrain is not None else None)
    if render_threads is not None:
        from bridge.camera import set_render_threads
        set_render_threads(render_threads)
    end_s = start_s + path.duration_s() + 2.0
    names = tuple(c.name for c in _airframe(base).cameras if stereo or c.name == "cam0")
    sc = dataclasses.replace(base, seed=seed, vehicles=1, world=world_name, cameras=names,
                             plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 3.0), PlanStep(end_s + 1.0, "land")))
    total_s = duration_s if duration_s is not None else end_s + 10.0
    sim = _one_vehicle_simulation(sc, sysid, terrain)
    v = sim.vehicles[0]
    offset = np.asarray(v.offset_ned_m, dtype=float)
    a, b = memory_pair("survey")
    v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1), internal=True)
    node = SurveyNode(MavEndpoint(a, sysid=v.sysid, compid=191), v.sysid, path, start_after_s=start_s)

    af = sim.airframe
    imu_due, gt_due = Every(IMU_RATE_HZ), Every(GT_RATE_HZ)
    writer = EurocWriter(out, imu=imu_info(af), groundtruth_comment=GT_COMMENT, frame_queue=FRAME_QUEUE)
    rrd = RunRecording(out / "run.rrd", "sfly-hil-record")
    entity = f"world/vehicle{v.sysid}"
    prof = _Profile()
    for s in sim.camera_specs:
        writer.add_camera(camera_info(s))
        rrd.add_camera(entity, s)
    if v.cameras is not None:
        for m in v.cameras.models:                    # time the render and the sensor stage apart
            m.capture = prof.timed("capture", m.capture)
            m.expose = prof.timed("sensor", m.expose)
    onboard = OnboardVo(next(s for s in sim.camera_specs if s.name == "cam0"), writer.mav0, out.name) \
        if vo and sim.camera_specs else None
    v.cameras.add_sink(prof.timed("write", lambda f: writer.write_frame(f.camera, f.t_ns, f.image)))
    v.cameras.add_sink(prof.timed("rrd", lambda f: rrd.frame(entity, f.camera, f.t_ns, f.image)))
    if onboard is not None:
        v.cameras.add_sink(lambda f: onboard.on_frame(f.t_ns, f.image) if f.camera == "cam0" else None)
    vo_in = prof.timed("vo", onboard.on_imu) if onboard is not None else None
    imu_rows, gt_rows = [], []
    acc_n, acc_t_us, acc_g, acc_a = 0, 0, np.zeros(3), np.zeros(3)     # HIL-rate readings since the last row
    pose_due = Every(50.0)                        # run.rrd's pose rate (RunRecording.pose's default)
    per_row = max(1, sc.hil_rate_hz // IMU_RATE_HZ)
    t0, cpu0 = time.monotonic(), time.process_time()
    step_us = 1_000_000 // sc.hil_rate_hz
    vo_summary = None
    done_at_us = None
    try:
        while sim.t_us < total_s * 1e6:
            if stop_after_survey and duration_s is None and done_at_us is not None and sim.t_us >= done_at_us:
                break
            w0, c0 = time.perf_counter(), time.thread_time()
            sim.run((sim.t_us + step_us) * 1e-6)
            prof.add("sim", time.perf_counter() - w0, time.thread_time() - c0)
            node.spin()
            if node.done and done_at_us is None:
                done_at_us = sim.t_us + 500_000
            v.frames.take_all()                       # no in-process companion here: the writer is a sink
            t_us = v.bridge.t_us - step_us          # the state and IMU of the exchange just made
            st, imu = v.bridge.state, v.bridge.last_imu
            if imu is not None:
                acc_n += 1
                acc_t_us += imu.t_us
                acc_g += imu.gyro_frd_rps
                acc_a += imu.accel_frd_mps2
            if imu_due.due(t_us):
                if acc_n >= per_row:                        # (the first interval is partial: dropped)
                    # the mean of the HIL-rate readings since the last row (an IMU's own decimation
                    # filter), stamped at their mean time: the noise density stays what sensor.yaml says
                    row = ImuSample(round(acc_t_us * 1000 / acc_n), tuple(acc_g / acc_n), tuple(acc_a / acc_n))
                    imu_rows.append(row)
                    if onboard is not None:
                        vo_in(row.t_ns, row.gyro_rps, row.accel_mps2)
                acc_n, acc_t_us, acc_g, acc_a = 0, 0, np.zeros(3), np.zeros(3)
            if gt_due.due(t_us):
                gt_rows.append(GroundTruthSample(t_us * 1000, tuple(st.p_ned_m + offset), tuple(st.q_wxyz),
                                                 tuple(st.v_ned_mps), tuple(v.bridge.imu.bias_gyro_rps),
                                                 tuple(v.bridge.imu.bias_accel_mps2)))
            if pose_due.due(t_us):
                rrd.pose(entity, t_us, st.p_ned_m + offset, st.q_wxyz)
            if len(imu_rows) >= 1000:
                writer.write_imu(imu_rows)
                imu_rows = []
            if len(gt_rows) >= 1000:
                writer.write_groundtruth(gt_rows)
                gt_rows = []
    finally:
        if imu_rows:
            writer.write_imu(imu_rows)
        if gt_rows:
            writer.write_groundtruth(gt_rows)
        if onboard is not None:
            vo_summary = prof.timed("vo", onboard.close)()
        prof.timed("close", writer.close)()
        rrd.close()
    wall = time.monotonic() - t0
    length = float(np.sum(np.linalg.norm(np.diff(path.waypoints[:, :3], axis=0), axis=1)))
    # the simulation step holds the cameras (render, sensor, and the sinks: the writer's hand-over,
    # rrd, the VO's queue): what is left of it is the physics and the autopilot
    stages = prof.figures({"render": ("capture",), "sensor": ("sensor",), "vo": ("vo",),
                           "write": ("write", "close"), "rrd": ("rrd",), "physics_fcu": ("sim",)},
                          minus={"render": ("sensor",), "physics_fcu": ("capture", "write", "rrd")})
    stages["encode (writer thread)"] = (round(writer.encode_s, 3), round(writer.encode_cpu_s, 3))
    timing = {"total_s": time.monotonic() - t_start, "setup_s": t0 - t_start, "loop_s": wall,
              "loop_cpu_s": time.process_time() - cpu0, "stages_wall_cpu_s": stages}
    summary = {"vehicle": out.name, "sysid": v.sysid, "sim_time_s": sim.t_us * 1e-6, "wall_time_s": wall,
            "frames": sum(v.cameras.frames.values()), "camera_frames": dict(v.cameras.frames),
            "render_wall_s": v.cameras.render_s, "cameras": list(names), "path_length_m": length,
            "path_duration_s": path.duration_s(), "survey_completed": node.done,
            "landed": not v.fcu.commander.armed, "collisions": v.bridge.collisions,
            "pad_ne_m": [float(x) for x in offset[:2]], "vo": vo_summary, "timing": timing}
    if finish_folder:                                # record.json (the summary), then the manifest: complete
        atomic_write(out / "record.json", json.dumps(summary, indent=1, default=str) + "\n", fsync=False)
        write_manifest(out, command="record")
    return summary


class _Profile:
    """Wall time and the calling thread's CPU time per stage, accumulated by wrapped callables or
    `with prof.stage(name)` (on a shared machine the CPU time says what a stage costs, the wall
    time what it took)."""

    def __init__(self):
        self.s: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    def add(self, name: str, wall_s: float, cpu_s: float) -> None:
        self.s[name] = self.s.get(name, 0.0) + wall_s
        self.cpu[name] = self.cpu.get(name, 0.0) + cpu_s

    def timed(self, name: str, fn):
        def wrapped(*args, **kw):
            w0, c0 = time.perf_counter(), time.thread_time()
            try:
                return fn(*args, **kw)
            finally:
                self.add(name, time.perf_counter() - w0, time.thread_time() - c0)
        wrapped.__qualname__ = getattr(fn, "__qualname__", name)
        return wrapped

    def figures(self, names: dict[str, tuple[str, ...]], minus: dict[str, tuple[str, ...]] = {}) -> dict:
        """{label: (wall s, cpu s)}: each label the sum of its stages less the sum of `minus` ones."""
        out = {}
        for label, stages in names.items():
            w = sum(self.s.get(n, 0.0) for n in stages) - sum(self.s.get(n, 0.0) for n in minus.get(label, ()))
            c = sum(self.cpu.get(n, 0.0) for n in stages) - sum(self.cpu.get(n, 0.0) for n in minus.get(label, ()))
            out[label] = (round(w, 3), round(c, 3))
        return out


def _airframe(sc: Scenario) -> Airframe:
    import airframes
    return airframes.load(sc.airframe, sc.jsbsim_model)


# ------------------------------------------------------------------------------- team

@dataclass(frozen=True)
class VehicleJob:
    """What a vehicle's process records (picklable: it crosses to a spawned process)."""
    out: Path
    sysid: int
    seed: int
    scenario: Scenario
    path: SurveyPath
    world: str
    duration_s: float | None = None
    stereo: bool = True
    vo: bool = True
    stop_after_survey: bool = True
    render_threads: int | None = None
    log_level: int = logging.WARNING
    start_s: float = TEAM_START_S


def _run_job(job: VehicleJob) -> dict:
    """One vehicle's recording, in whatever process runs it."""
    import cv2
    cv2.setNumThreads(1)          # the vehicles' processes share the cores; OpenCV's own pool would only contend
    return record(job.out, seed=job.seed, duration_s=job.duration_s, stereo=job.stereo, scenario=job.scenario,
                  path=job.path, world=job.world, sysid=job.sysid, vo=job.vo,
                  stop_after_survey=job.stop_after_survey, render_threads=job.render_threads, start_s=job.start_s,
                  finish_folder=False)        # the team's record.json and manifest.json close the whole folder


def _child(job: VehicleJob, conn) -> None:
    """A vehicle's process: the job, then ("ok", summary) or ("error", one line) on the pipe."""
    logging.basicConfig(level=job.log_level, format=f"%(levelname)s mav{job.sysid} %(name)s: %(message)s")
    try:
        conn.send(("ok", _run_job(job)))
    except BaseException as exc:     # noqa: BLE001 (reported to the parent in one line)
        msg = str(exc).splitlines()[0] if str(exc) else ""
        conn.send(("error", f"{type(exc).__name__}: {msg}" if not isinstance(exc, SflyError) else msg))
    finally:
        conn.close()


def run_jobs(jobs: list[VehicleJob], workers: int) -> list[dict]:
    """Each job in a spawned process of its own, at most `workers` at once; the summaries in job
    order. The first failure stops the others and raises RecordError naming its vehicle."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    todo = list(enumerate(jobs))
    running: dict[int, tuple] = {}          # job index -> (process, connection)
    messages: dict[int, tuple] = {}
    results: list[dict | None] = [None] * len(jobs)
    try:
        while todo or running:
            while todo and len(running) < max(1, workers):
                i, job = todo.pop(0)
                parent, child = ctx.Pipe(duplex=False)
                p = ctx.Process(target=_child, args=(job, child), name=f"sfly-record-mav{job.sysid}")
                p.start()
                child.close()
                running[i] = (p, parent)
            # the pipes as well as the processes: a child blocked sending its summary never exits
            waiting = {conn: i for i, (_, conn) in running.items() if i not in messages}
            ready = wait(list(waiting) + [p.sentinel for p, _ in running.values()])
            for i, (p, conn) in list(running.items()):
                if conn in ready and i not in messages:
                    try:
                        messages[i] = conn.recv()
                    except (EOFError, OSError):
                        messages[i] = None
                if p.sentinel not in ready and i not in messages:
                    continue
                if i in messages and messages[i] is not None and p.is_alive():
                    p.join()                          # sent its last word: ends now
                if p.is_alive():
                    continue
                running.pop(i)
                conn.close()
                msg, job = messages.get(i), jobs[i]
                if msg is not None and msg[0] == "ok":
                    results[i] = msg[1]
                    continue
                why = msg[1] if msg is not None else f"its process ended with exit code {p.exitcode} before finishing"
                raise RecordError(f"vehicle {job.sysid} ({job.out.name}): {why}")
    finally:
        for p, conn in running.values():
            p.terminate()
            p.join()
            conn.close()
    return results


def record_team(out: Path, *, seed: int = 1, vehicles: int = 3, workers: int | None = None,
                duration_s: float | None = None, stereo: bool = True, vo: bool = True,
                scenario: Scenario | None = None, survey: TeamSurvey = TeamSurvey(), world: str | None = None,
                stop_after_survey: bool = True, path_seed: int | None = None) -> dict:
    """The team recording of the module docstring into `out` (DIR/mav1, DIR/mav2, ...). Each vehicle's
    survey starts at TEAM_START_S; its recording ends half a second after the survey hands back
    (over its pad at 3 m: the landing adds nothing for the mapper) unless `stop_after_survey` is
    False or duration_s is given."""
    from bridge.worldgen import TAKEOFF_NED, scenario_world

    t0 = time.monotonic()
    base = scenario or Scenario()
    world_name = world or base.world or "firefighter"
    if vehicles < 2:
        raise RecordError(f"a team recording needs at least 2 vehicles, got {vehicles}")
    if vehicles > len(TAKEOFF_NED):
        raise RecordError(f"{vehicles} vehicles, but the area has {len(TAKEOFF_NED)} take-off pads")
    pads = [tuple(map(float, TAKEOFF_NED[k])) for k in range(vehicles)]
    if any(abs(p[1] - base.spacing_m * k) > 1e-9 or p[0] != 0.0 for k, p in enumerate(pads)):
        raise RecordError(f"scenario spacing_m = {base.spacing_m}: the vehicles would not start on the pads {pads}")
    terrain = scenario_world(world_name, seed, base.world_margin_m)
    heights = ObstacleHeights(terrain) if terrain is not None else None
    paths = team_paths(seed if path_seed is None else path_seed, vehicles, heights,
                       dataclasses.replace(survey, pads_ne_m=tuple(pads)))
    for k in range(1, vehicles + 1):
        if (out / f"mav{k}").exists():
            raise RecordError(f"{out / f'mav{k}'} exists: choose another --out or remove it")
    out.mkdir(parents=True, exist_ok=True)
    n_workers = vehicles if workers is None else max(1, int(workers))
    cores = os.cpu_count() or 1
    threads = max(1, cores // min(n_workers, vehicles))
    level = logging.getLogger().getEffectiveLevel()
    jobs = [VehicleJob(out / f"mav{k + 1}", k + 1, seed, base, paths[k], world_name, duration_s, stereo, vo,
                       stop_after_survey, threads, level, TEAM_START_S) for k in range(vehicles)]
    summaries = run_jobs(jobs, n_workers)
    world_paths = [in_world(p, pad) for p, pad in zip(paths, pads)]
    crossings = {f"mav{i + 1}-mav{j + 1}": len(track_crossings(world_paths[i], world_paths[j]))
                 for i in range(vehicles) for j in range(i + 1, vehicles)}
    team = {"seed": seed, "path_seed": seed if path_seed is None else path_seed, "world": world_name,
            "frame": "world: vehicle 1's local NED (north, east, down), metres",
            "survey": dataclasses.asdict(survey) | {"pads_ne_m": pads}, "crossings": crossings,
            "vehicles": [{"name": f"mav{k + 1}", "sysid": k + 1, "pad_ne_m": list(pads[k]),
                          "speed_mps": paths[k].speed_mps, "path_duration_s": paths[k].duration_s(),
                          "waypoints_world": world_paths[k].round(6).tolist(),
                          "summary": _deterministic(summaries[k])} for k in range(vehicles)]}
    atomic_write(out / "record.json", json.dumps(team, indent=1) + "\n", fsync=False)
    write_manifest(out, command="record")
    return {"vehicles": summaries, "crossings": crossings, "wall_time_s": time.monotonic() - t0,
            "workers": n_workers, "render_threads": threads}


def _deterministic(summary: dict) -> dict:
    """A vehicle's summary without its wall-clock figures (record.json is the same for the same run)."""
    return {k: v for k, v in summary.items() if k not in ("timing", "wall_time_s", "render_wall_s")}
