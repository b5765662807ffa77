"""Data for the visual-inertial EKF's tests and benchmark: a flight in the simulator and the
IMU samples and VO poses synthesised from its ground truth.

`fly` runs tools.sim.Simulation in process (bridge + FCU on motion capture, flat ground, no
cameras) with a survey node flying `companion.survey` paths in offboard mode, and records
the truth at every physics tick (1 kHz). `imu_samples` draws the bridge's IMU model
(bridge.sensors.imu: white noise, bias random walk, turn-on bias) on that truth at the
filter's rate, with a seed; `vo_poses` gives a monocular VO's output by paper eqs. (2)-(3):
the camera (airframe cam0) in the first keyframe's camera frame, times a scale, with
Gaussian noise, stamped at capture and delivered a delay later.

Truth conventions: NED world, body FRD, q body -> NED (wxyz). The gyro reads the inertial
rate, so the Earth's rotation is part of what the filter sees as gyro bias;
`effective_gyro_bias` adds it to the sensor's bias.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from airframes.spec import ImuNoise
from common.rotations import qconj, qexp, qmul, quat_to_dcm as dcm

EARTH_RATE_RPS = 7.2921159e-5


@dataclass
class Flight:
    t_us: np.ndarray            # (n,) int64, every physics tick
    p_ned_m: np.ndarray         # (n, 3)
    v_ned_mps: np.ndarray       # (n, 3)
    q_wxyz: np.ndarray          # (n, 4) body FRD -> NED
    omega_frd_rps: np.ndarray   # (n, 3) inertial rate in body axes (a perfect gyro)
    f_frd_mps2: np.ndarray      # (n, 3) specific force at that time (a perfect accelerometer)
    lat_deg: float

    def index(self, t_us: int) -> int:
        return int(np.searchsorted(self.t_us, t_us))

    def earth_rate_ned(self) -> np.ndarray:
        phi = math.radians(self.lat_deg)
        return EARTH_RATE_RPS * np.array([math.cos(phi), 0.0, -math.sin(phi)])


def fly(seed: int = 1, duration_s: float = 46.0, path=None, start_after_s: float = 8.0) -> Flight:
    """Take off on motion capture, fly `path` (default: survey_path(seed)) in offboard mode."""
    from common.config import PlanStep, Scenario
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    from companion.survey import SurveyNode, survey_path
    from tools.sim import Simulation

    path = path if path is not None else survey_path(seed)
    sc = dataclasses.replace(Scenario(), seed=seed, duration_s=duration_s,
                             plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 3.0)))
    sim = Simulation(sc, gcs_url=None, speed=0)
    v = sim.vehicles[0]
    a, b = memory_pair("survey")
    v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1), internal=True)
    node = SurveyNode(MavEndpoint(a, sysid=v.sysid, compid=191), v.sysid, path, start_after_s=start_after_s)
    n = int(round(duration_s * sc.physics_rate_hz)) + 1
    step_us = 1_000_000 // sc.hil_rate_hz
    rows = np.zeros((n, 17))
    k = 0
    while k < n:
        st = v.bridge.fdm.state()
        rows[k, 0] = v.bridge.t_us
        rows[k, 1:4], rows[k, 4:7], rows[k, 7:11] = st.p_ned_m, st.v_ned_mps, st.q_wxyz
        rows[k, 11:14], rows[k, 14:17] = st.omega_frd_rps, st.f_frd_mps2
        k += 1
        sim.run((sim.t_us + step_us) * 1e-6)
        node.spin()
    # JSBSim evaluates the specific force at the start of the tick it reports after: shift by one
    f = np.vstack([rows[1:, 14:17], rows[-1:, 14:17]])
    lat = v.bridge.fdm.state().lat_deg
    return Flight(rows[:, 0].astype(np.int64), rows[:, 1:4], rows[:, 4:7], rows[:, 7:11], rows[:, 11:14], f, lat)


@dataclass
class ImuData:
    t_ns: np.ndarray            # (m,)
    gyro_frd_rps: np.ndarray    # (m, 3)
    accel_frd_mps2: np.ndarray  # (m, 3)
    bias_gyro_rps: np.ndarray   # (m, 3) the sensor's bias (without the Earth's rate)
    bias_accel_mps2: np.ndarray # (m, 3)
    index: np.ndarray           # (m,) row of the flight


def imu_samples(flight: Flight, rate_hz: int = 200, seed: int = 0, noise: ImuNoise = ImuNoise(),
                enabled_noise: bool = True) -> ImuData:
    """The bridge's IMU model sampled at `rate_hz` (which must divide the 1 kHz truth)."""
    from bridge.sensors.imu import Imu

    step = int(round(1e6 / rate_hz))
    dt_truth = int(flight.t_us[1] - flight.t_us[0])
    if step % dt_truth:
        raise ValueError(f"IMU rate {rate_hz} Hz does not divide the truth's {1e6 / dt_truth:.0f} Hz")
    idx = np.arange(0, len(flight.t_us), step // dt_truth)
    imu = Imu(noise, rate_hz, np.random.default_rng(seed), enabled_noise)
    m = len(idx)
    g, a = np.zeros((m, 3)), np.zeros((m, 3))
    bg, ba = np.zeros((m, 3)), np.zeros((m, 3))
    for j, i in enumerate(idx):
        r = imu.sample(int(flight.t_us[i]), flight.omega_frd_rps[i], flight.f_frd_mps2[i])
        g[j], a[j] = r.gyro_frd_rps, r.accel_frd_mps2
        bg[j], ba[j] = imu.bias_gyro_rps, imu.bias_accel_mps2
    return ImuData(flight.t_us[idx] * 1000, g, a, bg, ba, idx)


def effective_gyro_bias(flight: Flight, imu: ImuData) -> np.ndarray:
    """What the filter should estimate as gyro bias: the sensor's plus the Earth's rate in body axes."""
    w_ned = flight.earth_rate_ned()
    out = imu.bias_gyro_rps.copy()
    for j, i in enumerate(imu.index):
        out[j] += dcm(flight.q_wxyz[i]).T @ w_ned
    return out


@dataclass(frozen=True)
class VoTruth:
    """The monocular VO's world: first keyframe's camera frame; scale lambda (VO units per metre)."""
    scale: float
    p_i_c: np.ndarray           # camera centre in body FRD, m
    q_i_c: np.ndarray           # camera -> body
    q_v_w: np.ndarray           # NED -> vision world
    p_w_v: np.ndarray           # vision-world origin in NED, m


@dataclass
class VoPose:
    t_ns: int                   # capture time (the stamp)
    arrival_ns: int             # when it reaches the filter
    p_v_c: np.ndarray
    q_v_c: np.ndarray


def vo_truth(flight: Flight, t_start_us: int, scale: float, T_body_camera) -> VoTruth:
    T = np.asarray(T_body_camera, dtype=float)
    from common.rotations import dcm_to_quat
    q_ic = dcm_to_quat(T[:3, :3])
    p_ic = T[:3, 3].copy()
    i = flight.index(t_start_us)
    q_wc = qmul(flight.q_wxyz[i], q_ic)
    p_wc = flight.p_ned_m[i] + dcm(flight.q_wxyz[i]) @ p_ic
    return VoTruth(scale, p_ic, q_ic, qconj(q_wc), p_wc)


def vo_poses(flight: Flight, vo: VoTruth, t_start_us: int, t_end_us: int, rate_hz: float = 30.0,
             sigma_p: float = 0.01, sigma_q_rad: float = 0.005, delay_s: float = 0.04, seed: int = 0,
             first_exact: bool = True) -> list[VoPose]:
    """VO poses at `rate_hz` frames (capture times on the 1 ms truth grid) by eqs. (2)-(3),
    noise in VO units and in the camera frame. The first keyframe defines the world: exact."""
    rng = np.random.default_rng(seed)
    out = []
    R_vw = dcm(vo.q_v_w)
    k = 0
    delay_ns = int(round(delay_s * 1e9))
    while True:
        t_us = t_start_us + int(round(k * 1e6 / rate_hz / 1000.0)) * 1000
        if t_us > t_end_us:
            break
        i = flight.index(t_us)
        q_wi, p_wi = flight.q_wxyz[i], flight.p_ned_m[i]
        p = vo.scale * R_vw @ (p_wi + dcm(q_wi) @ vo.p_i_c - vo.p_w_v)
        q = qmul(qmul(vo.q_v_w, q_wi), vo.q_i_c)
        n = rng.standard_normal(6)
        if not (first_exact and k == 0):
            p = p + sigma_p * n[:3]
            q = qmul(q, qexp(sigma_q_rad * n[3:]))
        out.append(VoPose(t_us * 1000, t_us * 1000 + delay_ns, p, q / np.linalg.norm(q)))
        k += 1
    return out


@dataclass
class EkfRun:
    """What one filter run gives: at every `eval_every`-th IMU sample after anchoring, the time,
    the error state against the truth (in the filter's world) and the covariance."""
    ekf: object
    t_s: np.ndarray             # (k,)
    dx: np.ndarray              # (k, 24)
    P: np.ndarray               # (k, 24, 24)
    nis: list                   # (stamp_s, NIS) of accepted poses
    statuses: dict

    def nees(self, sl=slice(None)) -> np.ndarray:
        idx = np.arange(self.dx.shape[1])[sl]
        d = self.dx[:, idx]
        return np.einsum("ki,ki->k", d, np.linalg.solve(self.P[:, idx][:, :, idx], d[:, :, None])[:, :, 0])


def run_ekf(flight: Flight, ekf, imu: ImuData, poses: list[VoPose], vo: VoTruth, *, eval_every: int = 20,
            as_current: bool = False, gyro_bias=None, before_pose=None) -> EkfRun:
    """Feed the IMU samples and the VO poses (at their arrival, stamped with their capture time,
    or with their arrival time when `as_current`) to `ekf` in time order. `gyro_bias`: the truth
    for the error state (default the sensor's: the filter takes the Earth's rate off itself).
    `before_pose(k, pose, ekf) -> pose or None` may replace or drop a pose (outliers, VO resets)."""
    from common.rotations import quat_to_dcm as _dcm
    from companion.ekf import UpdateStatus, error_state, filter_world_from_truth, nominal_state
    bg = imu.bias_gyro_rps if gyro_bias is None else gyro_bias
    ts, dxs, Ps, nis = [], [], [], []
    statuses: dict = {}
    k = 0
    for j in range(len(imu.t_ns)):
        t = int(imu.t_ns[j])
        while k < len(poses) and poses[k].arrival_ns <= t:
            pose = poses[k] if before_pose is None else before_pose(k, poses[k], ekf)
            k += 1
            if pose is None:
                continue
            st = ekf.update_pose(pose.arrival_ns if as_current else pose.t_ns, pose.p_v_c, pose.q_v_c)
            statuses[st.value] = statuses.get(st.value, 0) + 1
            if st is UpdateStatus.ACCEPTED:
                nis.append((pose.t_ns * 1e-9, ekf.health.last_nis))
        n_before = ekf.health.accepted
        ekf.propagate(t, imu.gyro_frd_rps[j], imu.accel_frd_mps2[j])
        if ekf.health.accepted > n_before:          # deferred poses applied in this step
            nis.append((t * 1e-9, ekf.health.last_nis))
        if ekf.anchored and j % eval_every == 0:
            i = imu.index[j]
            q_ft, off = filter_world_from_truth(ekf, vo.q_v_w, vo.p_w_v, vo.scale)
            C = _dcm(q_ft)
            xt = nominal_state(C @ flight.p_ned_m[i] + off, C @ flight.v_ned_mps[i], qmul(q_ft, flight.q_wxyz[i]),
                               bg[j], imu.bias_accel_mps2[j], vo.scale, vo.p_i_c, vo.q_i_c, qmul(vo.q_v_w, qconj(q_ft)))
            ts.append(t * 1e-9)
            dxs.append(error_state(xt, ekf.x))
            Ps.append(ekf.P.copy())
    return EkfRun(ekf, np.array(ts), np.array(dxs), np.array(Ps), nis, statuses)
