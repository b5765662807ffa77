"""Vision-only flight (issue 7): the companion's VO + EKF (companion/vision_nav.py) are the FCU's only
position source - motion capture and GPS off - over the firefighter world, and the NMPC follows
a path on the FCU's vision-fed estimate; when the vision stops, the FCU flies on propagation and
its position-loss failsafe lands it. Everything runs on simulation time; no assertion is on
wall-clock time."""
import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import development as mavlink

from autopilot.fcu import ImuMean
from common.errors import SflyError
from common.rotations import dcm_to_quat
from common.rotations import qconj, qexp, qlog, qmul, so3_left_jacobian
from companion.vision_nav import VisionNavConfig, VisionNavError, vo_measurement
from companion.vo import VoResult, VoState
from tools.fly import VISION_TAKEOFF_ALT_M, FlyOptions, run_flight
from tools.vision_flight import check_path, rounded_rectangle, vision_path

# its module fixture made once (xdist makes it per worker)
pytestmark = [pytest.mark.timeout(900), pytest.mark.xdist_group("vision_flight")]

UNLIMITED_MS = 1e6                  # the NMPC's step budget: never overrun (no wall-clock dependence)
STOP_S = 30.0                       # the vision node stops here, in the hold at the end of the path


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """Arm on the pad (the filter aligned there), take off to 3 m (the VO initialises in the
    climb), 12 m east climbing to 4 m and back, hold; the vision node stops at 30 s."""
    out = tmp_path_factory.mktemp("vision") / "run"
    f = run_flight(out, FlyOptions(nav="vision", trajectory="short", budget_ms=UNLIMITED_MS, vision_stop_s=STOP_S))
    return out, f


def test_flies_the_path_on_vision_alone(flight):
    out, f = flight
    r, v = f.results, f.sim.vehicles[0]
    cfg = json.loads((out / "config.json").read_text())["scenario"]
    assert cfg["sensors"]["mocap"] is False and cfg["sensors"]["gps"] is False and cfg["world"] == "firefighter"
    assert v.fcu._seen_us["mocap"] < 0 and v.fcu._seen_us["gps"] < 0          # the FCU never had either
    st = v.fcu.vision.stats
    assert st.fused > 1000 and st.unsupported == 0 and st.frame_resets == 0
    # the NMPC followed the reference on the FCU's vision-fed estimate: ground truth against it
    print(f"\nvision flight: truth vs reference RMS {100 * r['rms_error_m']:.1f} cm, max {100 * r['max_error_m']:.1f} cm "
          f"over {r['tracked_s']:.1f} s; estimate ATE {100 * r['navigation']['ate_rmse_m']:.1f} cm, final drift "
          f"{100 * r['navigation']['final_drift_m']:.1f} cm over {r['navigation']['path_length_m']:.1f} m")
    assert r["tracked_s"] > 18.0 and r["navigation"]["path_length_m"] > 20.0
    assert r["rms_error_m"] < 0.2 and r["max_error_m"] < 0.5
    east = f.truth[(f.truth[:, 0] > r["engaged_s"]) & (f.truth[:, 0] < r["reference_end_s"]), 2]
    assert east.max() == pytest.approx(12.0, abs=0.3)
    nav = r["navigation"]
    assert nav["ate_rmse_m"] < 0.2 and nav["max_error_m"] < 0.4 and nav["final_drift_m"] < 0.3


