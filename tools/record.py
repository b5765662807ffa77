"""`sfly record`: fly a survey over a world and write a EuRoC ASL data set.

The vehicle takes off on motion capture, a survey node on the companion link flies the
seeded survey path in offboard mode (translation, rotation, altitude change), the bridge's
camera rig renders the airframe's cameras at their rates (sensor effects included) into
the EuRoC writer and run.rrd, and the IMU
readings the bridge sent to the FCU (noise and bias walk included) are written at
200 Hz (each row the mean of the HIL-rate readings since the previous one, as an IMU's own
decimation filter does, so the noise densities in sensor.yaml hold) beside the ground
truth. Timestamps are simulation time in ns.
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
from companion.euroc import CameraInfo, EurocWriter, GroundTruthSample, ImuInfo, ImuSample
from companion.survey import ObstacleHeights, SurveyNode, SurveyPath, survey_path
from tools.recorder import RunRecording

log = logging.getLogger(__name__)

IMU_RATE_HZ = 200
GT_RATE_HZ = 200


def camera_info(spec: CameraSpec) -> CameraInfo:
    return CameraInfo(spec.name, spec.width_px, spec.height_px, spec.rate_hz, (spec.fx, spec.fy, spec.cx, spec.cy),
                      tuple(spec.dist), np.array(spec.T_body_camera, dtype=float),
                      f"sfly-hil {spec.name}: simulated, rendered by exact ray casting of the world's height field")


def imu_info(af: Airframe) -> ImuInfo:
    n = af.sensors.imu
    return ImuInfo(IMU_RATE_HZ, n.gyro_noise_density, n.gyro_random_walk, n.accel_noise_density, n.accel_random_walk,
                   np.eye(4), "sfly-hil imu0: simulated, ADIS16448 figures (EuRoC), at the CG")


def record(out: Path, *, seed: int = 1, duration_s: float | None = None, stereo: bool = True,
           scenario: Scenario | None = None, path: SurveyPath | None = None, world: str | None = None) -> dict:
    """Fly `path` (default: the seeded survey, planned clear of the world's structures) over the
    scenario's world (default: the firefighter area) and write the EuRoC folder `out`. The cameras
    are the bridge's (bridge.camera_rig): exposure, saturation, noise, motion blur and the
    camera-IMU time offset as the airframe has them."""
    from bridge.worldgen import scenario_world
    from tools.sim import Simulation

    base = scenario or Scenario()
    world_name = world or base.world or "firefighter"
    terrain = scenario_world(world_name, seed, base.world_margin_m)
    if path is None:
        path = survey_path(seed, heights=ObstacleHeights(terrain) if terrain is not None else None)
    start_s = 8.0
    end_s = start_s + path.duration_s() + 2.0
    names = tuple(c.name for c in _airframe(base).cameras if stereo or c.name == "cam0")
    sc = dataclasses.replace(base, seed=seed, vehicles=1, world=world_name, cameras=names,
                             plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 3.0), PlanStep(end_s + 1.0, "land")))
    total_s = duration_s if duration_s is not None else end_s + 10.0
    sim = Simulation(sc, gcs_url=None, speed=0, world=terrain)
    v = sim.vehicles[0]
    a, b = memory_pair("survey")
    v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1), internal=True)
    node = SurveyNode(MavEndpoint(a, sysid=v.sysid, compid=191), v.sysid, path, start_after_s=start_s)

    af = sim.airframe
    imu_due, gt_due = Every(IMU_RATE_HZ), Every(GT_RATE_HZ)
    writer = EurocWriter(out, imu=imu_info(af))
    rrd = RunRecording(out / "run.rrd", "sfly-hil-record")
    entity = "world/vehicle1"
    for s in sim.camera_specs:
        writer.add_camera(camera_info(s))
        rrd.add_camera(entity, s)
    v.cameras.add_sink(lambda f: writer.write_frame(f.camera, f.t_ns, f.image))
    v.cameras.add_sink(lambda f: rrd.frame(entity, f.camera, f.t_ns, f.image))
    imu_rows, gt_rows, imu_acc = [], [], []
    per_row = max(1, sc.hil_rate_hz // IMU_RATE_HZ)
    t0 = time.monotonic()
    step_us = 1_000_000 // sc.hil_rate_hz
    try:
        while sim.t_us < total_s * 1e6:
            sim.run((sim.t_us + step_us) * 1e-6)
            node.spin()
            v.frames.take_all()                       # no in-process companion here: the writer is a sink
            t_us = v.bridge.t_us - step_us          # the state and IMU of the exchange just made
            st, imu = v.bridge.state, v.bridge.last_imu
            if imu is not None:
                imu_acc.append((imu.t_us, imu.gyro_frd_rps, imu.accel_frd_mps2))
            if imu_due.due(t_us):
                if len(imu_acc) >= per_row:                 # (the first interval is partial: dropped)
                    # the mean of the HIL-rate readings since the last row (an IMU's own decimation
                    # filter), stamped at their mean time: the noise density stays what sensor.yaml says
                    t_mean = round(sum(a[0] for a in imu_acc) * 1000 / len(imu_acc))
                    imu_rows.append(ImuSample(t_mean, tuple(np.mean([a[1] for a in imu_acc], axis=0)),
                                              tuple(np.mean([a[2] for a in imu_acc], axis=0))))
                imu_acc = []
            if gt_due.due(t_us):
                gt_rows.append(GroundTruthSample(t_us * 1000, tuple(st.p_ned_m), tuple(st.q_wxyz), tuple(st.v_ned_mps),
                                                 tuple(v.bridge.imu.bias_gyro_rps), tuple(v.bridge.imu.bias_accel_mps2)))
            rrd.pose(entity, t_us, st.p_ned_m, st.q_wxyz)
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
    return {"sim_time_s": sim.t_us * 1e-6, "wall_time_s": wall, "frames": sum(v.cameras.frames.values()),
            "render_wall_s": v.cameras.render_s, "cameras": list(names),
            "path_length_m": length, "survey_completed": node.done, "landed": not v.fcu.commander.armed,
            "collisions": v.bridge.collisions}


def _airframe(sc: Scenario) -> Airframe:
    import airframes
    return airframes.load(sc.airframe, sc.jsbsim_model)
