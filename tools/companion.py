"""`sfly companion`: the companion computer on its own, free-running, as on the vehicle.

The FireFly's onboard computer runs the vision node (cam0 -> VO -> EKF -> ODOMETRY to the FCU)
and the position controller (NMPC, PID fallback -> SET_ATTITUDE_TARGET) on one MAVLink link to
the FCU (`sfly autopilot --companion URL`; both components share it, as mavlink-router shares
a serial port: common.links.SharedLink) and takes cam0 from the bridge's frame link
(`sfly bridge --frames URL`). Nothing waits for anything: it runs on the FCU's clock as its
messages bring it, so it is the companion of a vehicle flown in real time (`sfly bridge
--realtime`); the NMPC's budget is checked against the wall clock by default, as onboard.

    sfly bridge --realtime --scenario S --frames tcpin:127.0.0.1:4600 --autopilot tcpin:127.0.0.1:4560
    sfly autopilot --scenario S --sim tcp:127.0.0.1:4560 --companion tcpin:127.0.0.1:14540 --fly-plan
    sfly companion --scenario S --fcu tcp:127.0.0.1:14540 --frames tcp:127.0.0.1:4600 --out DIR

(`vision_scenario_toml` writes a scenario S for this: no GPS, no motion capture, the firefighter
area, cam0, the pilot's arm and take-off.) The companion takes over once the vehicle is in the
air, flies the trajectory, hands back to AUTO.LOITER and lands it (MAV_CMD_NAV_LAND); it stops
when the vehicle has landed and disarmed, at --duration (FCU time), when the FCU's link goes or
its clock stands still for FCU_STOPPED_S (the simulator stopped), or on Ctrl-C. It writes DIR/estimate.tum (the filter, the FCU's local NED), DIR/reference.tum,
DIR/companion.tlog (every message of the link, wall-clock stamps) and DIR/companion.json
(the nodes' figures, the frames: received, processed, late), and prints one summary line.

A frame is on time when it reaches the companion within one frame period of the end of its
exposure. The companion knows simulation time only from the FCU's messages, so it estimates
the wall time of a simulation instant from the least-delayed FCU message (the minimum over the
run of the wall time at which the newest stamp was read, minus that stamp): a frame's lateness is measured against that.
"""
from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from common.errors import SflyError

log = logging.getLogger(__name__)

COMPANION_PORT = 14540            # PX4's onboard (offboard API) MAVLink port
FCU_STOPPED_S = 3.0               # the FCU's messages' time standing still this long (wall): the run is over


def register(sub) -> None:
    from tools.cli import add_nice_argument
    p = sub.add_parser("companion", help="run the companion computer (VO + EKF + NMPC) on its own, in real time, "
                       "on the FCU's companion link and the bridge's frame link")
    p.add_argument("--fcu", help=f"MAVLink link to the FCU (sfly autopilot --companion; default "
                   f"tcp:127.0.0.1:{COMPANION_PORT} + instance)")
    p.add_argument("--frames", required=True, help="the bridge's frame link (sfly bridge --frames), e.g. "
                   "tcp:127.0.0.1:4600")
    p.add_argument("--instance", type=int, default=0, help="vehicle instance: sysid = instance + 1")
    p.add_argument("--scenario", help="scenario TOML file (the bridge's: airframe, cameras, origin)")
    p.add_argument("--trajectory", default="short", help="short (24 m, default), loops (372 m), figure8, or a "
                   ".plan / .waypoints / .csv file")
    p.add_argument("--controller", default="mpc", help="mpc (NMPC, PID fallback) or pid")
    p.add_argument("--budget-ms", type=float, default=10.0, help="NMPC step budget before the PID flies it")
    p.add_argument("--budget-clock", choices=("none", "cpu", "wall"), default="wall",
                   help="what the budget is checked against (default wall: the vehicle runs in real time)")
    p.add_argument("--duration", type=float, help="stop at this FCU time, s (default: when it has landed)")
    add_nice_argument(p, "as on a computer of its own")
    p.add_argument("--out", required=True, help="folder to write")
    p.set_defaults(func=cmd_companion)


def vision_scenario_toml(seed: int = 1, hil_rate_hz: int = 250, duration_s: float | None = None) -> str:
    """The scenario of `sfly fly --nav vision` as a file for the bridge, the autopilot and the
    companion in their own processes."""
    from tools.fly import VISION_ARM_S, VISION_TAKEOFF_ALT_M, VISION_TAKEOFF_S
    lines = ['name = "vision-realtime"', f"seed = {int(seed)}", f"hil_rate_hz = {int(hil_rate_hz)}",
             'world = "firefighter"', 'cameras = ["cam0"]']
    if duration_s is not None:
        lines.append(f"duration_s = {float(duration_s)}")
    lines += ["", "[sensors]", "gps = false", "mocap = false",
              "", "[[plan]]", f"t_s = {VISION_ARM_S}", 'command = "arm"',
              "", "[[plan]]", f"t_s = {VISION_TAKEOFF_S}", 'command = "takeoff"', f"altitude_m = {VISION_TAKEOFF_ALT_M}"]
    return "\n".join(lines) + "\n"