def test_the_filter_starts_on_the_pad_and_the_vo_in_the_climb(flight):
    out, f = flight
    node, s = f.nav_node, f.results["vision_node"]
    assert s["alignments"] >= 1 and s["ekf_resets"] == 0 and s["updates"].get("rejected", 0) < 10
    # HIGHRES_IMU asked for at 200 Hz and given
    assert node.stats.imu_samples == pytest.approx(200 * STOP_S, rel=0.02)
    # the first VO pose during the take-off climb, before the node takes over, below 3 m
    t0 = s["vo_first_pose_s"]
    alt = -np.interp(t0, f.truth[:, 0], f.truth[:, 3])
    assert t0 < f.results["engaged_s"] and 0.3 < alt < VISION_TAKEOFF_ALT_M
    assert s["anchored_s"] == pytest.approx(t0, abs=0.2)
    # the VO's unit measured by the filter's inertial positions: the scale starts near 1 and converges
    assert s["vo_unit_m"] > 0.02
    nav = f.results["navigation"]
    print(f"\nscale: final error {nav['scale_error_final_pct']:+.2f} %, RMS {nav['scale_error_rms_pct']:.2f} %")
    assert abs(nav["scale_error_final_pct"]) < 3.0 and nav["scale_error_rms_pct"] < 3.0
    sc = np.array(node.scale_rows)
    late = sc[sc[:, 0] > f.results["engaged_s"]]
    assert abs(late[:, 1] / late[-1, 1] - 1.0).max() < 0.05 and late[-1, 2] < 0.03 * late[-1, 1]


def test_estimate_tum_is_readable_by_evo_in_the_truths_frame(flight):
    from evo.core import metrics, sync
    from evo.tools import file_interface
    out, f = flight
    est = file_interface.read_tum_trajectory_file(str(out / "estimate.tum"))
    ref = file_interface.read_tum_trajectory_file(str(out / "groundtruth.tum"))
    assert len(est.timestamps) > 1000
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.006)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))                      # no alignment: both are local NED
    ate = ape.get_statistic(metrics.StatisticsType.rmse)
    assert ate < 0.2
    for name in ("estimate_axes.png", "scale.png", "top_view.png", "tracking.png", "flight.png"):
        assert (out / name).stat().st_size > 10_000, name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["tracking"]["navigation"]["ate_rmse_m"] == pytest.approx(f.results["navigation"]["ate_rmse_m"])


def test_when_the_vision_stops_the_fcu_dead_reckons_then_lands(flight):
    out, f = flight
    v = f.sim.vehicles[0]
    prm = v.fcu.params
    tout_s = prm.get("EKF2_NOAID_TOUT") * 1e-6                                  # us -> s
    texts = v.pilot.statustext
    lost = [t for t, s in texts if s.startswith("Position lost")]
    failsafe = [t for t, s in texts if s == "Failsafe: position lost, landing"]
    assert f.nav_node.stopped and lost and failsafe
    assert lost[0] == pytest.approx(STOP_S + tout_s, abs=0.3)
    assert failsafe[0] == pytest.approx(lost[0] + prm.get("COM_POS_FS_DELAY"), abs=0.2)
    # on propagation until then: near where it was
    tr = f.truth
    at_stop = np.array([np.interp(STOP_S, tr[:, 0], tr[:, 1 + i]) for i in range(3)])
    dr = tr[(tr[:, 0] >= STOP_S) & (tr[:, 0] < failsafe[0]), 1:4] - at_stop
    print(f"\ndead reckoning {failsafe[0] - STOP_S:.1f} s: drifted {np.hypot(dr[:, 0], dr[:, 1]).max():.2f} m "
          f"horizontally, {np.abs(dr[:, 2]).max():.2f} m vertically")
    # (~1.2 m: the FCU's own dead reckoning, its accelerometer bias and attitude as learnt on vision)
    assert np.hypot(dr[:, 0], dr[:, 1]).max() < 2.0 and np.abs(dr[:, 2]).max() < 0.5
    # then it descends without horizontal control (PX4's Descend: the position is invalid), its
    # height held by the barometer, and lands and disarms, resting on its gear on whatever is
    # under it (it drifts on: the apron has boxes and pallets)
    assert any(s == "Landing detected" for t, s in texts if t > failsafe[0])
    assert not v.fcu.commander.armed and f.results["landed"]
    ground = float(f.sim.world.height_at(tr[-1, 1], tr[-1, 2]))
    assert -tr[-1, 3] == pytest.approx(ground + f.sim.airframe.gear_height_m, abs=0.1)
    assert np.abs(np.diff(tr[-100:, 3])).max() < 1e-3                   # at rest


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_the_long_flight_drifts_less_than_half_a_metre(tmp_path):
    """The demo (paper Fig. 15): five loops round the equipment hall, over 350 m on vision alone;
    the short flight above covers the same code (about 8 minutes on two cores)."""
    f = run_flight(tmp_path / "run", FlyOptions(nav="vision", budget_ms=UNLIMITED_MS))
    nav, node = f.results["navigation"], f.results["vision_node"]
    print(f"\nlong vision flight: final drift {nav['final_drift_m']:.2f} m over {nav['path_length_m']:.0f} m, "
          f"RMS ATE {nav['ate_rmse_m']:.2f} m, scale error {nav['scale_error_final_pct']:+.2f} %")
    assert nav["path_length_m"] > 350.0 and nav["final_drift_m"] < 0.5 and nav["ate_rmse_m"] < 0.3
    assert abs(nav["scale_error_final_pct"]) < 2.0 and nav["scale_error_rms_pct"] < 2.0
    assert node["ekf_resets"] == 0 and f.results["landed"] and f.results["max_error_m"] < 1.0


