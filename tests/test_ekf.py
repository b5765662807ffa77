"""The visual-inertial EKF (companion/ekf.py) on a simulator flight: IMU samples drawn with the
bridge's IMU model from the ground truth of tools.sim.Simulation, VO poses synthesised from it
by paper eqs. (2)-(3) (cam0's extrinsics, scale, the first keyframe's frame, Gaussian noise,
40 ms delay, 30 Hz). Everything is seeded; no assertion is on time."""
import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from airframes.firefly import CAM0
from common.rotations import qconj, qexp, qlog, qmul, quat_to_dcm as dcm
from companion.ekf import (E_L, E_PIC, E_TH, E_THIC, E_V, N_E, N_X, EkfConfig, EkfError, UpdateStatus,
                           VisualInertialEkf, _propagate, _propagate_numpy, chi2_quantile,
                           pose_from_camera_extrinsic, swing_twist_z)
from tools.ekf_data import effective_gyro_bias, fly, imu_samples, run_ekf, vo_poses, vo_truth
from common.rotations import rot_z

pytestmark = pytest.mark.xdist_group("ekf")  # its module fixtures made once (xdist makes them per worker)

SCALE = 0.5                      # VO units per metre
SIGMA_P, SIGMA_Q = 0.02, math.radians(0.5)
DELAY_S = 0.04
T_VO0_US = 600_000               # the VO starts (first keyframe) on the ground, before take-off
PATH_START_S = 8.5               # the survey path starts after take-off and a hover
DURATION_S = 40.0


@pytest.fixture(scope="module")
def flight():
    """Take-off, then the first 31 s of companion.survey's path (seed 1): legs at changing heights
    with heading turns."""
    return fly(seed=1, duration_s=DURATION_S)


def _vo(flight, seed, t_end_s=DURATION_S - 0.2, delay_s=DELAY_S):
    vo = vo_truth(flight, T_VO0_US, SCALE, CAM0.T_body_camera)
    poses = vo_poses(flight, vo, T_VO0_US, int(t_end_s * 1e6), 30.0, SIGMA_P, SIGMA_Q, delay_s, seed=seed,
                     first_exact=False)
    return vo, poses


def _config(flight, vo, rng=None, **kw) -> EkfConfig:
    """Priors drawn around the truth when `rng` is given (for NEES: errors distributed as assumed)."""
    base = dict(scale0=SCALE, sigma_scale0=0.05 * SCALE, p_ic0=tuple(vo.p_i_c), q_ic0=tuple(vo.q_i_c),
                sigma_p_ic0_m=0.02, sigma_q_ic0_rad=math.radians(1.5), sigma_vo_p=SIGMA_P, sigma_vo_q_rad=SIGMA_Q,
                align_samples=100, earth_rate_ned_rps=tuple(flight.earth_rate_ned()))
    base.update(kw)
    if rng is not None:
        base["scale0"] = base["scale0"] + base["sigma_scale0"] * rng.standard_normal()
        base["p_ic0"] = tuple(np.asarray(base["p_ic0"]) + base["sigma_p_ic0_m"] * rng.standard_normal(3))
        base["q_ic0"] = tuple(qmul(np.asarray(base["q_ic0"]), qexp(base["sigma_q_ic0_rad"] * rng.standard_normal(3))))
    return EkfConfig(**base)


def _run(flight, seed, *, cfg_kw=None, prior_rng=None, t_end_s=DURATION_S - 0.2, delay_s=DELAY_S, **kw):
    imu = imu_samples(flight, 200, seed=seed)
    vo, poses = _vo(flight, seed, t_end_s, delay_s)
    ekf = VisualInertialEkf(_config(flight, vo, prior_rng, **(cfg_kw or {})))
    n = int(t_end_s * 200)
    imu = dataclasses.replace(imu, t_ns=imu.t_ns[:n], gyro_frd_rps=imu.gyro_frd_rps[:n],
                              accel_frd_mps2=imu.accel_frd_mps2[:n], bias_gyro_rps=imu.bias_gyro_rps[:n],
                              bias_accel_mps2=imu.bias_accel_mps2[:n], index=imu.index[:n])
    return run_ekf(flight, ekf, imu, poses, vo, **kw), vo