class _TimedSource:
    """The frame link read by a thread of its own, as a camera driver takes frames off the wire
    whatever the VO is doing: each frame's arrival is measured against the simulation clock as
    the FCU's messages give it (see the module docstring); frames wait for the vision node in a
    queue of `max_waiting`, the oldest dropped and counted when the VO falls behind."""

    def __init__(self, source, specs, clock, max_waiting: int = 4):
        self.source = source                             # companion.camera.SimulatorSource on the link
        self.clock = clock
        self.period_s = {s.name: 1.0 / s.rate_hz for s in specs}
        self.half_exposure_s = {s.name: 0.5 * s.exposure.exposure_s for s in specs}
        self.received = 0
        self.late = 0
        self.skipped = 0                                 # dropped unprocessed: the VO behind
        self.age_s: list[float] = []
        self._waiting = deque()
        self._max = max_waiting
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="frame-link", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        link = self.source.receiver.link
        while not self._stop.is_set():
            if not link.wait_readable(0.05):
                continue
            got = list(self.source.frames())
            if not got:
                continue
            now_sim = self.clock.sim_now_s()
            for f in got:
                self.received += 1
                if now_sim is not None:
                    age = now_sim - (f.t_ns * 1e-9 + self.half_exposure_s.get(f.camera, 0.0))
                    self.age_s.append(age)
                    self.late += age > self.period_s.get(f.camera, math.inf)
                if len(self._waiting) >= self._max:
                    self._waiting.popleft()
                    self.skipped += 1
                self._waiting.append(f)

    def frames(self):
        out = []
        while self._waiting:
            out.append(self._waiting.popleft())
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


class _SimClock:
    """Simulation time now, from the newest FCU message stamp as it is read and the wall clock."""

    def __init__(self):
        self.offset_s: float | None = None           # min over samples of (wall - stamp)

    def on_stamp(self, t_us: int) -> None:
        d = time.monotonic() - t_us * 1e-6
        if self.offset_s is None or d < self.offset_s:
            self.offset_s = d

    def sim_now_s(self) -> float | None:
        return None if self.offset_s is None else time.monotonic() - self.offset_s


def cmd_companion(args) -> int:
    from tools.cli import _Stop, apply_nice
    apply_nice(args.nice, logging.WARNING, "companion: ", ": on a busy machine the VO may fall behind")
    r = run(args, should_stop=_Stop())
    print(summary_line(r))
    return 0


def run(args, should_stop=lambda: False) -> dict:
    import airframes
    from pymavlink.dialects.v20 import development as mavlink

    from common.framelink import FrameReceiver
    from common.links import SharedLink, open_link
    from common.mavlink_io import MavEndpoint
    from common.tlog import TlogWriter
    from companion.camera import SimulatorSource
    from companion.offboard_control import OffboardConfig, OffboardControlNode
    from companion.vision_nav import VisionNavConfig, VisionNavNode
    from tools.cli import _load_scenario
    from tools.fly import VISION_START_AFTER_S, FlyOptions, _vision_plan, build_controller, check_options
    from tools.sim import scenario_cameras
    from tools.vision_flight import write_estimate_tum

    opts = FlyOptions(nav="vision", controller=args.controller, trajectory=args.trajectory,
                      budget_ms=args.budget_ms, budget_clock=args.budget_clock, duration_s=args.duration)
    check_options(opts)
    sc = _load_scenario(args)
    af = airframes.load(sc.airframe, sc.jsbsim_model)
    specs = scenario_cameras(sc, af)
    cams = {c.name: c for c in specs}
    if "cam0" not in cams:
        raise SflyError("the scenario's cameras have no cam0: the vision node needs it (cameras = [\"cam0\", ...])")
    plan, _, _ = _vision_plan(opts.trajectory, sc.origin)
    controller, rate_hz = build_controller(opts, af)
    sysid = args.instance + 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fcu_url = args.fcu or f"tcp:127.0.0.1:{COMPANION_PORT + args.instance}"
    link = open_link(fcu_url)
    frame_link = None
    tlog = TlogWriter(out / "companion.tlog")
    try:
        frame_link = open_link(args.frames)
        shared = SharedLink(link)
        # one tlog for the link: the control node logs what arrives and what it sends, the vision
        # node only what it sends (what arrives is the same bytes)
        vision_ep = MavEndpoint(shared.view("vision"), sysid=sysid, compid=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
                                tlog=tlog, tlog_received=False)
        control_ep = MavEndpoint(shared.view("control"), sysid=sysid, compid=191, tlog=tlog)
        clock = _SimClock()
        source = _TimedSource(SimulatorSource(receiver=FrameReceiver(frame_link),
                                              camera_names=tuple(c.name for c in specs)), specs, clock)
        nav = VisionNavNode(vision_ep, sysid, source, cams["cam0"], gear_height_m=af.gear_height_m,
                            cfg=VisionNavConfig())
        node = OffboardControlNode(control_ep, sysid, controller, plan, thrust_max_total_n=af.thrust_max_total_n,
                                   n_rotors=len(af.rotors),
                                   cfg=OffboardConfig(rate_hz=rate_hz, start_after_s=VISION_START_AFTER_S))
        from companion.ekf import warm_up
        warm_up()                                         # compile now, not inside the first IMU sample
        print(f"companion: ready: vision node and {opts.controller} controller on {fcu_url}, frames on {args.frames}",
              flush=True)
        try:
            r = _loop(args, link, frame_link, nav, node, clock, should_stop)
        finally:
            source.close()
    finally:
        tlog.close()
        link.close()
        if frame_link is not None:
            frame_link.close()
    from tools.fly import write_reference_tum
    n_est = write_estimate_tum(out / "estimate.tum", nav)
    write_reference_tum(out / "reference.tum", node)
    ages = np.array(source.age_s) * 1e3
    r |= {"trajectory": opts.trajectory, "controller": opts.controller, "budget_clock": opts.budget_clock,
          "estimate_rows": n_est, "reference_end_s": node.finished_s, "engaged_s": node.engaged_s,
          "fallback_switches": getattr(controller, "switches", 0),
          "fallback_steps": getattr(controller, "fallback_steps", 0),
          "frames": {"received": source.received, "late": source.late, "skipped": source.skipped,
                     "age_ms": ({"median": float(np.median(ages)), "p99": float(np.percentile(ages, 99)),
                                 "max": float(ages.max())} if len(ages) else None)},
          "vision_node": nav.summary(), "fcu_link": shared.stats(), "frame_link_rx_bytes": frame_link.rx_bytes}
    (out / "companion.json").write_text(json.dumps(r, indent=2, default=float) + "\n")
    return r


