"""The FCU on external vision (EKF2_EV_*): ODOMETRY from a companion link drives the position
estimator when motion capture is off; without it the FCU dead-reckons, declares the position
lost after EKF2_NOAID_TOUT and lands COM_POS_FS_DELAY later."""
import dataclasses
import math
from collections import deque

import numpy as np
import pytest
from pymavlink.dialects.v20 import development as mavlink

from autopilot.attitude_estimator import AttitudeEstimator
from autopilot.params import DEFINITIONS, ParamStore
from autopilot.position_estimator import PositionEstimator
from autopilot.vision_input import ExternalVision
from common.config import PlanStep, Scenario
from common.links import memory_pair
from common.mavlink_io import MavEndpoint
from common.rotations import qexp, qmul
from companion.fcu_odometry import odometry_message
from tools.sim import Simulation

pytestmark = pytest.mark.xdist_group("external_vision")  # its module fixtures made once (xdist makes them per worker)

SIGMA_P, SIGMA_Q, SIGMA_V = 0.01, math.radians(0.5), 0.03
DELAY_US = 40_000


class VisionNode:
    """A companion that streams the vehicle's pose from ground truth (+ noise) as VIO ODOMETRY at
    30 Hz, each pose 40 ms old when it is sent and stamped with its capture time."""

    def __init__(self, endpoint: MavEndpoint, seed: int):
        self.ep = endpoint
        self.rng = np.random.default_rng(seed)
        self.history: deque = deque(maxlen=200)
        self.next_us = 0
        self.streaming = True
        self.sent = 0
        self.change = None                 # (from t_us, FrameChange): poses in another frame from then on

    def spin(self, t_us: int, state) -> None:
        self.ep.receive()                                        # telemetry: not needed here
        self.history.append((t_us, state.p_ned_m.copy(), state.q_wxyz.copy(), state.v_ned_mps.copy()))
        if not self.streaming or t_us < self.next_us:
            return
        self.next_us = t_us + 33_333
        stamp = t_us - DELAY_US
        past = [h for h in self.history if h[0] <= stamp]
        if not past:
            return
        _, p, q, v = past[-1]
        n = self.rng.standard_normal(9)
        q_m = qmul(q, qexp(SIGMA_Q * n[3:6]))
        R = _dcm(q)
        v_body = R.T @ v + SIGMA_V * n[6:9]
        pose_cov = np.diag([SIGMA_P ** 2] * 3 + [SIGMA_Q ** 2] * 3)
        vel_cov = np.diag([SIGMA_V ** 2] * 3 + [0.0] * 3)
        p_m, reset = p + SIGMA_P * n[:3], 0
        if self.change is not None and stamp >= self.change[0]:
            c = self.change[1]
            p_m, q_m, reset = np.array(c.point(p_m)), qmul(np.array([math.cos(c.yaw_rad / 2), 0, 0,
                                                                        math.sin(c.yaw_rad / 2)]), q_m), 1
        self.ep.send(odometry_message(self.ep.mav, stamp, p_m, q_m, v_body, None, pose_cov, vel_cov, reset))
        self.sent += 1


def _dcm(q):
    from common.rotations import quat_to_dcm as dcm
    return dcm(q)


def _fly_on_vision(duration_s: float, seed: int, row, before_spin=None):
    """Mocap off; the test node's vision from 0.2 s; arm 1 s, take off to 2 m. row(sim, v) is
    recorded every 10 ms; before_spin(t_us, node) runs before each of the node's turns."""
    sc = dataclasses.replace(Scenario(), duration_s=duration_s,
                             sensors=dataclasses.replace(Scenario().sensors, mocap=False),
                             plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 2.0)))
    sim = Simulation(sc, gcs_url=None, speed=0)
    v = sim.vehicles[0]
    a, b = memory_pair("companion")
    v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1), internal=True)
    node = VisionNode(MavEndpoint(a, sysid=v.sysid, compid=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY), seed=seed)
    rows = []
    step = 1_000_000 // sc.hil_rate_hz
    while sim.t_us < sc.duration_s * 1e6:
        if sim.t_us >= 200_000:
            if before_spin is not None:
                before_spin(sim.t_us, node)
            node.spin(sim.t_us, v.bridge.fdm.state())
        sim.run((sim.t_us + step) * 1e-6)
        if sim.t_us % 10_000 == 0:
            rows.append(row(sim, v))
    return sim, v, node, rows


@pytest.fixture(scope="module")
def vision_flight():
    """Hover on vision; vision stops at 14 s."""
    stop_us = 14_000_000

    def row(sim, v):
        return (sim.t_us * 1e-6, *v.bridge.state.p_ned_m, *v.fcu.pos_est.p_ned_m, v.fcu.commander.mode.label,
                v.fcu._landed_state())

    def stop(t_us, node):
        node.streaming = t_us < stop_us

    sim, v, node, rows = _fly_on_vision(28.0, 3, row, stop)
    return sim, v, node, rows, stop_us * 1e-6