# --------------------------------------------------------------------------- math
def test_propagation_kernel_matches_the_numpy_reference():
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.standard_normal(N_X)
        for sl in (slice(6, 10), slice(20, 24), slice(24, 28)):
            x[sl] /= np.linalg.norm(x[sl])
        A = rng.standard_normal((N_E, N_E))
        P = A @ A.T
        u0, u1 = rng.standard_normal(6) * 3, rng.standard_normal(6) * 3
        Q, qa, w = np.diag(rng.random(15)), rng.random(9), rng.standard_normal(3) * 1e-4
        dt = float(rng.uniform(1e-4, 0.01))
        xa, Pa = _propagate(x, P, u0, u1, dt, Q, qa, w)
        xb, Pb = _propagate_numpy(x, P, u0, u1, dt, Q, qa, w)
        assert np.allclose(xa, xb, rtol=0, atol=1e-12) and np.allclose(Pa, Pb, rtol=1e-12, atol=1e-12)


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        v = rng.standard_normal(3)
        v *= rng.uniform(0, 3.1) / np.linalg.norm(v)                 # up to (nearly) half a turn
        assert np.allclose(qlog(qexp(v)), v, atol=1e-9)
        q = qexp(rng.standard_normal(3))
        swing, twist = swing_twist_z(q)
        assert np.allclose(qmul(swing, twist), q, atol=1e-12)
        assert abs(qlog(swing)[2]) < 1e-9 and np.allclose(twist[1:3], 0.0)
        # OpenCV's world-to-camera pose -> camera in the world
        R_cv = dcm(qexp(rng.standard_normal(3)))
        t = rng.standard_normal(3)
        p, qc = pose_from_camera_extrinsic(R_cv, t)
        assert np.allclose(R_cv @ p + t, 0.0, atol=1e-12) and np.allclose(dcm(qc), R_cv.T, atol=1e-12)
    for dof, p in ((6, 0.9999), (6, 0.999), (180, 0.999)):
        assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-12)


def test_config_and_switch_errors():
    with pytest.raises(EkfError):
        EkfConfig(fixed=frozenset({"gravity"}))
    ekf = VisualInertialEkf()
    with pytest.raises(EkfError):
        ekf.set_fixed("vision_tilt", value=(1, 0, 0, 0))
    assert ekf.update_pose(0, (0, 0, 0), (1, 0, 0, 0)) is UpdateStatus.UNINITIALISED
    assert ekf.update_pose(0, (math.nan, 0, 0), (1, 0, 0, 0)) is UpdateStatus.INVALID


# --------------------------------------------------------------------------- on the flight
def test_static_alignment_from_the_accelerometer(flight):
    imu = imu_samples(flight, 200, seed=5)
    ekf = VisualInertialEkf(EkfConfig(align_samples=100))
    for j in range(100):
        ekf.propagate(int(imu.t_ns[j]), imu.gyro_frd_rps[j], imu.accel_frd_mps2[j])
    assert ekf.initialised and not ekf.anchored
    q_true = flight.q_wxyz[imu.index[99]]
    err = qlog(qmul(qconj(ekf.q_w_i), q_true))
    tilt = dcm(ekf.q_w_i) @ err                              # in world axes: roll/pitch error, heading free
    sigma_tilt = np.sqrt(np.diag(dcm(ekf.q_w_i) @ ekf.P[E_TH, E_TH] @ dcm(ekf.q_w_i).T))[:2]
    assert np.all(np.abs(tilt[:2]) < 4 * sigma_tilt) and np.all(sigma_tilt < math.radians(0.3))
    # the gyro bias is the mean at rest (less the Earth's rate, which this filter was not told about)
    assert np.allclose(ekf.x[10:13], effective_gyro_bias(flight, imu)[99], atol=1e-3)