# --------------------------------------------------------------------------- parts on their own
def test_vo_pose_covariance_maps_to_the_filters_noise():
    """vo_measurement's first-order map from OpenCV's (rvec, tvec) covariance to (camera centre,
    attitude in the camera frame), checked against finite differences."""
    import cv2
    rng = np.random.default_rng(4)
    for _ in range(10):
        r = rng.standard_normal(3)
        r *= rng.uniform(0.1, 3.0) / np.linalg.norm(r)         # OpenCV's rotation vectors: |r| < pi
        t = rng.standard_normal(3) * 3
        R_cw = cv2.Rodrigues(r)[0]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_cw.T, -R_cw.T @ t
        cov = np.diag(rng.uniform(1e-6, 1e-4, 6))
        res = VoResult(0, VoState.TRACKING, T, cov)
        p0, q0, R = vo_measurement(res, 1.0)
        # Monte-Carlo-free check: push every basis perturbation through and compare with J
        J = np.zeros((6, 6))
        h = 1e-6
        for k in range(6):
            d = np.zeros(6)
            d[k] = h
            R2 = cv2.Rodrigues(r + d[:3])[0]
            t2 = t + d[3:]
            C2 = -R2.T @ t2
            q2 = dcm_to_quat(R2.T)
            J[:3, k] = (C2 - p0) / h
            J[3:, k] = qlog(qmul(qconj(q0), q2)) / h           # right perturbation of q_v_c
        assert np.allclose(J @ cov @ J.T, R, rtol=1e-3, atol=1e-12)
        # and metres: the position rows scale with the unit
        _, _, R2 = vo_measurement(res, 0.5)
        assert np.allclose(R2[:3, :3], 0.25 * R[:3, :3]) and np.allclose(R2[3:, 3:], R[3:, 3:])
    # the left Jacobian: Exp(r + dr) = Exp(J_l dr) Exp(r)
    r, dr = np.array([0.3, -1.2, 0.8]), np.array([1e-6, -2e-6, 1.5e-6])
    lhs = qexp(r + dr)
    rhs = qmul(qexp(so3_left_jacobian(r) @ dr), qexp(r))
    assert np.allclose(qlog(qmul(qconj(rhs), lhs)), 0.0, atol=1e-11)