def test_hover_on_external_vision(vision_flight):
    sim, v, node, rows, stop_s = vision_flight
    assert node.sent > 300
    assert v.fcu.vision.stats.fused > 0.95 * node.sent and v.fcu.vision.stats.unsupported == 0
    assert v.fcu.vision.stats.last_delay_s == pytest.approx(DELAY_US * 1e-6, abs=2e-3)
    hover = np.array([r[1:4] for r in rows if 6.0 <= r[0] < stop_s])
    err = hover - np.array([0.0, 0.0, -2.0])
    rms_h, rms_v = np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))), np.sqrt(np.mean(err[:, 2] ** 2))
    print(f"\nhover on vision: {100 * rms_h:.1f} cm horizontal, {100 * rms_v:.1f} cm vertical RMS")
    assert rms_h < 0.05 and rms_v < 0.05
    texts = [t for _, t in v.pilot.statustext]
    assert "Takeoff complete, holding" in texts


def test_vision_loss_dead_reckons_then_lands(vision_flight):
    sim, v, node, rows, stop_s = vision_flight
    prm = v.fcu.params
    tout_s = prm.get("EKF2_NOAID_TOUT") * 1e-6 + prm.get("COM_POS_FS_DELAY")      # us -> s; s
    assert tout_s == pytest.approx(6.0)
    texts = v.pilot.statustext
    lost = [t for t, s in texts if s.startswith("Position lost")]
    failsafe = [t for t, s in texts if s == "Failsafe: position lost, landing"]
    assert lost and failsafe
    assert lost[0] == pytest.approx(stop_s + 5.0, abs=0.2)
    assert failsafe[0] == pytest.approx(stop_s + tout_s, abs=0.2)
    # on inertial propagation until the failsafe: still holding, near where it was
    dr = np.array([r[1:4] for r in rows if stop_s <= r[0] < failsafe[0] - 0.1])
    print(f"\ndead reckoning {failsafe[0] - stop_s:.1f} s: drifted {np.max(np.hypot(dr[:, 0], dr[:, 1])):.2f} m "
          f"horizontally, {np.max(np.abs(dr[:, 2] + 2.0)):.2f} m vertically")
    assert np.all(np.abs(dr[:, 2] + 2.0) < 0.3)
    assert np.max(np.hypot(dr[:, 0], dr[:, 1])) < 1.0        # the gyro bias learnt against vision drifts
    assert all(r[7] == "Hold" for r in rows if stop_s <= r[0] < failsafe[0] - 0.1)
    # then it lands and disarms
    assert any(s == "Landing detected" for t, s in texts if t > failsafe[0])
    assert any(s == "Disarmed" for t, s in texts if t > failsafe[0])
    assert rows[-1][8] == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert rows[-1][3] == pytest.approx(-0.12, abs=0.03)         # resting on its gear
    assert not v.fcu.commander.armed


@pytest.fixture(scope="module")
def reframed_hover():
    """Hover at 2 m on vision; from 8 s the companion's poses are in another frame (turned 30 deg,
    shifted 5 m north, 3 m west, 0.5 m down) with reset_counter stepped, as when its estimate is
    re-based into the ground station's map."""
    from common.frames import FrameChange
    change = FrameChange(math.radians(30.0), (5.0, -3.0, 0.5))

    def row(sim, v):
        sp = v.fcu.commander.setpoint
        return (sim.t_us * 1e-6, *v.bridge.state.p_ned_m, *v.fcu.pos_est.p_ned_m,
                *v.fcu.home_ned(v.fcu.pos_est.p_ned_m), sp.p_ned_m if sp else None)

    def reframe(t_us, node):
        node.change = (8_000_000, change)

    sim, v, node, rows = _fly_on_vision(16.0, 4, row, reframe)
    return sim, v, change, rows