def test_monte_carlo_nees_and_nis_within_chi_square_bounds(flight):
    """24 runs (IMU noise, VO noise and the priors of scale and extrinsics drawn per run): the
    average NEES (24 dof) and NIS (6 dof) over runs, averaged over the flight, inside the 95 %
    two-sided chi-square bounds for 24 runs; and at most epochs inside them."""
    n_runs, t0, t1 = 24, 2.0, 30.0
    nees, nis = [], []
    for seed in range(n_runs):
        run, _ = _run(flight, seed, prior_rng=np.random.default_rng(100 + seed), t_end_s=t1)
        assert run.ekf.health.resets == 0
        sel = run.t_s >= t0
        nees.append(run.nees()[sel])
        nis.append(np.array([n for t, n in run.nis if t >= t0]))
    k = min(len(a) for a in nees)
    anees = np.mean([a[:k] for a in nees], axis=0)
    m = min(len(a) for a in nis)
    anis = np.mean([a[:m] for a in nis], axis=0)
    lo_e, hi_e = chi2.ppf([0.025, 0.975], n_runs * N_E) / n_runs
    lo_s, hi_s = chi2.ppf([0.025, 0.975], n_runs * 6) / n_runs
    inside_e = np.mean((anees > lo_e) & (anees < hi_e))
    inside_s = np.mean((anis > lo_s) & (anis < hi_s))
    print(f"\nANEES {anees.mean():.2f} in [{lo_e:.2f}, {hi_e:.2f}] ({100 * inside_e:.0f} % of epochs inside); "
          f"ANIS {anis.mean():.2f} in [{lo_s:.2f}, {hi_s:.2f}] ({100 * inside_s:.0f} % of epochs inside)")
    assert lo_e < anees.mean() < hi_e
    assert lo_s < anis.mean() < hi_s
    assert inside_e > 0.7 and inside_s > 0.85


@pytest.mark.parametrize("error", [0.5, -0.5])
def test_scale_converges_from_50_percent_off(flight, error):
    """lambda starts 50 % off (prior sigma 50 %): within 2 % by 30 s into the survey path, and stays."""
    run, vo = _run(flight, 11, cfg_kw=dict(scale0=SCALE * (1 + error), sigma_scale0=0.5 * SCALE))
    rel = run.dx[:, E_L] / SCALE
    late = run.t_s >= PATH_START_S + 30.0 - 1e-9
    assert np.any(late)
    bad = np.nonzero(np.abs(rel) > 0.02)[0]
    t_conv = run.t_s[bad[-1] + 1] if len(bad) else run.t_s[0]
    print(f"\nscale {1 + error:.1f} x truth at start: within 2 % from t = {t_conv:.1f} s "
          f"({t_conv - PATH_START_S:+.1f} s after the path start), final error {100 * rel[-1]:+.2f} %")
    assert t_conv <= PATH_START_S + 30.0
    assert abs(rel[-1]) < 0.02
    assert run.ekf.health.resets == 0


def test_extrinsics_converge_from_centimetres_and_degrees_off(flight):
    """q_i_c from 2-3 deg off to a few hundredths of a degree about the axes that rotate in flight;
    p_i_c from 3 cm off: the lever arm across the optical axis is seen through the heading turns,
    the one along it (the camera looks down) only through roll and pitch, little of which there is
    in normal flight (the paper notes the same of p_i_c)."""
    dp = np.array([0.03, -0.03, 0.02])
    dth = np.radians([2.0, -3.0, 3.0])
    vo = vo_truth(flight, T_VO0_US, SCALE, CAM0.T_body_camera)
    # true = prior (+) error: the prior is the truth moved back by it
    kw = dict(p_ic0=tuple(vo.p_i_c - dp), q_ic0=tuple(qmul(vo.q_i_c, qexp(-dth))), sigma_p_ic0_m=0.05,
              sigma_q_ic0_rad=math.radians(5.0))
    run, _ = _run(flight, 12, cfg_kw=kw)
    e_p, e_th = run.dx[-1, E_PIC], run.dx[-1, E_THIC]
    s = np.sqrt(np.diag(run.P[-1]))
    print(f"\np_i_c error {np.round(100 * e_p, 2)} cm (sigma {np.round(100 * s[E_PIC], 2)}), "
          f"q_i_c error {np.round(np.degrees(e_th), 3)} deg (sigma {np.round(np.degrees(s[E_THIC]), 3)})")
    assert np.allclose(run.dx[0, E_THIC], dth, atol=1e-3) and np.allclose(run.dx[0, E_PIC], dp, atol=1e-3)
    assert np.all(np.abs(np.degrees(e_th)) < 0.3)
    assert np.linalg.norm(e_p[:2]) < 0.5 * np.linalg.norm(dp[:2]) and np.all(s[E_PIC][:2] < 0.02)
    assert np.all(np.abs(run.dx[-1] / s) < 3.5)                      # and every error within its sigma


