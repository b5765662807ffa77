"""The `sfly` command line. Quiet when things go well; one line naming what is wrong when not."""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from common.errors import SflyError
from common.sched import VEHICLE_NICE

log = logging.getLogger("sfly")

HIL_PORT = 4560            # PX4: the simulator listens on TCP 4560 + instance
DEFAULT_STATE_ROOT = Path.home() / ".local" / "share" / "sfly-hil"


def _state_root(args) -> Path | None:
    """Where vehicles keep parameters and keys: <root>/vehicle<N>/; `none` keeps nothing."""
    value = getattr(args, "state_root", None)
    if value in (None, ""):
        return DEFAULT_STATE_ROOT
    return None if value == "none" else Path(value)


class _Stop:
    """SIGINT/SIGTERM set a flag that the loops poll, so every run folder is closed properly."""

    def __init__(self):
        self.requested = False
        signal.signal(signal.SIGINT, self._set)
        signal.signal(signal.SIGTERM, self._set)

    def _set(self, *_):
        self.requested = True

    def __call__(self) -> bool:
        return self.requested


def add_nice_argument(p, like: str) -> None:
    """--nice for a process that stands for one of the vehicle's own computers (common.sched)."""
    p.add_argument("--nice", type=int, default=VEHICLE_NICE, help=f"the process's niceness (default {VEHICLE_NICE}: "
                   f"ahead of ordinary work, {like}; 0: as any process; below 0 needs root or CAP_SYS_NICE)")


def apply_nice(niceness: int, level: int, prefix: str = "", consequence: str = "") -> None:
    """The process at `niceness`, first thing in its main (the threads started later inherit
    it); refused, one log line at `level` saying so."""
    from common.sched import process_nice
    if not process_nice(niceness):
        log.log(level, "%sruns at niceness %d, not %d (raising it needs root or CAP_SYS_NICE)%s", prefix,
                os.getpriority(os.PRIO_PROCESS, 0), niceness, consequence)


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * verbose
    logging.basicConfig(level=max(logging.DEBUG, level), format="%(levelname)s %(name)s: %(message)s")


def _load_scenario(args):
    from common.config import load_scenario

    sc = load_scenario(args.scenario)
    overrides = {}
    if getattr(args, "vehicles", None) is not None:
        overrides["vehicles"] = args.vehicles
    if getattr(args, "hil_rate", None) is not None:
        overrides["hil_rate_hz"] = args.hil_rate
    if getattr(args, "seed", None) is not None:
        overrides["seed"] = args.seed
    if overrides:
        import dataclasses
        sc = dataclasses.replace(sc, **overrides).validate()
    return sc


def _scenario_sets(path, key: str) -> bool:
    """Whether the scenario file (already loaded and checked by _load_scenario) sets `key`."""
    if path is None:
        return False
    import tomllib
    return key in tomllib.loads(Path(path).read_text())


# --------------------------------------------------------------------------- sim
def cmd_sim(args) -> int:
    from tools.sim import Simulation

    sc = _load_scenario(args)
    if args.gcs not in (None, "none") and not args.fly_plan and not _scenario_sets(args.scenario, "plan"):
        # as PX4 SITL: with a GCS the vehicle waits on the ground, disarmed, for what the GCS commands
        import dataclasses
        sc = dataclasses.replace(sc, plan=())
        print(f"waiting for a GCS on {args.gcs}: the vehicles stay disarmed until commanded "
              f"(--fly-plan flies the built-in plan)", flush=True)
    duration = args.duration if args.duration is not None else sc.duration_s   # None: until stopped
    out = Path(args.out) if args.out else None
    sim = Simulation(sc, gcs_url=args.gcs, out_dir=out, speed=args.speed, state_root=_state_root(args))
    stop = _Stop()
    try:
        sim.run(duration, should_stop=stop)
    finally:
        summary = sim.finish()
    _print_summary(summary, out)
    return 0


