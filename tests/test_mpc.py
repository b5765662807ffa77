"""Companion position control: the NMPC (CasADi, HPIPM), its PID fallback and the offboard node,
alone and in the closed loop with JSBSim, the emulated FCU and MAVLink (`sfly fly`).

Accuracy is measured on the bridge's ground truth. No assert depends on how fast this machine
is: the closed-loop runs give the NMPC an unlimited step budget except where a budget overrun is
the point, and the solve-time figures live in tools/bench/mpc.py."""
import json
import logging
import math
import subprocess

import numpy as np
import pytest
from pymavlink.dialects.v20 import development as mavlink

import airframes
from companion.control import AttitudeCommand, ControlLimits, ControlStep, Fallback, VehicleState
from companion.mpc import MpcConfig, Nmpc
from companion.offboard_control import OffboardControlNode, SetpointPlan, TrajectoryPlan
from companion.position_pid import PositionPid
from companion.trajectory import FigureEight, FlatOutput, SetpointStream, Timed, min_snap
from conftest import ROOT, SFLY
from tools.fly import FlyOptions, fly_run
from tools.recorder import read_tum

AF = airframes.load("firefly", "")
DRAG = (AF.drag_xy_nspm, AF.drag_xy_nspm, AF.drag_z_nspm)
LIMITS = ControlLimits.for_airframe(AF)
UNLIMITED_MS = 1e6                    # step budget: never overrun


def _state(t, p=(0.0, 0.0, -2.0), v=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0)):
    return VehicleState(t, np.array(p, dtype=float), np.array(v, dtype=float), np.array(q, dtype=float), np.zeros(3))


class _Hold:
    def __init__(self, p, yaw=0.0):
        self.p, self.yaw = np.asarray(p, dtype=float), yaw

    def sample(self, t):
        return FlatOutput.hold(np.atleast_1d(np.asarray(t, dtype=float)), self.p, self.yaw)


@pytest.fixture(scope="module")
def nmpc():
    return Nmpc(AF.mass_kg, DRAG, LIMITS, MpcConfig())


# --------------------------------------------------------------------------- the NMPC alone

def test_hover_needs_the_weight_and_no_tilt(nmpc):
    nmpc.reset()
    for k in range(5):
        step = nmpc.update(_state(1.0 + 0.02 * k), _Hold([0, 0, -2]))
    assert step.ok
    assert step.command.thrust_n == pytest.approx(AF.mass_kg * 9.80665, rel=1e-3)
    assert step.command.tilt_rad < 1e-4


def test_hpipm_solves_the_same_qp_as_an_active_set_solver():
    """HPIPM takes the OCP structure (stage-wise variables and rows); CasADi's qrqp takes the QP
    as a plain sparse problem. Same first step."""
    ref = Timed(FigureEight(), 0.0)
    st = _state(5.0, p=(0.05, 0.05, -1.95))
    out = {}
    for solver in ("hpipm", "qrqp"):
        c = Nmpc(AF.mass_kg, DRAG, LIMITS, MpcConfig(qp_solver=solver, qp_max_iter=1000))
        out[solver] = c.update(st, ref)
        assert out[solver].ok, out[solver].reason
    a, b = out["hpipm"].command, out["qrqp"].command
    assert np.allclose(a.thrust_dir_ned, b.thrust_dir_ned, atol=1e-4)
    assert a.thrust_n == pytest.approx(b.thrust_n, abs=1e-3)


def test_constraints_hold_over_the_whole_horizon():
    """A reference 10 m away: the commanded tilt stays inside the 16-gon within tilt_max, the
    collective within the envelope, both for every predicted input, and after a rotor failure
    within 95 % of the four-rotor envelope (16 N)."""
    limits = LIMITS.with_envelope(4 / 6 * AF.thrust_max_total_n)
    limits = ControlLimits(tilt_max_rad=math.radians(15.0), thrust_min_n=limits.thrust_min_n,
                           thrust_max_n=limits.thrust_max_n)
    c = Nmpc(AF.mass_kg, DRAG, limits, MpcConfig())
    ref = _Hold([10.0, 0.0, -8.0])                   # far, and up: wants tilt and thrust
    for k in range(10):
        step = c.update(_state(1.0 + 0.02 * k), ref)
        assert step.ok
        c.applied(_state(1.0 + 0.02 * k), step.command)
    _, U = c.predicted()
    tilt = np.degrees(np.arcsin(np.hypot(U[:, 0], U[:, 1])))
    assert tilt.max() <= 15.0 + 1e-6 and tilt.max() > 14.0          # binding, and held
    assert U[:, 2].max() <= 0.95 * 16.0 + 1e-6 and U[:, 2].max() > 0.95 * 16.0 - 0.05
    assert step.command.tilt_rad <= math.radians(15.0) + 1e-9
    assert step.command.thrust_n <= 0.95 * 16.0 + 1e-9