def _loop(args, link, frame_link, nav, node, clock, should_stop) -> dict:
    """Until landed and disarmed, the FCU gone, --duration or a stop: whatever has arrived, handled."""
    import select
    from pymavlink.dialects.v20 import development as mavlink
    t0 = time.monotonic()
    waited_said = False
    while not link.connected or not frame_link.connected:
        if should_stop():
            return {"ended": "stopped before the links came up", "wall_s": time.monotonic() - t0}
        if not waited_said and time.monotonic() - t0 > 2.0:
            log.info("waiting for the FCU on %s and the frames on %s", link.url, frame_link.url)
            waited_said = True
        link.wait_readable(0.05)
        link.read()                                # (nothing to keep before the nodes run)
        frame_link.wait_readable(0.0)
    flown = False
    land_sent = False
    ended = "stopped"
    last_t_us, last_change = 0, time.monotonic()
    fds = [fd for fd in (link.fileno(), frame_link.fileno()) if fd is not None]
    while not should_stop():
        try:
            select.select(fds, [], [], 0.01)
        except (OSError, ValueError):
            pass
        nav.spin()
        if nav.t_us:
            clock.on_stamp(nav.t_us)               # the newest stamp, as soon as it is read
        node.spin()
        t_s = node.t_s
        flown |= nav.armed and nav.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
        if node.phase == "done" and not land_sent:
            node.command_land(t_s + 0.5)
            land_sent = True
        if flown and not nav.armed:
            ended = "landed"
            break
        if args.duration is not None and t_s >= args.duration:
            ended = "duration"
            break
        if link.peer_left:
            ended = "the FCU's link closed"
            log.warning("the FCU left %s at t = %.2f s", link.url, t_s)
            break
        if nav.t_us != last_t_us:
            last_t_us, last_change = nav.t_us, time.monotonic()
        elif last_t_us and time.monotonic() - last_change > FCU_STOPPED_S:
            ended = "the FCU's clock stopped"
            log.warning("the FCU's clock stopped at t = %.2f s (no new message time for %.0f s)", t_s, FCU_STOPPED_S)
            break
    return {"ended": ended, "wall_s": time.monotonic() - t0, "fcu_time_s": node.t_s}


def summary_line(r: dict) -> str:
    f = r["frames"]
    n = max(1, f["received"])
    vn = r["vision_node"]
    line = (f"companion: {r['ended']} at t = {r.get('fcu_time_s', 0.0):.1f} s after {r['wall_s']:.1f} s; "
            f"frames {f['received']} received, {f['late']} late ({100.0 * f['late'] / n:.2f} %), "
            f"{vn['frames_processed']} through the VO (lost {vn['vo_losses']} times); "
            f"NMPC fallback {r['fallback_switches']} switches ({r['fallback_steps']} steps)")
    return line