def _print_summary(summary: dict, out: Path | None) -> None:
    print(f"simulated {summary['sim_time_s']:.1f} s in {summary['wall_time_s']:.1f} s "
          f"(real-time factor {summary['real_time_factor']:.1f})")
    for v in summary["vehicles"]:
        line = f"vehicle {v['sysid']}: max altitude {v['max_altitude_m']:.2f} m, final {v['final_altitude_m']:.2f} m, "
        line += "armed" if v["armed_at_end"] else "disarmed"
        h = v["hover"]
        if h:
            line += (f"; hover {h['from_s']:.0f}-{h['to_s']:.0f} s at {-h['target_ned_m'][2]:.1f} m: "
                     f"RMS error {100 * h['rms_horizontal_m']:.1f} cm horizontal, {100 * h['rms_vertical_m']:.1f} cm vertical")
        refused = [c for c in v["commands"] if c[2] != 0]
        if refused:
            line += f"; refused: {refused}"
        print(line)
    if out is not None:
        print(f"run folder: {out}")


# --------------------------------------------------------------------------- bridge
def cmd_bridge(args) -> int:
    import airframes
    from bridge.fdm import FlightDynamics
    from pymavlink.dialects.v20 import development as mavlink

    from bridge.hil import BridgeConfig, HilBridge, check_link_capacity
    from common.links import open_link
    from common.mavlink_io import MavEndpoint
    from common.tlog import TlogWriter

    sc = _load_scenario(args)
    af = airframes.load(sc.airframe, sc.jsbsim_model)
    url = args.autopilot or f"tcpin:0.0.0.0:{HIL_PORT + args.instance}"
    sysid = args.instance + 1
    cfg = BridgeConfig(hil_rate_hz=sc.hil_rate_hz, physics_rate_hz=sc.physics_rate_hz,
                       sensors=sc.sensors, sysid=sysid, peer_timeout_s=args.peer_timeout,
                       hil_rate_auto=args.hil_rate is None and not _scenario_sets(args.scenario, "hil_rate_hz"))
    link = open_link(url)
    baud = getattr(link, "baud", None)
    if baud is not None and cfg.hil_rate_auto:
        # a serial line without a rate asked for: PX4's 250 Hz rather than the 1 kHz of fast links
        import dataclasses
        cfg = dataclasses.replace(cfg, hil_rate_hz=250)
    check_link_capacity(cfg, baud, af)
    o = sc.origin
    fdm = FlightDynamics(af, lat0_deg=o.lat_deg, lon0_deg=o.lon_deg, alt0_amsl_m=o.alt_amsl_m,
                         dt_s=1.0 / sc.physics_rate_hz)
    tlog = None
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        tlog = TlogWriter(Path(args.out) / "hil.tlog")
    ep = MavEndpoint(link, sysid=sysid, compid=cfg.compid, tlog=tlog)
    bridge = HilBridge(af, fdm, ep, cfg, seed=sc.seed * 1000 + sysid)
    frames = _bridge_world_and_cameras(bridge, sc, af, args.frames, sysid)
    from common.config import FailureStep
    bridge.schedule_failures([(f.t_s, f.motor, FailureStep.TYPES[f.type]) for f in sc.failures])
    duration = args.duration if args.duration is not None else sc.duration_s   # None: until stopped
    stop = _Stop()
    from tools.recorder import TumWriter
    truth = TumWriter(Path(args.out) / "groundtruth.tum") if args.out else None     # streamed, a second at a time
    t0 = time.monotonic()
    try:
        _run_bridge_recording(bridge, duration, args.speed, stop, truth, frames, realtime=args.realtime)
    finally:
        if tlog:
            tlog.close()
        if frames is not None:
            frames.link.close()
        if truth is not None:
            truth.close()
        link.close()
    if args.out:
        from common.files import write_manifest
        write_manifest(Path(args.out), command="bridge")
    wall = time.monotonic() - t0
    stats = ep.stats()
    peer = {None: "no autopilot", mavlink.MAV_AUTOPILOT_PX4: "PX4"}.get(bridge.peer_autopilot, "autopilot")
    print(f"bridge: simulated {bridge.t_us * 1e-6:.1f} s in {wall:.1f} s, {bridge.exchanges} exchanges at "
          f"{bridge.cfg.hil_rate_hz} Hz with {peer}, {bridge.stale_controls} stale answers, "
          f"HIL link {json.dumps(stats)}")
    if args.realtime:
        n = max(1, bridge.exchanges)
        rig = bridge.cameras
        late, sent, worst, dropped = ((rig.late, sum(rig.frames.values()), rig.worst_late_s, rig.dropped)
                                      if rig is not None else (0, 0, 0.0, 0))
        print(f"bridge: real time: {bridge.late_exchanges} of {bridge.exchanges} exchanges late "
              f"({100.0 * bridge.late_exchanges / n:.2f} %, worst {bridge.worst_late_s * 1e3:.1f} ms), "
              f"{late} of {sent} frames late (worst {worst * 1e3:.1f} ms after its exposure), {dropped} not rendered")
    if frames is not None:
        print(f"bridge: frames {json.dumps(bridge.cameras.frames)} rendered, {frames.sent} sent, "
              f"{frames.dropped} dropped on {args.frames}")
    return 0


