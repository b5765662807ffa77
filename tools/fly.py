"""`sfly fly`: take off on motion capture, follow a trajectory with the companion's position
controller (NMPC with its PID fallback, or the PID alone) over MAVLink in offboard mode, land,
and write the run folder: what `Simulation` writes (config.json, tlogs, groundtruth.tum,
run.rrd, flight.png) plus reference.tum (the commanded reference at the control rate, TUM
format as evo reads it), tracking.png (reference against ground truth) and the tracking
figures in config.json under "tracking".

Errors are measured on the bridge's ground truth, not on the FCU's estimate, over the time the
node followed the reference (take-over to the reference's end).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np

from common.config import PlanStep, Scenario, SensorSwitches
from common.errors import SflyError
from common.files import write_manifest
from common.links import memory_pair
from common.mavlink_io import MavEndpoint
from tools.vision_flight import check_path

log = logging.getLogger(__name__)

CONTROLLERS = ("mpc", "pid")
NAVS = ("mocap", "vision")
TAKEOFF_ALT_M = 2.0
START_AFTER_S = 6.0
# vision: the filter aligns on the pad first (the FCU can arm once it has a position), the VO
# initialises in the climb, the node takes over in the air
VISION_ARM_S, VISION_TAKEOFF_S = 2.0, 2.5
VISION_TAKEOFF_ALT_M = 3.0
VISION_START_AFTER_S = 7.0


@dataclasses.dataclass(frozen=True)
class FlyOptions:
    nav: str = "mocap"
    controller: str = "mpc"
    trajectory: str | None = None            # None: figure8 (--nav mocap), loops (--nav vision)
    seed: int = 1
    duration_s: float | None = None          # None: the whole reference, the hold and the landing
    budget_ms: float = 10.0                  # MPC solve budget before the PID takes the step (half the period)
    budget_clock: str = "none"               # none (lockstep: the NMPC's iteration limits), cpu or wall
    mpc: object | None = None                # companion.mpc.MpcConfig; None = defaults
    limits: object | None = None             # companion.control.ControlLimits; None = the airframe's
    rotor_failure_declared: bool = False     # tell the controller at take-over that a rotor is gone
    scenario: Scenario | None = None
    tlog: bool = True                        # companion.tlog in the run folder
    vision_stop_s: float | None = None       # --nav vision: stop the vision node then (the FCU's failsafe)
    vision: object | None = None             # companion.vision_nav.VisionNavConfig; None = defaults
    ground_url: str | None = None            # --nav vision: the ground station's link (tcp:HOST:PORT)
    ground: object | None = None             # companion.ground_nav.GroundNavConfig; None = defaults
    ground_name: str | None = None           # the vehicle's name on the ground link (default mav<sysid>)


def check_options(o: FlyOptions) -> None:
    if o.nav not in NAVS:
        raise SflyError(f"--nav {o.nav}: unknown (known: {', '.join(NAVS)})")
    if o.controller not in CONTROLLERS:
        raise SflyError(f"--controller {o.controller}: unknown (known: {', '.join(CONTROLLERS)})")
    from companion.control import CLOCKS
    if o.budget_clock not in CLOCKS:
        raise SflyError(f"--budget-clock {o.budget_clock}: unknown (known: {', '.join(CLOCKS)})")
    if o.duration_s is not None and not o.duration_s > 0:
        raise SflyError(f"--duration {o.duration_s}: must be positive")
    if o.ground_url is not None:
        if o.nav != "vision":
            raise SflyError("--ground needs --nav vision (the ground station localises the companion's keyframes)")
        from groundstation.link import parse_url
        parse_url(o.ground_url, listen=False)


def build_controller(o: FlyOptions, airframe):
    from companion.control import ControlLimits, Fallback
    from companion.mpc import MpcConfig, Nmpc
    from companion.position_pid import PositionPid

    drag = (airframe.drag_xy_nspm, airframe.drag_xy_nspm, airframe.drag_z_nspm)
    limits = o.limits or ControlLimits.for_airframe(airframe)
    cfg = o.mpc or MpcConfig()
    pid = PositionPid(airframe.mass_kg, drag, limits, rate_hz=cfg.rate_hz)
    if o.controller == "pid":
        return pid, cfg.rate_hz
    return Fallback(Nmpc(airframe.mass_kg, drag, limits, cfg), pid, budget_s=o.budget_ms * 1e-3,
                    clock=o.budget_clock), cfg.rate_hz


def build_plan(spec: str, home):
    from companion.offboard_control import TrajectoryPlan, WaypointPlan
    from companion.trajectory import Waypoints, load_reference

    ref = load_reference(spec, home=home, center_ned_m=(0.0, 0.0, -TAKEOFF_ALT_M))
    if isinstance(ref, Waypoints):
        return WaypointPlan(ref), None
    return TrajectoryPlan(ref), ref.duration_s


def fly(out: Path | None, options: FlyOptions = FlyOptions(), *, plan=None, name: str | None = None) -> dict:
    """Fly and (with `out`) write the run folder; returns the tracking figures."""
    return fly_run(out, options, plan=plan, name=name)[0]


def trajectory_name(o: FlyOptions) -> str:
    if o.trajectory:
        return o.trajectory
    return "loops" if o.nav == "vision" else "figure8"


def _scenario(o: FlyOptions) -> Scenario:
    """The flight's scenario: motion capture on (--nav mocap), or GPS and motion capture off and
    a world with cam0 (--nav vision; the scenario's world, default the firefighter area)."""
    base = o.scenario or Scenario()
    sensors = base.sensors if o.scenario else SensorSwitches()
    if o.nav == "mocap":
        return dataclasses.replace(base, seed=o.seed, vehicles=1, sensors=dataclasses.replace(sensors, mocap=True),
                                   plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", TAKEOFF_ALT_M))).validate()
    cameras = base.cameras if "cam0" in base.cameras else ("cam0",) + tuple(base.cameras)
    return dataclasses.replace(base, seed=o.seed, vehicles=1,
                               sensors=dataclasses.replace(sensors, mocap=False, gps=False),
                               world=base.world or "firefighter", cameras=cameras,
                               plan=(PlanStep(VISION_ARM_S, "arm"),
                                     PlanStep(VISION_TAKEOFF_S, "takeoff", VISION_TAKEOFF_ALT_M))).validate()


@dataclasses.dataclass
class Flight:
    """What `run_flight` gives back: the figures, the nodes and the simulation."""
    results: dict
    node: object                     # companion.offboard_control.OffboardControlNode
    nav_node: object | None          # companion.vision_nav.VisionNavNode (--nav vision)
    sim: object                      # tools.sim.Simulation (finished)
    truth: np.ndarray                # (t, p, q_wxyz) at 100 Hz


def fly_run(out: Path | None, options: FlyOptions = FlyOptions(), *, plan=None, name: str | None = None,
            controller=None, setpoint_input=None, on_step=None):
    """`fly`, returning (tracking figures, the companion node). `plan` overrides
    `options.trajectory` with any companion.offboard_control.ReferencePlan, `name` says what it is;
    `controller` replaces the one `options.controller` names (any PositionControl);
    `setpoint_input` is the endpoint a SetpointPlan's setpoints arrive on; `on_step(t_s)` runs after
    every HIL exchange (a setpoint producer, say)."""
    f = run_flight(out, options, plan=plan, name=name, controller=controller, setpoint_input=setpoint_input,
                   on_step=on_step)
    return f.results, f.node


def run_flight(out: Path | None, options: FlyOptions = FlyOptions(), *, plan=None, name: str | None = None,
               controller=None, setpoint_input=None, on_step=None) -> Flight:
    """The flight of `fly_run`, returning everything. With --nav vision the figures hold the
    navigation figures under "navigation" (to the end of the reference, or to `vision_stop_s`) and
    the vision node's under "vision_node"."""
    from autopilot.telemetry import ONBOARD_RATES_HZ
    from common.tlog import TlogWriter
    from companion.offboard_control import OffboardConfig, OffboardControlNode
    from tools.sim import Simulation

    check_options(options)
    vision = options.nav == "vision"
    sc = _scenario(options)
    home = sc.origin
    traj_name = trajectory_name(options)
    ref_s = None
    path = None
    if plan is None:
        if vision:
            plan, ref_s, path = _vision_plan(traj_name, home)
        else:
            plan, ref_s = build_plan(traj_name, home)
    start_after_s = VISION_START_AFTER_S if vision else START_AFTER_S
    # rough length of the flight: take-off, hand-over, the reference, hold, land
    ref_guess = ref_s if ref_s is not None else 60.0
    land_s = start_after_s + 1.0 + ref_guess + 3.0
    sim = Simulation(sc, gcs_url=None, out_dir=out, speed=0)
    v = sim.vehicles[0]
    af = sim.airframe
    nav_node = _attach_vision(sim, v, options) if vision else None
    ground = _attach_ground(sim, v, nav_node, options) if nav_node is not None and options.ground_url else None
    if path is not None and sim.world is not None:
        # the minimum-snap trajectory from the take-off point, sampled: it is what is flown
        p_planned = plan.waypoints.trajectory((0.0, 0.0, -VISION_TAKEOFF_ALT_M), 0.0, plan.accel_max_mps2)
        s = p_planned.sample(np.linspace(0.0, p_planned.duration_s, max(2, int(p_planned.duration_s * 20))))
        clearance = check_path(s.p_ned_m, sim.world, world_offset_ned_m=v.offset_ned_m[:2])
        planned_m = float(np.sum(np.linalg.norm(np.diff(s.p_ned_m, axis=0), axis=1)))
    built, rate_hz = build_controller(options, af)
    controller = controller or built
    a, b = memory_pair("companion")
    tlog = TlogWriter(out / "companion.tlog") if out is not None and options.tlog else None
    v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1), ONBOARD_RATES_HZ, internal=True)
    node = OffboardControlNode(MavEndpoint(a, sysid=v.sysid, compid=191, tlog=tlog, clock_us=sim.clock_us), v.sysid,
                               controller, plan, thrust_max_total_n=af.thrust_max_total_n, n_rotors=len(af.rotors),
                               cfg=OffboardConfig(rate_hz=rate_hz, start_after_s=start_after_s),
                               setpoint_input=setpoint_input)
    if options.rotor_failure_declared:
        node.declare_rotor_failure()
    step_us = 1_000_000 // sc.hil_rate_hz
    limit_s = options.duration_s
    land_sent = False
    flown = False
    t0 = time.monotonic()
    try:
        while True:
            t_s = sim.t_us * 1e-6
            if limit_s is not None and t_s >= limit_s:
                break
            if node.phase == "done" and not land_sent and options.vision_stop_s is None:
                land_at = t_s + 0.5             # (with the vision stopped, the FCU's failsafe lands it)
                v.pilot.plan.append(PlanStep(land_at, "land"))
                land_sent = True
            flown |= not v.fcu.commander.landed
            if (land_sent or flown) and not v.bridge.armed:
                break                                   # landed and disarmed (after the plan, or a failsafe)
            if limit_s is None and t_s > land_s + 60.0:
                log.error("flight did not finish by %.0f s: stopping", t_s)
                break
            if nav_node is not None and options.vision_stop_s is not None and t_s >= options.vision_stop_s \
                    and not nav_node.stopped:
                nav_node.stop()
                v.bridge.cameras = None                 # the camera is gone with it: nothing more to render
            sim.run((sim.t_us + step_us) * 1e-6)
            if on_step is not None:
                on_step(sim.t_us * 1e-6)
            if nav_node is not None:
                nav_node.spin()
            node.spin()
    finally:
        wall_s = time.monotonic() - t0
        sim.wall_s = wall_s                 # run() was called once per exchange: the whole loop's wall time
        truth = v.record.truth_array()
        results = tracking_results(node, controller, truth)
        results["wall_time_s"] = wall_s
        results["controller"] = options.controller
        results["trajectory"] = name or traj_name
        results["nav"] = options.nav
        if nav_node is not None:
            from tools.vision_flight import navigation_results
            end_s = node.finished_s if options.vision_stop_s is None else options.vision_stop_s
            results["navigation"] = navigation_results(nav_node, truth, end_s)
            results["navigation_to_landing"] = navigation_results(nav_node, truth)
            results["vision_node"] = nav_node.summary()
            if ground is not None:
                results["ground"] = ground.summary()
                ground.client.close()
            if path is not None:
                results["path"] = {"name": path.name, "description": path.description,
                                   "planned_length_m": planned_m, "planned_duration_s": p_planned.duration_s,
                                   "min_clearance_m": float(clearance["min_clearance_m"]),
                                   "footprint_margin_m": float(clearance["footprint_margin_m"])}
        summary = sim.finish({"tracking": results} if out is not None else None, complete=False)
        if tlog is not None:
            tlog.close()
        if out is not None:
            write_reference_tum(out / "reference.tum", node)
            try:
                from tools.plots import plot_tracking
                plot_tracking(out / "tracking.png", node, truth, results)
            except Exception as exc:        # a plotting failure must not lose the run folder
                log.error("could not plot the tracking: %s", exc)
            if nav_node is not None:
                _write_vision(out, nav_node, truth, results)
            write_manifest(out, command="fly")
    results["sim_time_s"] = summary["sim_time_s"]
    results["landed"] = not summary["vehicles"][0]["armed_at_end"]
    results["real_time_factor"] = summary["sim_time_s"] / wall_s if wall_s > 0 else math.inf
    return Flight(results, node, nav_node, sim, truth)