def test_bad_inputs_and_a_failing_solver_are_reported_not_raised():
    c = Nmpc(AF.mass_kg, DRAG, LIMITS, MpcConfig())
    step = c.update(_state(1.0, p=(math.nan, 0, -2)), _Hold([0, 0, -2]))
    assert not step.ok and step.command is None and "state" in step.reason
    step = c.update(_state(1.0), _Hold([math.nan, 0, -2]))
    assert not step.ok and "reference" in step.reason
    # an interior point method stopped after one iteration has not solved the QP
    c = Nmpc(AF.mass_kg, DRAG, LIMITS, MpcConfig(qp_max_iter=1))
    step = c.update(_state(1.0), Timed(FigureEight(), 0.5))
    assert not step.ok and step.command is None and "QP failed" in step.reason


@pytest.mark.parametrize("changes, message", [
    (dict(rate_hz=30), "divide 1000"), (dict(horizon_steps=1), "horizon"), (dict(qp_solver="gurobi"), "unknown"),
    (dict(hpipm_mode="fast"), "HPIPM mode"),
])
def test_configuration_errors_name_the_figure(changes, message):
    from companion.control import ControlError
    with pytest.raises(ControlError, match=message):
        MpcConfig(**changes).validate()


class _Scripted:
    """A primary controller that fails while `failing(t)`; otherwise hovers."""

    def __init__(self, failing):
        self.failing, self.limits = failing, LIMITS

    def update(self, state, reference):
        if self.failing(state.t_s):
            return ControlStep(None, False, "QP failed (scripted)")
        return ControlStep(AttitudeCommand(np.array([0, 0, -1.0]), 10.7, 0.0), True)

    def reset(self):
        pass

    def set_limits(self, limits):
        self.limits = limits

    def applied(self, state, command):
        pass


def test_fallback_switches_are_counted_and_logged(caplog):
    pid = PositionPid(AF.mass_kg, DRAG, LIMITS)
    fb = Fallback(_Scripted(lambda t: 2.0 <= t < 2.5), pid, budget_s=1.0, recover_steps=5)
    caplog.set_level(logging.INFO, logger="companion.control")
    sources = [fb.update(_state(0.02 * k), _Hold([0, 0, -2])).source for k in range(200)]
    assert fb.switches == 1
    assert sources[99] == "MPC" and sources[100] == "PID" and sources[128] == "PID" and sources[129] == "MPC"
    assert fb.fallback_steps == 29                   # 25 failing steps, 4 good ones; the 5th flies the MPC
    texts = [t for _, t in fb.events]
    assert texts[0].startswith("MPC -> PID fallback: QP failed") and texts[1].startswith("PID -> MPC")
    assert any("MPC -> PID fallback" in r.message for r in caplog.records if r.levelno == logging.WARNING)
    # a budget of zero: every step is an overrun
    fb = Fallback(_Scripted(lambda t: False), pid, budget_s=0.0, recover_steps=1)
    assert fb.update(_state(1.0), _Hold([0, 0, -2])).source == "PID" and "budget" in fb.events[0][1]
    # lockstep: no clock decides; the same zero budget only counts the overruns, failures still fall back
    fb = Fallback(_Scripted(lambda t: 2.0 <= t < 2.1), pid, budget_s=0.0, recover_steps=1, clock="none")
    sources = [fb.update(_state(0.02 * k), _Hold([0, 0, -2])).source for k in range(150)]
    assert sources.count("PID") == 5 and fb.switches == 1 and fb.overruns == 150
    with pytest.raises(ValueError, match="clock"):
        Fallback(pid, pid, budget_s=1.0, clock="monotonic")