def _bridge_world_and_cameras(bridge, sc, af, frames_url, sysid):
    """The scenario's world under the vehicle; with --frames, its cameras on a frame link (a FrameSender)."""
    from bridge.worldgen import scenario_world
    world = scenario_world(sc.world, sc.seed, sc.world_margin_m)
    bridge.world = world                                   # ground contact on the world's DEM
    if frames_url is None:
        return None
    if world is None:
        raise SflyError("--frames needs a world to see: set world = \"firefighter\" (or a world folder) in the scenario")
    from bridge.camera import HeightFieldRenderer
    from bridge.camera_rig import CameraRig, frame_link_sink
    from common.framelink import FrameSender
    from common.links import open_link
    from tools.sim import scenario_cameras
    rig = CameraRig(scenario_cameras(sc, af), HeightFieldRenderer(world), seed=sc.seed * 1000 + sysid + 500,
                    noise=sc.sensors.noise)
    sender = FrameSender(open_link(frames_url))
    rig.add_sink(frame_link_sink(sender, rig))
    bridge.cameras = rig
    return sender


def _run_bridge_recording(bridge, duration, speed, stop, truth, frames=None, realtime: bool = False) -> None:
    """Run the bridge, writing ground truth at 100 Hz to `truth` (a TumWriter, or None), and
    keeping the frame link moving."""
    from common.clock import Every
    due, flush_due = Every(100), Every(1)

    def record(b):
        if frames is not None:
            frames.flush()
        if truth is not None and due.due(b.t_us):
            st = b.state
            truth.add((b.t_us * 1e-6, *st.p_ned_m, *st.q_wxyz))
            if flush_due.due(b.t_us):
                truth.flush()

    bridge.run(duration, speed=speed, should_stop=stop, on_advance=record, realtime=realtime)