def test_delayed_poses_through_the_buffer_beat_poses_taken_as_current(flight):
    """VO 50 ms late: applied at its stamp with the IMU propagated again, the velocity and attitude
    errors are smaller than when each pose is taken as if it had been captured on arrival."""
    out = {}
    for as_current in (False, True):
        run, _ = _run(flight, 13, delay_s=0.05, as_current=as_current)
        sel = run.t_s > PATH_START_S
        rms = lambda sl: float(np.sqrt(np.mean(np.sum(run.dx[sel][:, sl] ** 2, axis=1))))
        out[as_current] = (rms(E_V), rms(E_TH), float(np.mean(run.nees()[sel])), run.ekf.health.rejected)
    (v0, th0, n0, r0), (v1, th1, n1, r1) = out[False], out[True]
    print(f"\nbuffered: v {100 * v0:.1f} cm/s, attitude {np.degrees(th0):.3f} deg, NEES {n0:.1f}, rejected {r0}; "
          f"as current: v {100 * v1:.1f} cm/s, attitude {np.degrees(th1):.3f} deg, NEES {n1:.1f}, rejected {r1}")
    assert v0 < 0.7 * v1 and th0 < th1
    assert n0 < 2 * N_E < n1


def test_fixed_scale_stays_fixed(flight):
    run, _ = _run(flight, 14, cfg_kw=dict(fixed=frozenset({"scale"}), scale0=SCALE * 1.01), t_end_s=20.0)
    ekf = run.ekf
    assert ekf.scale == SCALE * 1.01                     # exactly: no correction reaches it
    assert ekf.fixed == {"scale"}
    assert np.all(run.P[:, E_L, E_L] == run.P[0, E_L, E_L])   # no process noise either
    # released at run time, it is estimated again; fixed again with a known value, it holds that
    ekf.set_fixed("scale", False)
    ekf.set_fixed("scale", True, value=0.7, sigma=0.0)
    assert ekf.scale == 0.7 and ekf.P[E_L, E_L] == 0.0 and not ekf.P[E_L].any()


def test_outlier_pose_is_rejected_and_counted(flight):
    def outlier(k, pose, ekf):
        if k == 450:                                      # 15 s: 1 m off (0.5 VO units)
            return dataclasses.replace(pose, p_v_c=pose.p_v_c + np.array([0.5, 0.0, 0.0]))
        return pose
    run, _ = _run(flight, 15, t_end_s=20.0, before_pose=outlier)
    h = run.ekf.health
    assert h.rejected == 1 and h.consecutive_rejections == 0 and h.resets == 0
    assert run.statuses["rejected"] == 1
    late = run.t_s > 16.0
    assert np.mean(run.nees()[late]) < 2 * N_E


def test_vo_reinitialisation_makes_the_filter_reset_and_anchor_again(flight):
    """At 15 s the VO starts a new map: another world (the camera frame then) at another scale. The
    poses fail the gate, the filter resets after 15 of them, anchors the new world without moving
    its position estimate, and converges to the new scale."""
    new_scale = 0.8
    vo2 = vo_truth(flight, 15_000_000, new_scale, CAM0.T_body_camera)
    poses2 = {p.t_ns: p for p in vo_poses(flight, vo2, 15_000_000, int(39.8e6), 30.0, SIGMA_P, SIGMA_Q, DELAY_S,
                                          seed=99, first_exact=False)}
    trace = []

    def reinit(k, pose, ekf):
        trace.append((pose.t_ns * 1e-9, ekf.health.resets, ekf.p_w_i))
        if pose.t_ns >= 15_000_000_000:
            return min(poses2.values(), key=lambda p: abs(p.t_ns - pose.t_ns))
        return pose
    run, _ = _run(flight, 16, before_pose=reinit, cfg_kw=dict(sigma_scale0=0.5 * SCALE))   # a new map: any scale
    h = run.ekf.health
    assert h.resets == 1 and "in a row" in h.last_reset_reason
    t_reset = next(t for t, r, _ in trace if r == 1)
    assert 15.3 < t_reset < 16.0
    before = next(p for t, r, p in reversed(trace) if r == 0)
    after = next(p for t, r, p in trace if r == 1)
    assert np.linalg.norm(after - before) < 0.2                # no jump for the FCU
    s_scale = math.sqrt(run.P[-1, E_L, E_L])
    print(f"\nafter the VO's new map: scale {run.ekf.scale:.4f} (truth {new_scale}, sigma {s_scale:.4f})")
    assert abs(run.ekf.scale - new_scale) < min(0.05 * new_scale, 3 * s_scale)
    assert h.accepted > 1000