def test_overruns_warn_once_and_are_counted(caplog):
    """A loaded machine makes the NMPC overrun now and then: the first overrun is a warning, the
    rest are logged at INFO (the command line stays quiet) and counted; failed solves always warn."""
    pid = PositionPid(AF.mass_kg, DRAG, LIMITS)
    fb = Fallback(_Scripted(lambda t: 3.0 <= t < 3.1), pid, budget_s=0.0, recover_steps=1)
    caplog.set_level(logging.INFO, logger="companion.control")
    for k in range(200):
        fb.update(_state(0.02 * k), _Hold([0, 0, -2]))
        fb.budget_s = 0.0 if k % 2 == 0 and k < 140 else 1.0     # an overrun every other step, then none
    warnings = [r.message for r in caplog.records if r.levelno == logging.WARNING]
    assert fb.switches > 50
    assert len(warnings) == 1 + 1 and "further overruns" in warnings[0] and "QP failed" in warnings[1]


def test_the_node_lowers_its_thrust_ceiling_when_the_fcu_reports_a_rotor_failure():
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    a, b = memory_pair("t")
    node = OffboardControlNode(MavEndpoint(a, sysid=1, compid=191), 1, PositionPid(AF.mass_kg, DRAG, LIMITS),
                               TrajectoryPlan(FigureEight()), thrust_max_total_n=24.0)
    fcu = MavEndpoint(b, sysid=1, compid=1)
    S = mavlink
    present = S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    fcu.send(fcu.mav.sys_status_encode(present, present, present, 250, 12000, 100, 90, 0, 0, 0, 0, 0, 0))
    node.spin()
    assert not node.rotor_failure_declared and node.controller.limits.thrust_max_n == pytest.approx(0.95 * 24)
    fcu.send(fcu.mav.sys_status_encode(present, present, present & ~S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS, 250,
                                       12000, 100, 90, 0, 0, 0, 0, 0, 0))
    node.spin()
    assert node.rotor_failure_declared and node.controller.limits.thrust_max_n == pytest.approx(0.95 * 16)


# --------------------------------------------------------------------------- closed loop

@pytest.fixture(scope="module")
def figure8_mpc(tmp_path_factory):
    """`sfly fly --nav mocap --controller mpc --trajectory figure8`, two laps at 2 m/s."""
    out = tmp_path_factory.mktemp("fly") / "mpc"
    r = subprocess.run(SFLY + ["fly", "--nav", "mocap", "--controller", "mpc", "--trajectory", "figure8",
                               "--out", str(out), "--seed", "3", "--budget-ms", str(UNLIMITED_MS)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return out, r.stdout, json.loads((out / "config.json").read_text())["tracking"]


@pytest.fixture(scope="module")
def figure8_pid():
    r, _ = fly_run(None, FlyOptions(controller="pid", seed=3))
    return r


def test_mpc_tracks_the_figure_eight_within_10_cm_rms_on_ground_truth(figure8_mpc):
    out, stdout, t = figure8_mpc
    assert t["rms_error_m"] < 0.10
    assert t["tracked_s"] > 25.0                           # two laps of 26.2 m at 2 m/s, ramps included
    assert t["fallback_switches"] == 0 and t["steps"] > 1200
    assert "mpc on figure8: RMS error" in stdout and "solver median" in stdout and "fallback 0 switches" in stdout
    # the same figure from the files, as evo reads them
    ref, gt = read_tum(out / "reference.tum"), read_tum(out / "groundtruth.tum")
    p = np.column_stack([np.interp(ref[:, 0], gt[:, 0], gt[:, 1 + i]) for i in range(3)])
    e = np.linalg.norm(p - ref[:, 1:4], axis=1)
    sel = ref[:, 0] <= t["reference_end_s"]
    assert math.sqrt(np.mean(e[sel] ** 2)) == pytest.approx(t["rms_error_m"], rel=1e-3)


def test_run_folder_has_the_reference_beside_the_ground_truth(figure8_mpc):
    from evo.core import metrics, sync
    from evo.tools import file_interface
    out, _, t = figure8_mpc
    for name in ("reference.tum", "groundtruth.tum", "tracking.png", "flight.png", "config.json", "run.rrd",
                 "companion.tlog", "hil.tlog"):
        assert (out / name).stat().st_size > 0, name
    ref = file_interface.read_tum_trajectory_file(str(out / "reference.tum"))
    gt = file_interface.read_tum_trajectory_file(str(out / "groundtruth.tum"))
    gt, ref = sync.associate_trajectories(gt, ref, max_diff=0.001)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, ref))
    assert ape.get_statistic(metrics.StatisticsType.rmse) < 0.10
    assert len(ref.timestamps) > 1200


