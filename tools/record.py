"""`sfly record`: fly a survey over a world and write a EuRoC ASL data set.

The vehicle takes off on motion capture, a survey node on the companion link flies the
seeded survey path in offboard mode (translation, rotation, altitude change), the bridge
renders the airframe's cameras from the ground-truth pose at their rates, and the IMU
readings the bridge sent to the FCU (noise and bias walk included) are written at
200 Hz beside the ground truth. Timestamps are simulation time in ns.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from airframes.spec import Airframe, CameraSpec
from common.clock import Every
from common.config import PlanStep, Scenario
from common.links import memory_pair
from common.mavlink_io import MavEndpoint
from common.rotations import quat_to_dcm
from companion.euroc import CameraInfo, EurocWriter, GroundTruthSample, ImuInfo, ImuSample
from companion.survey import SurveyNode, survey_path

log = logging.getLogger(__name__)

IMU_RATE_HZ = 200
GT_RATE_HZ = 200
RERUN_FRAME_HZ = 5          # frames in run.rrd: every camera at 5 Hz, JPEG, so an hour stays a few hundred MB


class FrameRecording:
    """run.rrd beside the data set: the ground-truth pose and camera frames (JPEG) on sim time."""

    def __init__(self, path: Path, specs: list[CameraSpec]):
        import rerun as rr
        self.rr = rr
        self.rec = rr.RecordingStream("sfly-hil-record")
        self.rec.save(str(path))
        self.rec.log("world", rr.ViewCoordinates.FRD, static=True)
        for spec in specs:
            K = [[spec.fx, 0, spec.cx], [0, spec.fy, spec.cy], [0, 0, 1]]
            self.rec.log(f"world/vehicle/{spec.name}", rr.Pinhole(image_from_camera=K,
                                                                  resolution=[spec.width_px, spec.height_px],
                                                                  camera_xyz=rr.ViewCoordinates.RDF), static=True)
            T = np.array(spec.T_body_camera, dtype=float)
            self.rec.log(f"world/vehicle/{spec.name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                         static=True)
        self.due = {s.name: Every(RERUN_FRAME_HZ) for s in specs}
        self.pose_due = Every(50)

    def pose(self, t_us: int, p_ned, q_wxyz) -> None:
        if self.pose_due.due(t_us):
            self.rec.set_time("sim_time", duration=t_us * 1e-6)
            q = q_wxyz
            self.rec.log("world/vehicle", self.rr.Transform3D(translation=p_ned, quaternion=[q[1], q[2], q[3], q[0]]))

    def frame(self, t_ns: int, name: str, image: np.ndarray) -> None:
        if self.due[name].due(t_ns // 1000):
            import cv2
            ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
            if ok:
                self.rec.set_time("sim_time", duration=t_ns * 1e-9)
                self.rec.log(f"world/vehicle/{name}", self.rr.EncodedImage(contents=jpg.tobytes(),
                                                                           media_type="image/jpeg"))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def camera_info(spec: CameraSpec) -> CameraInfo:
    return CameraInfo(spec.name, spec.width_px, spec.height_px, spec.rate_hz, (spec.fx, spec.fy, spec.cx, spec.cy),
                      tuple(spec.dist), np.array(spec.T_body_camera, dtype=float),
                      f"sfly-hil {spec.name}: simulated, rendered by exact ray casting of the world's height field")


def imu_info(af: Airframe) -> ImuInfo:
    n = af.sensors.imu
    return ImuInfo(IMU_RATE_HZ, n.gyro_noise_density, n.gyro_random_walk, n.accel_noise_density, n.accel_random_walk,
                   np.eye(4), "sfly-hil imu0: simulated, ADIS16448 figures (EuRoC), at the CG")


def record(out: Path, *, seed: int = 1, duration_s: float | None = None, stereo: bool = True,
           scenario: Scenario | None = None) -> dict:
    from bridge.camera import HeightFieldRenderer, PinholeRadtan
    from bridge.worldgen import firefighter_area
    from tools.sim import Simulation

    world = firefighter_area(seed)
    path = survey_path(seed)
    start_s = 8.0
    end_s = start_s + path.duration_s() + 2.0
    base = scenario or Scenario()
    sc = dataclasses.replace(base, seed=seed, vehicles=1, plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 3.0),
                                                               PlanStep(end_s + 1.0, "land")))
    total_s = duration_s if duration_s is not None else end_s + 10.0
    sim = Simulation(sc, gcs_url=None, speed=0)
    v = sim.vehicles[0]
    v.bridge.world = world
    a, b = memory_pair("survey")
    v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1), internal=True)
    node = SurveyNode(MavEndpoint(a, sysid=v.sysid, compid=191), v.sysid, path, start_after_s=start_s)

    af = sim.airframe
    specs = [c for c in af.cameras if stereo or c.name == "cam0"]
    renderer = HeightFieldRenderer(world)
    cams = [(s, PinholeRadtan.from_spec(s).ray_table(), Every(s.rate_hz), np.array(s.T_body_camera, dtype=float))
            for s in specs]
    imu_due, gt_due = Every(IMU_RATE_HZ), Every(GT_RATE_HZ)
    writer = EurocWriter(out, imu=imu_info(af))
    for s in specs:
        writer.add_camera(camera_info(s))
    rrd = FrameRecording(out / "run.rrd", specs)
    imu_rows, gt_rows = [], []
    frames = 0
    t0 = time.monotonic()
    step_us = 1_000_000 // sc.hil_rate_hz
    try:
        while sim.t_us < total_s * 1e6:
            sim.run((sim.t_us + step_us) * 1e-6)
            node.spin()
            t_us = v.bridge.t_us - step_us          # the state and IMU of the exchange just made
            st, imu = v.bridge.state, v.bridge.last_imu
            if imu_due.due(t_us) and imu is not None:
                imu_rows.append(ImuSample(imu.t_us * 1000, imu.gyro_frd_rps, imu.accel_frd_mps2))
            if gt_due.due(t_us):
                gt_rows.append(GroundTruthSample(t_us * 1000, tuple(st.p_ned_m), tuple(st.q_wxyz), tuple(st.v_ned_mps),
                                                 tuple(v.bridge.imu.bias_gyro_rps), tuple(v.bridge.imu.bias_accel_mps2)))
            R_wb = quat_to_dcm(st.q_wxyz)
            rrd.pose(t_us, st.p_ned_m, st.q_wxyz)
            for spec, rays, due, T_bc in cams:
                if due.due(t_us):
                    R_wc = R_wb @ T_bc[:3, :3]
                    p_c = st.p_ned_m + R_wb @ T_bc[:3, 3]
                    image, _ = renderer.render(R_wc, p_c, rays)
                    t_ns = t_us * 1000 + int(round(spec.time_offset_s * 1e9))
                    writer.write_frame(spec.name, t_ns, image)
                    rrd.frame(t_ns, spec.name, image)
                    frames += 1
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
        writer.close()
        rrd.close()
    wall = time.monotonic() - t0
    length = float(np.sum(np.linalg.norm(np.diff(path.waypoints[:, :3], axis=0), axis=1)))
    return {"sim_time_s": sim.t_us * 1e-6, "wall_time_s": wall, "frames": frames, "cameras": [s.name for s in specs],
            "path_length_m": length, "survey_completed": node.done, "landed": not v.fcu.commander.armed}