def test_bad_samples_are_skipped_and_a_non_finite_covariance_resets(flight):
    """IMU samples that are NaN or beyond the sensor's range are skipped and counted; a covariance
    gone non-finite is found at the next propagation: the filter resets and anchors again."""
    imu = imu_samples(flight, 200, seed=17)
    imu.accel_frd_mps2[2000] = (1e300, 0.0, 0.0)
    imu.gyro_frd_rps[2400] = (math.nan, 0.0, 0.0)
    vo, poses = _vo(flight, 17, 20.0)
    ekf = VisualInertialEkf(_config(flight, vo))

    def corrupt(k, pose, ekf):
        if k == 450:
            ekf.P[0, 0] = math.nan
            ekf.propagate(pose.arrival_ns - 1, imu.gyro_frd_rps[0], imu.accel_frd_mps2[0])
        return pose
    run = run_ekf(flight, ekf, dataclasses.replace(imu, t_ns=imu.t_ns[:4000]), poses, vo, before_pose=corrupt)
    h = run.ekf.health
    assert h.bad_imu == 2
    assert h.resets == 1 and "non-finite" in h.last_reset_reason
    assert np.isfinite(run.ekf.x).all() and np.isfinite(run.ekf.P).all() and run.ekf.anchored
    assert run.statuses["anchored"] == 2 and h.accepted > 400


def test_stale_out_of_order_and_early_poses(flight):
    imu = imu_samples(flight, 200, seed=18)
    vo, poses = _vo(flight, 18)
    short = VisualInertialEkf(_config(flight, vo, buffer_len=4))        # 20 ms of history: the VO is 40 ms late
    ekf = VisualInertialEkf(_config(flight, vo))
    k, j = 0, 0
    for j in range(int(3.0 * 200)):
        t = int(imu.t_ns[j])
        while poses[k].arrival_ns <= t:
            assert short.update_pose(poses[k].t_ns, poses[k].p_v_c, poses[k].q_v_c) is UpdateStatus.TOO_OLD
            ekf.update_pose(poses[k].t_ns, poses[k].p_v_c, poses[k].q_v_c)
            k += 1
        short.propagate(t, imu.gyro_frd_rps[j], imu.accel_frd_mps2[j])
        ekf.propagate(t, imu.gyro_frd_rps[j], imu.accel_frd_mps2[j])
    assert not short.anchored and ekf.anchored and ekf.health.accepted == k - 1
    p = poses[k - 2]
    assert ekf.update_pose(p.t_ns, p.p_v_c, p.q_v_c) is UpdateStatus.OUT_OF_ORDER
    p = poses[k]                                                   # captured after the newest IMU sample
    assert ekf.update_pose(int(imu.t_ns[j]) + 2_000_000, p.p_v_c, p.q_v_c) is UpdateStatus.DEFERRED
    n = ekf.health.updates
    ekf.propagate(int(imu.t_ns[j + 1]), imu.gyro_frd_rps[j + 1], imu.accel_frd_mps2[j + 1])
    assert ekf.health.updates == n + 1 and not ekf._pending