def test_highres_imu_is_the_mean_since_the_links_last_report():
    m = ImuMean()
    assert m.since(1, 7, (1, 2, 3), (4, 5, 6)) == (7, (1, 2, 3), (4, 5, 6))        # nothing yet: the reading
    for k in range(5):
        m.add(1000 * (k + 1), (k, 0.0, 0.0), (0.0, 0.0, -9.8 - k))
    t, g, a = m.since(1, 5000, None, None)
    assert t == 3000 and g == pytest.approx((2.0, 0.0, 0.0)) and a == pytest.approx((0.0, 0.0, -11.8))
    m.add(6000, (10.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert m.since(1, 6000, None, None) == (6000, (10.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert m.since(2, 6000, None, None)[0] == 3500                                   # another link: all six


def test_the_fcu_honours_a_200_hz_highres_imu_request():
    import dataclasses
    from autopilot.telemetry import ONBOARD_RATES_HZ
    from common.config import Scenario
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    from tools.sim import Simulation
    sim = Simulation(dataclasses.replace(Scenario(), plan=()), gcs_url=None, speed=0)
    v = sim.vehicles[0]
    a, b = memory_pair("companion")
    v.fcu.add_link(MavEndpoint(b, sysid=1, compid=1), ONBOARD_RATES_HZ, internal=True)
    ep = MavEndpoint(a, sysid=1, compid=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    ep.send(ep.mav.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 5000, 0, 0, 0, 0, 0))
    imu, acks = [], []
    while sim.t_us < 1_500_000:
        sim.run((sim.t_us + 1000) * 1e-6)
        for msg in ep.receive():
            if msg.get_type() == "HIGHRES_IMU" and msg.time_usec > 500_000:
                imu.append(msg)
            elif msg.get_type() == "COMMAND_ACK":
                acks.append(msg.result)
    assert acks == [mavlink.MAV_RESULT_ACCEPTED]
    assert len(imu) == pytest.approx(200, abs=2)
    dt = np.diff([m.time_usec for m in imu])
    assert np.all(dt == 5000)                             # the mean time of five 1 kHz readings
    # at rest: the mean is the specific force; the noise of a mean of five, not of one reading
    az = np.array([m.zacc for m in imu])
    assert az.mean() == pytest.approx(-9.80665, abs=0.05)
    density = sim.airframe.sensors.imu.accel_noise_density
    assert az.std() == pytest.approx(density * math.sqrt(200), rel=0.35)      # not sqrt(1000): a mean of five


def test_vision_paths_clear_the_structures_and_stay_in_the_world():
    from bridge.worldgen import firefighter_area
    from companion.trajectory import Waypoints
    world = firefighter_area(1)
    for name in ("loops", "short"):
        p = vision_path(name)
        traj = Waypoints(p.points_ned_m, np.zeros(len(p.points_ned_m)), p.speed_mps).trajectory(
            (0.0, 0.0, -VISION_TAKEOFF_ALT_M), 0.0, 2.0)
        s = traj.sample(np.linspace(0.0, traj.duration_s, int(traj.duration_s * 20)))
        c = check_path(s.p_ned_m, world)
        assert c["min_clearance_m"] >= 3.0 and c["footprint_margin_m"] >= 0.0
    loops = vision_path("loops")
    assert loops.length_m > 350.0 and np.all(-loops.points_ned_m[:, 2] <= 10.0)
    # the tower (8.3 m) is not cleared at 6 m; nor is the world edge with the camera's footprint
    tower = rounded_rectangle(30.0, 14.0, 40.0, 24.0, 3.0, -6.0)
    with pytest.raises(SflyError, match="clears the ground by only"):
        check_path(tower, world)
    with pytest.raises(SflyError, match="footprint leaves the world"):
        check_path(np.array([[0.0, 30.0, -12.0], [0.0, 35.0, -12.0]]), world)


def test_vision_nav_config_checks_its_rates():
    with pytest.raises(VisionNavError, match="at least 200 Hz"):
        VisionNavConfig(imu_rate_hz=100)
    with pytest.raises(VisionNavError, match="must divide"):
        VisionNavConfig(odometry_rate_hz=30 * 7)