def test_a_vision_frame_change_moves_the_fcu_not_the_vehicle(reframed_hover):
    """The FCU takes the new frame as PX4 takes an external-vision reset: its estimate, its hold
    setpoint and its home move by the change, global positions stay, and the vehicle stays put."""
    sim, v, change, rows = reframed_hover
    ev = v.fcu.vision.stats
    assert ev.frame_resets == 1 and ev.last_frame_change.yaw_rad == pytest.approx(change.yaw_rad, abs=math.radians(1.5))
    assert np.allclose(ev.last_frame_change.t_m, change.t_m, atol=0.1)
    truth = np.array([r[1:4] for r in rows])
    t = np.array([r[0] for r in rows])
    before, after = truth[(t > 6.0) & (t < 8.0)], truth[t > 8.1]
    moved = np.max(np.linalg.norm(after - before.mean(axis=0), axis=1))
    print(f"\nframe change in a hover: the vehicle moved at most {moved * 100:.1f} cm")
    assert moved < 0.08
    # the FCU's estimate is in the new frame, its home-NED view (geodetic) where it was
    est_new = np.array([r[4:7] for r in rows])[t > 9.0]
    want = np.array([change.point(p) for p in truth[t > 9.0]])
    assert np.max(np.linalg.norm(est_new - want, axis=1)) < 0.1
    home_view = np.array([r[7:10] for r in rows])[t > 9.0]
    assert np.max(np.linalg.norm(home_view - truth[t > 9.0], axis=1)) < 0.1
    sp = np.array(rows[-1][10])
    assert np.linalg.norm(sp - np.array(change.point(before.mean(axis=0)))) < 0.1
    x, y, z = v.fcu.frame.point((0.0, 0.0, 0.0))
    assert (x, y, z) == pytest.approx(change.t_m, abs=0.1)
    assert v.fcu.pos_est.resets >= 2                 # the first fix, the change: ODOMETRY's reset_counter


# --------------------------------------------------------------------------- the input on its own
def _vision(**params):
    store = ParamStore(DEFINITIONS)
    for k, val in params.items():
        store.set(k, val)
    return ExternalVision(store, PositionEstimator(), AttitudeEstimator()), store


def _odom(mav, t_us, p, frame=mavlink.MAV_FRAME_LOCAL_NED, est=mavlink.MAV_ESTIMATOR_TYPE_VIO, reset=0, v=None):
    cov = np.diag([0.01 ** 2] * 3 + [0.01 ** 2] * 3)
    msg = odometry_message(mav, t_us, p, (1.0, 0.0, 0.0, 0.0), v, None, cov, None if v is None else cov, reset)
    msg.frame_id, msg.estimator_type = frame, est
    return msg


def test_vision_input_frames_gates_and_resets():
    ev, store = _vision()
    mav = mavlink.MAVLink(None)
    pe = ev.pos_est
    for k in range(5):
        pe.predict((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -9.80665), 0.001)
    assert ev.handle(_odom(mav, 0, (1.0, 2.0, -3.0)), 5000)
    assert pe.p_ned_m == pytest.approx((1.0, 2.0, -3.0))
    assert not ev.handle(_odom(mav, 0, (1.0, 2.0, -3.0), frame=mavlink.MAV_FRAME_BODY_FRD), 5000)
    assert ev.stats.unsupported == 1
    assert not ev.is_vision(_odom(mav, 0, (0, 0, 0), est=mavlink.MAV_ESTIMATOR_TYPE_MOCAP))
    # an outlier 5 m away fails the 5-sigma gate on every axis (attitude aside)
    store.set("EKF2_EV_CTRL", 7)
    assert not ev.handle(_odom(mav, 0, (6.0, 7.0, 2.0)), 6000)
    assert ev.stats.gated == 3 and pe.p_ned_m == pytest.approx((1.0, 2.0, -3.0), abs=1e-3)
    # ... unless the frame was reset (reset_counter changed): then it restarts there
    assert ev.handle(_odom(mav, 0, (6.0, 7.0, 2.0), reset=1), 7000)
    assert ev.stats.frame_resets == 1 and pe.p_ned_m == pytest.approx((6.0, 7.0, 2.0))
    # horizontal only: the height is left alone
    store.set("EKF2_EV_CTRL", 1)
    ev.handle(_odom(mav, 0, (6.01, 7.01, 2.5), reset=1), 8000)
    assert pe.p_ned_m[2] == pytest.approx(2.0, abs=1e-6)
    # VISION_POSITION_ESTIMATE is vision too
    vpe = mav.vision_position_estimate_encode(9000, 6.0, 7.0, 2.0, 0.0, 0.0, 0.0, [math.nan] * 21, 1)
    assert ev.is_vision(vpe) and ev.handle(vpe, 9000)


def test_delayed_position_is_compared_with_the_past():
    """Constant 1 m/s: a position 50 ms old, fused as if current, pulls the estimate back by
    ~5 cm; compared with the state of its time it does not."""
    out = {}
    for delay in (0.0, 0.05):
        pe = PositionEstimator()
        pe.update_position((0.0, 0.0, 0.0), 0.01)
        pe._v = [1.0, 0.0, 0.0]
        t = 0.0
        for k in range(3000):
            pe.predict((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -9.80665), 0.001)
            t += 0.001
            if k % 33 == 32:
                pe.update_position((t - 0.05, 0.0, 0.0), 0.01, delay_s=delay)
        out[delay] = pe.p_ned_m[0] - t
    assert abs(out[0.05]) < 0.005
    assert out[0.0] < -0.02