def _vision_plan(traj_name: str, home):
    """A named vision path (tools.vision_flight: minimum snap through its waypoints from where the
    vehicle is), or any trajectory `build_plan` knows (figure8 at the take-off height, a file)."""
    from companion.offboard_control import WaypointPlan
    from companion.trajectory import Waypoints
    from tools.vision_flight import VISION_PATHS, vision_path
    if traj_name in VISION_PATHS:
        path = vision_path(traj_name)
        wp = Waypoints(path.points_ned_m, np.zeros(len(path.points_ned_m)), path.speed_mps)
        plan = WaypointPlan(wp)
        ref_s = plan.waypoints.trajectory((0.0, 0.0, -VISION_TAKEOFF_ALT_M), 0.0, plan.accel_max_mps2).duration_s
        return plan, ref_s, path
    from companion.trajectory import TRAJECTORY_NAMES
    if traj_name not in TRAJECTORY_NAMES and not Path(traj_name).suffix:
        raise SflyError(f"unknown trajectory '{traj_name}' (known with --nav vision: "
                        f"{', '.join((*VISION_PATHS, *TRAJECTORY_NAMES))}, or a .plan, .waypoints or .csv file)")
    plan, ref_s = build_plan(traj_name, home)
    return plan, ref_s, None


def _attach_vision(sim, v, options: FlyOptions):
    """The vision node on its own companion link: cam0 from the sim's in-process queue."""
    from autopilot.telemetry import ONBOARD_RATES_HZ
    from pymavlink.dialects.v20 import development as mavlink
    from companion.camera import SimulatorSource
    from companion.vision_nav import VisionNavConfig, VisionNavNode
    cam = next(c for c in sim.camera_specs if c.name == "cam0")
    a, b = memory_pair("vision")
    v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1), ONBOARD_RATES_HZ, internal=True)
    ep = MavEndpoint(a, sysid=v.sysid, compid=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    node = VisionNavNode(ep, v.sysid, SimulatorSource(queue=v.frames), cam, gear_height_m=sim.airframe.gear_height_m,
                         cfg=options.vision or VisionNavConfig())
    return node


def _attach_ground(sim, v, nav_node, options: FlyOptions):
    """The ground link of the vision node (companion.ground_nav): its keyframes to the ground
    station at options.ground_url, the global poses back into its filter."""
    from companion.ground_nav import GroundNav, GroundNavConfig
    from groundstation.link import GroundLinkClient, Hello
    from tools.record import camera_info
    cam = next(c for c in sim.camera_specs if c.name == "cam0")
    name = options.ground_name or f"mav{v.sysid}"
    client = GroundLinkClient(options.ground_url, Hello(name, v.sysid, Hello.camera_dict(camera_info(cam))))
    g = GroundNav(nav_node, client, name, options.ground or GroundNavConfig())
    nav_node.ground = g
    return g


def _write_vision(out: Path, nav_node, truth: np.ndarray, results: dict) -> None:
    from tools.vision_flight import write_estimate_tum
    write_estimate_tum(out / "estimate.tum", nav_node)
    if nav_node.ground is not None and nav_node.ground.T_map_local is not None:
        from tools.recorder import write_tum
        rows = nav_node.ground.map_rows()
        write_tum(out / "estimate_map.tum", rows, "the ground station's map frame (NED)")
    try:
        from tools.plots import plot_vision_navigation
        plot_vision_navigation(out, nav_node, truth, results)
    except Exception as exc:                # a plotting failure must not lose the run folder
        log.error("could not plot the navigation: %s", exc)


def tracking_results(node, controller, truth: np.ndarray) -> dict:
    """RMS and maximum of |p_truth - p_ref| over the rows the node recorded while following,
    solver times (median, p99, max, ms) and the fallback counts."""
    from companion.control import Fallback
    rows = node.rows
    out: dict = {"engaged_s": node.engaged_s, "reference_end_s": node.finished_s, "steps": len(rows)}
    if rows and len(truth):
        end = node.finished_s if node.finished_s is not None else rows[-1].t_s
        sel = [r for r in rows if r.t_s <= end]
        t, p_ref, _ = node.reference_rows(sel)        # in the first local frame, as the truth
        p_true = np.column_stack([np.interp(t, truth[:, 0], truth[:, 1 + i]) for i in range(3)])
        err = np.linalg.norm(p_true - p_ref, axis=1)
        horiz = np.linalg.norm((p_true - p_ref)[:, :2], axis=1)
        out |= {"rms_error_m": float(np.sqrt(np.mean(err ** 2))), "max_error_m": float(err.max()),
                "rms_horizontal_m": float(np.sqrt(np.mean(horiz ** 2))),
                "rms_vertical_m": float(np.sqrt(np.mean((p_true - p_ref)[:, 2] ** 2))),
                "tracked_s": float(t[-1] - t[0])}
        # attitude: commanded tilt, and the true tilt while following
        out["max_tilt_command_deg"] = math.degrees(max(r.command.tilt_rad for r in sel))
        out["max_thrust_command_n"] = max(r.command.thrust_n for r in sel)
        win = (truth[:, 0] >= t[0]) & (truth[:, 0] <= t[-1])
        q = truth[win, 4:8]
        if len(q):
            # body z down: tilt = angle between body z and NED z; R[2, 2] = 1 - 2 (x^2 + y^2)
            c = np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0)
            out["max_tilt_truth_deg"] = float(np.degrees(np.arccos(c)).max())
    if isinstance(controller, Fallback):
        s = np.array(controller.solve_times_s) * 1e3
        c = np.array(controller.cpu_times_s) * 1e3
        if len(s):
            out |= {"solve_median_ms": float(np.median(s)), "solve_p99_ms": float(np.percentile(s, 99)),
                    "solve_max_ms": float(s.max()), "solve_cpu_median_ms": float(np.median(c)),
                    "solve_cpu_p99_ms": float(np.percentile(c, 99)), "solves": int(len(s))}
        out |= {"fallback_switches": controller.switches, "fallback_steps": controller.fallback_steps,
                "budget_clock": controller.clock, "budget_overruns_cpu": controller.overruns,
                "fallback_events": [(round(t, 3), text) for t, text in controller.events[:20]]}
    else:
        out |= {"fallback_switches": 0, "fallback_steps": 0}
    out["rotor_failure_declared"] = node.rotor_failure_declared
    return out


def write_reference_tum(path: Path, node) -> None:
    """The reference the node followed, one row per control step: position and heading (level), in
    the first local frame (as groundtruth.tum)."""
    from common.rotations import euler_to_quat
    from tools.recorder import write_tum
    rows = []
    for t, p, yaw in zip(*node.reference_rows()):
        rows.append((t, *p, *euler_to_quat(0.0, 0.0, yaw)))
    write_tum(path, np.array(rows, dtype=float).reshape(-1, 8))


def summary_line(r: dict) -> str:
    if "rms_error_m" not in r:
        return f"{r['controller']} on {r['trajectory']}: the reference was never followed"
    line = (f"{r['controller']} on {r['trajectory']}: RMS error {100 * r['rms_error_m']:.1f} cm, "
            f"max {100 * r['max_error_m']:.1f} cm over {r['tracked_s']:.1f} s")
    if "solve_median_ms" in r:
        line += f"; solver median {r['solve_median_ms']:.2f} ms, p99 {r['solve_p99_ms']:.2f} ms"
    line += f"; fallback {r['fallback_switches']} switches ({r['fallback_steps']} steps)"
    return line