def test_pid_baseline_flies_the_same_figure_eight_less_accurately(figure8_mpc, figure8_pid):
    mpc, pid = figure8_mpc[2], figure8_pid
    assert pid["landed"] and pid["tracked_s"] == pytest.approx(mpc["tracked_s"], abs=0.1)
    assert pid["rms_error_m"] < 0.15                      # a working baseline
    assert pid["rms_error_m"] > 2 * mpc["rms_error_m"]    # and the NMPC's model pays


def test_forced_solver_failure_falls_back_to_pid_and_the_vehicle_keeps_flying(caplog):
    """The QP fails between 10 and 14 s (a primary that raises, as a crashing solver would): the
    PID flies those steps from warm integrators, the switch and the way back are logged and
    counted, and the figure-eight is still followed."""
    nmpc = Nmpc(AF.mass_kg, DRAG, LIMITS, MpcConfig())

    class Crashing:
        limits = property(lambda self: nmpc.limits)

        def update(self, state, reference):
            if 10.0 <= state.t_s < 14.0:
                raise RuntimeError("Error in Function::call for 'qp' [HpipmInterface]")
            return nmpc.update(state, reference)

        def __getattr__(self, name):
            return getattr(nmpc, name)

    ctl = Fallback(Crashing(), PositionPid(AF.mass_kg, DRAG, LIMITS), budget_s=UNLIMITED_MS)
    caplog.set_level(logging.INFO, logger="companion.control")
    r, node = fly_run(None, FlyOptions(), plan=TrajectoryPlan(FigureEight(laps=1)), name="figure8 x1", controller=ctl)
    assert r["fallback_switches"] == 1
    assert 200 <= r["fallback_steps"] <= 210                  # 4 s at 50 Hz, and 5 steps to come back
    assert [row.source for row in node.rows if 10.0 <= row.t_s < 14.0] == ["PID"] * 200
    assert r["rms_error_m"] < 0.10 and r["landed"]
    logged = [rec.message for rec in caplog.records]
    assert any("MPC -> PID fallback: RuntimeError: Error in Function::call" in m for m in logged)
    assert any("PID -> MPC: 5 good solves" in m for m in logged)


def test_a_budget_of_zero_makes_every_step_an_overrun_and_the_pid_flies():
    plan = TrajectoryPlan(min_snap([[0, 0, -2], [3, 0, -2.5]], speed_mps=1.5))
    r, node = fly_run(None, FlyOptions(budget_ms=0.0, budget_clock="cpu"), plan=plan, name="leg")
    assert r["fallback_switches"] == 1 and r["fallback_steps"] == r["solves"] - 0
    assert {row.source for row in node.rows} == {"PID"}
    assert "budget 0.00 ms" in r["fallback_events"][0][1]
    assert r["rms_error_m"] < 0.10 and r["landed"]