# --------------------------------------------------------------------------- autopilot
def cmd_autopilot(args) -> int:
    import airframes
    from autopilot.fcu import Fcu, FcuConfig
    from common.config import Origin
    from common.links import open_link
    from common.mavlink_io import MavEndpoint
    from common.tlog import TlogWriter

    apply_nice(args.nice, logging.INFO, "autopilot: ")
    sc = _load_scenario(args)
    af = airframes.load(sc.airframe, sc.jsbsim_model)
    sysid = args.instance + 1
    sim_url = args.sim or f"tcp:127.0.0.1:{HIL_PORT + args.instance}"
    sim_ep = MavEndpoint(open_link(sim_url), sysid=sysid, compid=1)
    links = []
    tlog = None
    if args.gcs not in (None, "none"):
        if args.out:
            Path(args.out).mkdir(parents=True, exist_ok=True)
            tlog = TlogWriter(Path(args.out) / "gcs.tlog")
        links.append(MavEndpoint(open_link(args.gcs), sysid=sysid, compid=1, tlog=tlog))
    companions = [MavEndpoint(open_link(u), sysid=sysid, compid=1) for u in args.companion or ()]
    o = sc.origin
    home = Origin(o.lat_deg, o.lon_deg, o.alt_amsl_m)
    root = _state_root(args)
    fcu = Fcu(af, FcuConfig(sysid=sysid, home=home, state_dir=None if root is None else root / f"vehicle{sysid}"),
              sim_ep, links)
    from autopilot.telemetry import ONBOARD_RATES_HZ
    for ep in companions:                  # an onboard wire: not signed, the onboard streams
        fcu.add_link(ep, ONBOARD_RATES_HZ, internal=True)
    pilot = None
    if args.fly_plan:
        from common.links import memory_pair
        from groundstation.pilot import ScriptedPilot
        pilot_end, fcu_end = memory_pair("plan")
        fcu.add_link(MavEndpoint(fcu_end, sysid=sysid, compid=1), ONBOARD_RATES_HZ, internal=True)
        pilot = ScriptedPilot(MavEndpoint(pilot_end, sysid=255, compid=190), sysid, sc.plan, home.alt_amsl_m)
    stop = _Stop()
    try:
        while not stop():
            sim_ep.wait(0.05)
            fcu.spin()
            if pilot is not None:
                pilot.spin()
            fcu.check_sim_alive()
            if args.duration is not None and fcu.t_us >= args.duration * 1e6:
                break
    finally:
        if tlog:
            tlog.close()
    if args.out:
        from common.files import write_manifest
        Path(args.out).mkdir(parents=True, exist_ok=True)
        write_manifest(Path(args.out), command="autopilot")
    print(f"autopilot: simulated {fcu.t_us * 1e-6:.1f} s, {fcu.hil_sensor_count} HIL_SENSOR handled, "
          f"HIL link {json.dumps(sim_ep.stats())}")
    return 0


# --------------------------------------------------------------------------- record
def cmd_record(args) -> int:
    import dataclasses
    from common.config import Scenario
    from tools.record import record, record_team
    from tools.sequences import sequence_path

    sc = _load_scenario(args) if args.scenario else None
    out = Path(args.out)
    n = args.vehicles if args.vehicles is not None else 1
    if n < 1:
        raise SflyError(f"--vehicles {n}: must be at least 1")
    if args.workers is not None and args.workers < 1:
        raise SflyError(f"--workers {args.workers}: must be at least 1")
    seed = args.seed if args.seed is not None else 1
    dataclasses.replace(sc or Scenario(), seed=seed).validate()      # the seed is used before the flight
    if n > 1:
        if args.sequence:
            raise SflyError("--sequence names a one-vehicle flight; a team (--vehicles > 1) flies the team survey")
        from companion.survey import TEAM_SHORT, TeamSurvey
        r = record_team(out, seed=seed, vehicles=n, workers=args.workers, duration_s=args.duration,
                        stereo=not args.mono, vo=not args.no_vo, scenario=sc,
                        survey=TEAM_SHORT if args.short else TeamSurvey(), path_seed=args.path_seed)
        for s in r["vehicles"]:
            cut = "" if s["survey_completed"] else ", cut short"
            hits = f", {s['collisions']} flights into structures" if s["collisions"] else ""
            kfs = f", {s['vo']['keyframes_written']} VO keyframes" if s["vo"] else ""
            print(f"{s['vehicle']}: {s['sim_time_s']:.1f} s, {s['frames']} frames, survey {s['path_length_m']:.0f} m "
                  f"{s['path_duration_s']:.0f} s{cut}{hits}{kfs}, {s['wall_time_s']:.0f} s")
        cross = ", ".join(f"{k} {v}" for k, v in r["crossings"].items())
        procs = f"{r['workers']} process{'es' if r['workers'] > 1 else ''}"
        print(f"recorded {n} vehicles in {r['wall_time_s']:.1f} s ({procs} at once); "
              f"path crossings: {cross}")
        print(f"EuRoC data sets: {out}/mav1 .. {out}/mav{n}")
        return 0
    if (out / "mav0").exists():
        raise SflyError(f"{out}/mav0 exists: choose another --out or remove it")
    if args.short:
        if args.sequence:
            raise SflyError("--short and --sequence name two different flights")
        from bridge.worldgen import scenario_world
        from companion.survey import TEAM_SHORT, ObstacleHeights, team_paths
        world = (sc.world if sc and sc.world else None) or "firefighter"
        terrain = scenario_world(world, seed, (sc or Scenario()).world_margin_m)
        path = team_paths(seed if args.path_seed is None else args.path_seed, 1,
                          ObstacleHeights(terrain) if terrain is not None else None, TEAM_SHORT)[0]
    else:
        if args.sequence and args.path_seed is not None:
            raise SflyError("--path-seed seeds the survey; --sequence names a fixed flight")
        path, world = sequence_path(args.sequence, seed)
    s = record(out, seed=seed, duration_s=args.duration, stereo=not args.mono, scenario=sc, path=path, world=world,
               vo=not args.no_vo, stop_after_survey=args.short, path_seed=args.path_seed)
    hits = f", {s['collisions']} flights into structures" if s["collisions"] else ""
    print(f"recorded {s['sim_time_s']:.1f} s ({s['frames']} frames of {', '.join(s['cameras'])}, {args.sequence or 'survey'} "
          f"{s['path_length_m']:.0f} m{'' if s['survey_completed'] else ', cut short'}{hits}) in {s['wall_time_s']:.1f} s")
    print(f"EuRoC data set: {out}")
    return 0