def test_ekf_estimate_reaches_the_fcu_as_vision(flight):
    """The companion's ODOMETRY, from the filter, is what the FCU's external-vision input fuses."""
    from pymavlink.dialects.v20 import development as mavlink

    from autopilot.attitude_estimator import AttitudeEstimator
    from autopilot.params import DEFINITIONS, ParamStore
    from autopilot.position_estimator import PositionEstimator
    from autopilot.vision_input import ExternalVision
    from companion.fcu_odometry import ekf_odometry
    run, _ = _run(flight, 19, t_end_s=10.0)
    ekf = run.ekf
    mav = mavlink.MAVLink(None)
    msg = ekf_odometry(mav, 10_000_000, ekf, reset_counter=0)
    msg = mavlink.MAVLink(None).decode(bytearray(msg.pack(mav)))             # over the wire
    assert (msg.estimator_type, msg.frame_id, msg.child_frame_id) == (
        mavlink.MAV_ESTIMATOR_TYPE_VIO, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
    assert msg.pose_covariance[0] == pytest.approx(ekf.P[0, 0], rel=1e-5)
    ev = ExternalVision(ParamStore(DEFINITIONS), PositionEstimator(), AttitudeEstimator())
    assert ev.handle(msg, 10_000_000)
    assert ev.pos_est.p_ned_m == pytest.approx(tuple(ekf.p_w_i), abs=1e-5)
    ev.pos_est.predict((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -9.80665), 0.001)
    assert ev.handle(ekf_odometry(mav, 10_001_000, ekf), 10_001_000)
    v_ned = dcm(ekf.q_w_i) @ (dcm(ekf.q_w_i).T @ ekf.v_w_i)
    assert np.allclose(v_ned, ekf.v_w_i)
    assert ev.stats.fused == 2 and ev.stats.unsupported == 0


# --------------------------------------------------------------------------- absolute poses (ground station)
def _drifting_run(flight, with_fixes: bool, seed=21, drift_mps=(0.03, -0.02, 0.0), t_fix0_s=8.0, latency_s=0.3):
    """The VO's world drifts away (drift_mps, metres per second of flight, from 5 s); with_fixes:
    absolute IMU poses in the filter's world (the truth there, 3 cm and 0.3 deg of noise) at 1 Hz
    from t_fix0_s, each arriving latency_s after its stamp. Returns (position error at the end, m,
    the filter)."""
    rng = np.random.default_rng(seed)
    drift = np.asarray(drift_mps)
    frame = {}
    fixes = []

    def hook(k, pose, ekf):
        t = pose.t_ns * 1e-9
        if ekf.anchored and "C" not in frame:
            q_ft, off = filter_world_from_truth(ekf, vo.q_v_w, vo.p_w_v, vo.scale)
            frame.update(C=dcm(q_ft), q=q_ft, off=off)
        if t > 5.0:
            pose = dataclasses.replace(pose, p_v_c=pose.p_v_c + SCALE * dcm(vo.q_v_w) @ drift * (t - 5.0))
        if with_fixes and "C" in frame:
            if t >= t_fix0_s + len(fixes) and t < DURATION_S - 1:
                i = flight.index(int(pose.t_ns // 1000))
                p = frame["C"] @ flight.p_ned_m[i] + frame["off"] + rng.normal(0, 0.03, 3)
                q = qmul(qmul(frame["q"], flight.q_wxyz[i]), qexp(rng.normal(0, math.radians(0.3), 3)))
                fixes.append([pose.t_ns, pose.t_ns + int(latency_s * 1e9), p, q, None])
            for f in fixes:
                if f[4] is None and f[1] <= pose.arrival_ns:
                    f[4] = ekf.update_world_pose(f[0], f[2], f[3], np.diag([0.03 ** 2] * 3 + [math.radians(0.3) ** 2] * 3))
        return pose

    from companion.ekf import filter_world_from_truth
    vo, poses = _vo(flight, seed)
    imu = imu_samples(flight, 200, seed=seed)
    ekf = VisualInertialEkf(_config(flight, vo, world_drift_mps=0.05))   # the drift rate this VO has
    run_ekf(flight, ekf, imu, poses, vo, before_pose=hook)
    i = flight.index(int(imu.t_ns[-1] // 1000))
    err = float(np.linalg.norm(ekf.p_w_i - (frame["C"] @ flight.p_ned_m[i] + frame["off"])))
    return err, ekf, fixes


def test_absolute_poses_bound_the_drift_of_the_vo(flight):
    """A VO whose world drifts 3.6 cm/s: without absolute poses the filter follows it (about a metre
    off after 35 s); with one per second, each 0.3 s late, it stays within a few centimetres, the
    anchor carried along so that the VO does not pull it back, and no pose is refused."""
    err_free, _, _ = _drifting_run(flight, with_fixes=False)
    err_fix, ekf, fixes = _drifting_run(flight, with_fixes=True)
    print(f"\nposition error after 40 s: VO alone {err_free:.2f} m, with absolute poses at 1 Hz {err_fix:.3f} m")
    assert err_free > 0.8
    assert err_fix < 0.12
    assert ekf.health.world_accepted == len(fixes) >= 25 and ekf.health.world_rejected == 0
    assert ekf.health.resets == 0


def test_absolute_pose_refusals(flight):
    vo, poses = _vo(flight, 3)
    ekf = VisualInertialEkf(_config(flight, vo))
    assert ekf.update_world_pose(10**9, (0, 0, 0), (1, 0, 0, 0)) is UpdateStatus.UNINITIALISED
    imu = imu_samples(flight, 200, seed=3)
    run_ekf(flight, ekf, imu, poses, vo)
    assert ekf.update_world_pose(ekf.t_ns, (np.nan, 0, 0), (1, 0, 0, 0)) is UpdateStatus.INVALID
    assert ekf.update_world_pose(ekf.t_ns, (0, 0, 0), (2, 0, 0, 0)) is UpdateStatus.INVALID
    assert ekf.update_world_pose(1, (0, 0, 0), (1, 0, 0, 0)) is UpdateStatus.TOO_OLD      # before the buffer
    assert ekf.health.world_too_old == 1
    far = ekf.p_w_i + np.array([50.0, 0.0, 0.0])                                              # 50 m off: the gate
    assert ekf.update_world_pose(ekf.t_ns + 1, ekf.p_w_i, ekf.q_w_i) is UpdateStatus.INVALID             # the future
    assert ekf.update_world_pose(ekf._last_meas_ns - 200_000_000, far, ekf.q_w_i) is UpdateStatus.REJECTED
    assert ekf.health.world_rejected == 1 and ekf.health.resets == 0


def test_a_change_of_world_moves_the_estimate_and_nothing_else(flight):
    """transform_world (the estimate re-based into the ground station's map) in the middle of a
    flight: from then on the filter is the same filter written in the other frame - every later
    state is the untouched run's, turned and shifted, to rounding - and it keeps taking the VO's
    poses as before (eqs. 2-3 are invariant under the change)."""
    psi, t = math.radians(23.0), np.array([12.5, -7.25, 0.8])
    R = rot_z(psi)
    qz = np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])

    def hook(k, pose, ekf):
        if pose.t_ns >= 20 * 10**9 and ekf.health.world_changes == 0:
            ekf.transform_world(psi, t)
        return pose

    plain, _ = _run(flight, 7)
    moved, _ = _run(flight, 7, before_pose=hook)
    a, b = plain.ekf, moved.ekf
    assert b.health.world_changes == 1 and b.health.resets == a.health.resets == 0
    assert b.health.accepted == a.health.accepted and b.health.rejected == a.health.rejected
    assert np.allclose(b.p_w_i, R @ a.p_w_i + t, atol=1e-6)
    assert np.allclose(b.v_w_i, R @ a.v_w_i, atol=1e-7)
    assert abs(abs(float(np.dot(b.q_w_i, qmul(qz, a.q_w_i)))) - 1.0) < 1e-9
    assert b.scale == pytest.approx(a.scale, rel=1e-9)
    T = np.eye(N_E)
    T[0:3, 0:3] = T[3:6, 3:6] = R
    T[22:24, 22:24] = R[:2, :2]
    assert np.allclose(b.P, T @ a.P @ T.T, atol=1e-10)


def test_a_change_of_scene_depth_widens_the_vision_scale_and_tilt_before_its_correction(flight):
    """The VO's world walks with the log of its scene depth (a monocular VO climbing): a pose with
    depth_step s gets s times the configured variance of scale (relative) and tilt on its prior
    covariance, and nothing else; a fixed scale gets none; depth_step 0 is the plain update."""
    import copy
    from companion.ekf import E_THVW
    walk = dict(depth_walk_scale=0.02, depth_walk_tilt_rad=math.radians(0.5))
    for fixed in (frozenset(), frozenset({"scale"})):
        run, _ = _run(flight, 16, cfg_kw=dict(walk, fixed=fixed), t_end_s=12.0)
        a = run.ekf
        b, c = copy.deepcopy(a), copy.deepcopy(a)
        _, poses = _vo(flight, 16)
        pose = next(p for p in poses if a._last_meas_ns < p.t_ns <= a.t_ns)
        assert a.update_pose(pose.t_ns, pose.p_v_c, pose.q_v_c, depth_step=0.4) is UpdateStatus.ACCEPTED
        assert b.update_pose(pose.t_ns, pose.p_v_c, pose.q_v_c) is UpdateStatus.ACCEPTED
        assert c.update_pose(pose.t_ns, pose.p_v_c, pose.q_v_c, depth_step=0.0) is UpdateStatus.ACCEPTED
        assert np.array_equal(b.x, c.x) and np.array_equal(b.P, c.P)
        d = a.P_prior - b.P_prior
        want = np.zeros_like(d)
        if not fixed:
            want[E_L, E_L] = (0.02 * b.x_prior[16]) ** 2 * 0.4
        want[E_THVW, E_THVW] = np.eye(2) * math.radians(0.5) ** 2 * 0.4
        assert np.allclose(d, want, rtol=1e-9, atol=1e-15), np.argwhere(~np.isclose(d, want, atol=1e-15))
        assert not np.allclose(a.x, b.x)                     # the wider prior moved the correction