def test_tilt_and_reduced_thrust_envelope_are_respected_in_flight():
    """A sprint (4 m north and 4 m up in 2.5 s: ~5 m/s^2 each way) with a 12 deg tilt limit and a
    rotor failure declared to the controller: commands stay within 12 deg and 95 % of 16 N, the
    true tilt within the limit plus the FCU loop's overshoot, and the vehicle comes back."""
    plan = TrajectoryPlan(min_snap([[0, 0, -2], [4, 0, -6], [0, 0, -2]], segment_s=[2.5, 2.5]))
    limits = ControlLimits.for_airframe(AF, tilt_max_rad=math.radians(12.0))
    r, node = fly_run(None, FlyOptions(limits=limits, rotor_failure_declared=True, budget_ms=UNLIMITED_MS),
                      plan=plan, name="sprint")
    ceiling = 0.95 * 4 / 6 * AF.thrust_max_total_n
    tilts = np.degrees([row.command.tilt_rad for row in node.rows])
    thrusts = np.array([row.command.thrust_n for row in node.rows])
    assert tilts.max() <= 12.0 + 1e-6 and tilts.max() > 11.5                 # binding
    assert thrusts.max() <= ceiling + 1e-6 and thrusts.max() > ceiling - 0.1   # binding
    assert r["max_tilt_truth_deg"] < 13.0
    assert r["rotor_failure_declared"] and r["landed"]
    # it could not keep up (that is what limits are for: metres behind), but it came back
    assert r["max_error_m"] > 1.0
    assert np.linalg.norm(node.rows[-1].state.p_ned_m - node.rows[-1].p_ref) < 0.5


def test_offboard_position_setpoints_are_followed():
    """A producer on the node's setpoint input streams SET_POSITION_TARGET_LOCAL_NED at 20 Hz
    (position, velocity and acceleration feed-forward of a smoothstep leg, 6 m east in 6 s). The
    node extrapolates the newest setpoint over its horizon, follows the stream and hands back once
    it stops. (Without the acceleration the horizon cannot know the leg ends: 8 cm RMS, 15 cm past it.)"""
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    a, b = memory_pair("setpoints")
    producer, node_in = MavEndpoint(a, sysid=255, compid=192), MavEndpoint(b, sysid=1, compid=191)
    t_start, leg_s = 8.0, 6.0
    state = {"next": 0.0}

    def send(t_s):
        if t_s < state["next"] or t_s > t_start + leg_s + 1.0:
            return
        state["next"] = t_s + 0.05
        s = min(max(t_s - t_start, 0.0), leg_s) / leg_s
        east, v_east = 6.0 * (3 * s * s - 2 * s ** 3), 6.0 * (6 * s - 6 * s * s) / leg_s
        a_east = 6.0 * (6 - 12 * s) / leg_s ** 2 if 0.0 < s < 1.0 else 0.0
        producer.send(producer.mav.set_position_target_local_ned_encode(
            int(t_s * 1000), 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x800,       # yaw rate ignored
            0.0, east, -2.0, 0.0, v_east, 0.0, 0.0, a_east, 0.0, 0.0, 0.0))

    stream = SetpointStream()
    r, node = fly_run(None, FlyOptions(budget_ms=UNLIMITED_MS), plan=SetpointPlan(stream, silence_s=1.0),
                      name="setpoints", setpoint_input=node_in, on_step=send)
    assert stream.received > 100 and stream.rejected == 0
    east = np.array([row.state.p_ned_m[1] for row in node.rows])
    assert east.max() == pytest.approx(6.0, abs=0.05)
    assert r["rms_error_m"] < 0.05 and r["landed"] and node.phase == "done"


@pytest.mark.parametrize("args, message", [
    (["--trajectory", "circle"], "unknown trajectory 'circle'"),
    (["--trajectory", "{bad}"], "bad.plan: neither a QGroundControl .plan"),
    (["--trajectory", "{missing}"], "not found"),
    (["--nav", "gps"], "--nav gps: unknown"),
    (["--controller", "lqr"], "--controller lqr: unknown"),
    (["--nav", "vision", "--trajectory", "circle"], "known with --nav vision: loops, loop, short, figure8"),
    (["--seed", "-1"], "seed = -1: must be an integer >= 0"),
])
def test_sfly_fly_bad_input_is_one_line_and_exit_1(tmp_path, args, message):
    bad = tmp_path / "bad.plan"
    bad.write_text("{not json")
    args = [a.replace("{bad}", str(bad)).replace("{missing}", str(tmp_path / "none.csv")) for a in args]
    out = tmp_path / "run"
    r = subprocess.run(SFLY + ["fly", "--out", str(out)] + args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sfly fly: error: ") and message in lines[0], r.stderr
    assert "Traceback" not in r.stderr and not out.exists()