def cmd_vo(args) -> int:
    from tools.vo import cmd_vo as run
    return run(args)


# --------------------------------------------------------------------------- fly
def cmd_fly(args) -> int:
    from tools.fly import FlyOptions, fly, summary_line
    from tools.vision_flight import summary_line as vision_summary_line

    sc = _load_scenario(args) if args.scenario else None
    opts = FlyOptions(nav=args.nav, controller=args.controller, trajectory=args.trajectory,
                      seed=args.seed if args.seed is not None else 1, duration_s=args.duration,
                      budget_ms=args.budget_ms, budget_clock=args.budget_clock, scenario=sc, ground_url=args.ground)
    out = Path(args.out)
    r = fly(out, opts)
    print(vision_summary_line(r) if args.nav == "vision" else summary_line(r))
    print(f"run folder: {out}")
    return 0


# --------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sfly", description="sfly-hil: hardware-in-the-loop stack for micro helicopters")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-v info, -vv debug)")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="run N vehicles (bridge + autopilot each) in one process")
    s.add_argument("--vehicles", type=int, help="number of vehicles (sysid 1..N)")
    s.add_argument("--speed", type=float, help="1 = real time, 0 = as fast as possible (default 1 with a GCS)")
    s.add_argument("--gcs", default="none", help="GCS link URL, e.g. udpout:127.0.0.1:14550 (default none); with a "
                   "GCS and no scenario plan the vehicles wait on the ground, disarmed, for its commands")
    s.add_argument("--fly-plan", action="store_true", help="fly the scenario's plan even with a GCS (the built-in "
                   "one: arm at 1 s, take off to 2 m, land at 38 s); without a GCS it is always flown")
    s.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's, else until stopped)")
    s.add_argument("--scenario", help="scenario TOML file")
    s.add_argument("--seed", type=int, help="override the scenario's seed")
    s.add_argument("--hil-rate", type=int, help="HIL exchange rate in Hz (default 1000)")
    s.add_argument("--out", help="run folder to write")
    s.add_argument("--state-root", help=f"vehicles' parameters and keys (default {DEFAULT_STATE_ROOT}; none = keep nothing)")
    s.set_defaults(func=cmd_sim)

    b = sub.add_parser("bridge", help="run the simulator half: JSBSim, sensors, HIL link")
    b.add_argument("--autopilot", help=f"link to the autopilot (default tcpin:0.0.0.0:{HIL_PORT} + instance)")
    b.add_argument("--instance", type=int, default=0, help="vehicle instance: port offset, sysid = instance + 1")
    b.add_argument("--hil-rate", type=int, help="HIL exchange rate in Hz (default 1000; 250, PX4's, on serial links)")
    b.add_argument("--scenario", help="scenario TOML file")
    b.add_argument("--seed", type=int)
    b.add_argument("--duration", type=float, help="simulated seconds (default: until stopped)")
    b.add_argument("--speed", type=float, default=0.0, help="pace to the wall clock (1 = real time, 0 = lockstep only)")
    b.add_argument("--realtime", action="store_true", help="free-running in real time, as a board in HITL needs: "
                   "never wait for the autopilot, count every late exchange and frame")
    b.add_argument("--peer-timeout", type=float, default=0.5, help="report a silent autopilot after this many s")
    b.add_argument("--out", help="folder for hil.tlog and groundtruth.tum")
    b.add_argument("--frames", metavar="URL", help="send the scenario's cameras on this link (frame link, e.g. "
                   "tcpin:127.0.0.1:4600); needs a world in the scenario")
    b.set_defaults(func=cmd_bridge)

    a = sub.add_parser("autopilot", help="run the emulated flight controller (LLP + HLP)")
    a.add_argument("--sim", help=f"link to the simulator (default tcp:127.0.0.1:{HIL_PORT} + instance)")
    a.add_argument("--gcs", default="udpout:127.0.0.1:14550", help="GCS link URL (default udpout:127.0.0.1:14550)")
    a.add_argument("--instance", type=int, default=0)
    a.add_argument("--scenario", help="scenario TOML file (origin, airframe)")
    a.add_argument("--duration", type=float, help="stop after this much simulated time")
    a.add_argument("--companion", action="append", metavar="URL", help="a companion computer's link (sfly "
                   "companion --fcu), e.g. tcpin:127.0.0.1:14540; the onboard streams, unsigned; may be repeated")
    a.add_argument("--out", help="folder for gcs.tlog")
    a.add_argument("--fly-plan", action="store_true", help="fly the scenario's plan (arm, take off, land) unattended")
    a.add_argument("--state-root", help=f"parameters and keys (default {DEFAULT_STATE_ROOT}; none = keep nothing)")
    add_nice_argument(a, "as a flight controller on its own board")
    a.set_defaults(func=cmd_autopilot)

    r = sub.add_parser("record", help="fly a survey over the world and write a EuRoC data set")
    r.add_argument("--scenario", help="scenario TOML file (sensors, origin)")
    r.add_argument("--duration", type=float, help="simulated seconds (default: the whole survey and landing)")
    r.add_argument("--seed", type=int, help="varies the world and the survey path (default 1)")
    r.add_argument("--mono", action="store_true", help="only the downward camera cam0")
    r.add_argument("--sequence", help="a named flight (tools/sequences.py: hover, slow, fast, rotation, altitude, "
                   "structures, textureless, saturated, fast-rotation; default: the seeded survey)")
    r.add_argument("--vehicles", type=int, help="vehicles (default 1: one EuRoC folder OUT/mav0; N > 1: the team "
                   "survey, OUT/mav1 .. OUT/mavN, each vehicle in a process of its own)")
    r.add_argument("--workers", type=int, help="vehicle processes at once (default: one per vehicle)")
    r.add_argument("--short", action="store_true", help="the short team survey (12 m x 12 m around the pads, "
                   "~20 s per vehicle), recorded until the survey ends (no landing); a team's recording always ends so")
    r.add_argument("--no-vo", action="store_true", help="no onboard VO keyframes (mav0/vo0)")
    r.add_argument("--path-seed", type=int, help="seed of the survey path (default: --seed); the world and the "
                   "sensors keep --seed, so a map can be tested with flights it was not built from")
    r.add_argument("--out", required=True, help="data-set folder")
    r.set_defaults(func=cmd_record)

    o = sub.add_parser("vo", help="run the visual odometry on a EuRoC-layout folder, write a TUM trajectory")
    o.add_argument("folder", help="EuRoC ASL folder (from sfly record, or a public EuRoC sequence)")
    o.add_argument("--out", required=True, help="TUM trajectory to write (camera poses, up to scale)")
    o.add_argument("--camera", default="cam0", help="camera folder (default cam0)")
    o.add_argument("--max-frames", type=int, help="stop after this many frames")
    o.add_argument("--no-gyro", action="store_true", help="do not use imu0's gyro for the rotation prior")
    o.add_argument("--quiet", action="store_true", help="no progress bar")
    o.set_defaults(func=cmd_vo)

    f = sub.add_parser("fly", help="follow a trajectory with the companion's position controller (NMPC or PID)")
    f.add_argument("--nav", default="mocap",
                   help="navigation source: mocap (motion capture), or vision (the companion's VO + EKF alone: "
                        "no GPS, no motion capture, cam0 over the scenario's world, default the firefighter area)")
    f.add_argument("--controller", default="mpc", help="mpc (NMPC, PID fallback) or pid")
    f.add_argument("--trajectory",
                   help="figure8 (default with --nav mocap), loops (default with --nav vision: 5 loops round the "
                        "equipment hall, 372 m), short (vision, 24 m), or a file: .plan / .waypoints "
                        "(QGroundControl mission) or .csv (north, east, down)")
    f.add_argument("--out", required=True, help="run folder to write")
    f.add_argument("--seed", type=int, help="sensor noise seed (default 1)")
    f.add_argument("--duration", type=float, help="simulated seconds (default: take-off, the trajectory, landing)")
    f.add_argument("--ground", help="with --nav vision: the ground station's link (tcp:HOST:PORT, sfly groundstation): "
                   "keyframes out at 1 Hz, global poses back into the filter")
    f.add_argument("--budget-ms", type=float, default=10.0,
                   help="MPC step budget before the PID flies it, on --budget-clock (default 10)")
    f.add_argument("--budget-clock", choices=("none", "cpu", "wall"), default="none",
                   help="what the budget is checked against: none (default: the NMPC's iteration limits bound "
                        "its step, so a lockstep run is the same on a busy machine and an idle one; overruns "
                        "in CPU time are counted), cpu (the step's CPU time) or wall (a vehicle paced by real "
                        "time)")
    f.add_argument("--scenario", help="scenario TOML file (origin, sensors, parameters)")
    f.set_defaults(func=cmd_fly)

    from tools import campaign as campaign_cli, cao as cao_cli, companion as companion_cli, \
        groundstation as groundstation_cli, localise as localise_cli, map as map_cli, mission as mission_cli, \
        params_cli, runcheck
    companion_cli.register(sub)
    mission_cli.register(sub)
    map_cli.register(sub)
    cao_cli.register(sub)
    localise_cli.register(sub)
    groundstation_cli.register(sub)
    params_cli.register(sub)
    runcheck.register(sub)
    campaign_cli.register(sub)
    sub.add_parser("keys", help="MAVLink 2 signing keys per vehicle (sfly keys --help)", add_help=False)

    sub.add_parser("faultproxy", help="a faulty link between two nodes: loss, delay, duplication, reordering, "
                   "corruption, cuts; seeded (sfly faultproxy --help)", add_help=False)
    sub.add_parser("vserial", help="a virtual serial pair, or a pty relayed to a TCP port (sfly vserial --help)",
                   add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["keys"]:
        from tools import keys
        return keys.main(argv[1:])
    if argv[:1] == ["vserial"]:
        from tools import vserial
        return vserial.main(argv[1:])
    if argv[:1] == ["faultproxy"]:
        from tools import faultproxy
        return faultproxy.main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return args.func(args)
    except SflyError as exc:
        print(f"sfly {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
