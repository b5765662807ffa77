"""One vehicle of `sfly mission`, in one process or in two.

A vehicle is its simulator half and FCU (`SimPart`: tools.sim.Simulation with the vehicle at its
pad, the scripted pilot that arms it and takes off, its GCS link) and its companion computer
(`CompanionPart`: the vision node, the offboard control node, the ground link and the mission's
own logic: the PLAN from the ground station, the link cuts and the landing). They are joined by
two MAVLink links (the vision node's and the control node's) and the cameras' frames:

- one process (`run_together`): memory links and the in-process frame queue; after every HIL
  exchange in which the FCU sent the companion something, the companion's nodes and the
  mission's logic run.
- two processes (`run_sim` and `run_companion`, `sfly mission --only vehicle:K:sim` and
  `vehicle:K:companion`): TCP links the sim part listens on and the companion connects to, and
  the bridge's frame link.
- three processes (`run_bridge`, `run_fcu`, `run_companion`: `vehicle:K:bridge`, `vehicle:K:fcu`,
  `vehicle:K:companion`): the bridge alone (tools.sim.Simulation with a remote autopilot), the
  FCU on its HIL link, the companion.

common.lockstep keeps the companion on the same exchanges across processes as in one, so a seed
flies the same bytes in every layout (tests/test_lockstep.py).

Either way the companion decides its own landing (MAV_CMD_NAV_LAND on its link), and the sim
part ends the run when the vehicle has flown and is disarmed, or at the mission's time limit.
"""
from __future__ import annotations

import json
import logging
import math
import os
import signal
import time
from pathlib import Path

import numpy as np

from common.files import atomic_write

log = logging.getLogger(__name__)


def _mission():
    import tools.mission as m
    return m


def time_limit_s(o, sched) -> float:
    """Where the run stops if the vehicle has not landed by then (simulation time)."""
    limit = sched.plan_due_s + 600.0
    return limit if o.duration_s is None else min(limit, o.duration_s)


class SimPart:
    """The simulator half and the FCU of mission vehicle `job.index`."""

    def __init__(self, job, *, split: bool = False, host: str = "127.0.0.1"):
        from tools.sim import Simulation
        m = _mission()
        o, k = job.options, job.index
        self.job = job
        self.sysid = k + 1
        self.sched = m.schedule(o)
        self.sc = m._vehicle_scenario(o, k)
        self.limit_s = time_limit_s(o, self.sched)
        self.split = split
        job.out.mkdir(parents=True, exist_ok=True)

        class OneVehicle(Simulation):
            def _build_vehicle(self, i: int):
                return super()._build_vehicle(k)

        self.sim = sim = OneVehicle(self.sc, gcs_url=o.gcs_url, out_dir=job.out, speed=0)
        self.v = sim.vehicles[0]
        self.step_us = 1_000_000 // self.sc.hil_rate_hz
        self.flown = False
        self.companion_stopped = False          # one process: the companion's stop fault
        self.frame_sender = None
        if split:
            self._listen(host)
        else:
            self._in_memory()

    def _in_memory(self) -> None:
        """One process: the companion's two MAVLink links as memory pairs (its ends in
        companion_links); the frames go by the rig's in-process queue."""
        from autopilot.telemetry import ONBOARD_RATES_HZ
        from common.links import memory_pair
        from common.mavlink_io import MavEndpoint
        a, b = memory_pair("vision")
        c, d = memory_pair("companion")
        self._fcu_eps = [MavEndpoint(b, sysid=self.sysid, compid=1), MavEndpoint(d, sysid=self.sysid, compid=1)]
        for ep in self._fcu_eps:
            self.v.fcu.add_link(ep, ONBOARD_RATES_HZ, internal=True)
        self._tx = 0
        self.companion_links = (a, c)
        self.urls = None

    def _listen(self, host: str) -> None:
        """Two processes: the companion's links (vision, control, frames) as TCP listeners on
        `host`, the two MAVLink ones in lockstep, the frames lossless."""
        from autopilot.telemetry import ONBOARD_RATES_HZ
        from bridge.camera_rig import frame_link_sink
        from common.framelink import FrameSender
        from common.links import open_link
        from common.mavlink_io import MavEndpoint
        v = self.v
        links = [open_link(f"tcpin:{host}:0") for _ in range(3)]
        for link, name in zip(links[:2], ("vision node", "control node")):
            v.fcu.add_link(MavEndpoint(link, sysid=self.sysid, compid=1), ONBOARD_RATES_HZ, internal=True,
                           lockstep=True, name=f"companion {name}")
        self.frame_sender = FrameSender(links[2], lossless=True)
        v.cameras.add_sink(frame_link_sink(self.frame_sender, v.cameras))
        self.listen_links = links
        self.urls = tuple(f"tcp:{host}:{link.local_address[1]}" for link in links)

    @property
    def t_us(self) -> int:
        return self.sim.t_us

    def wait_companion(self, timeout_s: float = 120.0) -> None:
        """Split: hold the start until the companion is on all three links (what the FCU sends at
        the first exchange must reach it, as in one process)."""
        t_end = time.monotonic() + timeout_s
        while not all(link.connected for link in self.listen_links):
            if time.monotonic() > t_end:
                raise _mission().MissionError(f"mav{self.sysid}: no companion on {' '.join(self.urls)} "
                                              f"after {timeout_s:.0f} s")
            time.sleep(0.005)

    def done(self) -> bool:
        """Before an exchange: whether the run is over (flown and disarmed, or the time limit)."""
        v = self.v
        self.flown |= not v.fcu.commander.landed
        if self.flown and not v.bridge.armed:
            return True
        return self.t_us * 1e-6 >= self.limit_s

    def tick(self) -> None:
        """One HIL exchange."""
        sim = self.sim
        sim.run((sim.t_us + self.step_us) * 1e-6)
        v = self.v
        if v.bridge.cameras is not None and (self.companion_stopped or self._companion_gone()):
            v.bridge.cameras = None                 # the camera went with the companion: nothing more to render

    def companion_due(self) -> bool:
        """One process: whether the FCU sent the companion anything at the last exchange (its nodes
        run then, as common.lockstep ticks them in another process)."""
        tx = sum(ep.tx_messages for ep in self._fcu_eps)
        due, self._tx = tx != self._tx, tx
        return due

    def _companion_gone(self) -> bool:
        gates = self.v.fcu.gates
        return bool(gates) and all(not g.live for g in gates.values())

    def close_links(self) -> None:
        if self.split:
            for link in self.listen_links:
                link.close()

    def finish(self, extra: dict | None = None) -> dict:
        summary = self.sim.finish(extra, complete=False)        # the mission's manifest: tools.mission.finish
        if self.split:
            summary["companion_links"] = {name: g.stats() for name, g in
                                          zip(("vision", "control"), self.v.fcu.gates.values())}
            if self.frame_sender is not None:
                summary["frame_link"] = {"sent": self.frame_sender.sent, "dropped": self.frame_sender.dropped}
        return summary


class CompanionPart:
    """The companion computer of mission vehicle `job.index`: its nodes on (vision, control)
    endpoints and a frame source."""

    def __init__(self, job, vision_ep, control_ep, frames, clock_us, *, split: bool = False):
        import airframes
        from common.tlog import TlogWriter
        from companion.ground_nav import GroundNav, GroundNavConfig
        from companion.offboard_control import OffboardConfig, OffboardControlNode
        from companion.vision_nav import VisionNavConfig, VisionNavNode
        from groundstation.link import GroundLinkClient, Hello
        from tools.fly import FlyOptions, build_controller
        from tools.record import camera_info
        from tools.sim import scenario_cameras
        m = _mission()
        o, k = job.options, job.index
        self.job, self.o = job, o
        self.split = split
        self.sysid = sysid = k + 1
        self.name = name = f"mav{sysid}"
        self.sched = sched = m.schedule(o)
        sc = m._vehicle_scenario(o, k)
        af = self.airframe = airframes.load(sc.airframe, sc.jsbsim_model)
        self.camera_specs = scenario_cameras(sc, af)
        cams = {c.name: c for c in self.camera_specs}
        self.step_us = 1_000_000 // sc.hil_rate_hz
        faults = [f for f in (o.scenario.faults if o.scenario else ()) if f.vehicle == sysid]
        self.cuts = [(f.t_s, f.t_s + f.duration_s) for f in faults if f.kind == "ground_link_cut"]
        self.stop_s = min([f.t_s for f in faults if f.kind == "companion_stop"], default=math.inf)
        self.stopped = False
        self.limit_s = time_limit_s(o, sched)
        self.nav = nav = VisionNavNode(vision_ep, sysid, frames, cams["cam0"], gear_height_m=af.gear_height_m,
                                       cfg=VisionNavConfig())
        hello = Hello(name, sysid, Hello.camera_dict(camera_info(cams["cam0"])),
                      tuple(Hello.camera_dict(camera_info(cams[c])) for c in ("cam1", "cam2")))
        self.client = self.ground = None
        if job.ground_url is not None:           # (None: the baseline without a ground station)
            self.client = GroundLinkClient(job.ground_url, hello, queue=100_000)
            self.ground = GroundNav(nav, self.client, name, GroundNavConfig(period_s=0.0, images=True, wait_s=600.0))
            nav.ground = self.ground
        self.controller, rate_hz = build_controller(FlyOptions(nav="vision"), af)
        self.tlog = TlogWriter(job.out / "companion.tlog")
        inner = getattr(control_ep, "ep", control_ep)       # (a lockstep end wraps its endpoint)
        inner.tlog, inner.clock_us = self.tlog, clock_us
        self.node = OffboardControlNode(control_ep, sysid, self.controller,
                                        m.exploration_plan(sched.paths[k], o.climb_mps, o.explore_speed_mps),
                                        thrust_max_total_n=af.thrust_max_total_n, n_rotors=len(af.rotors),
                                        cfg=OffboardConfig(rate_hz=rate_hz, start_after_s=m.EXPLORE_START_S,
                                                           hand_back=False))
        self.plan = None
        self.plan_started_s = None
        self.plan_missing = False
        self.land_s = None
        self.events: list = []
        self.t0 = time.monotonic()

    def connect(self) -> None:
        if self.client is not None and not self.client.wait_connected(30.0):
            log.warning("%s: no ground station at %s: flying on", self.name, self.job.ground_url)

    # ------------------------------------------------------------------ before each exchange
    def pre(self, t_us: int) -> None:
        """The mission's logic, at each of the companion's steps, for the exchanges from t_us on."""
        o, sched, node, ground, client = self.o, self.sched, self.node, self.ground, self.client
        t_s = t_us * 1e-6
        events = self.events
        if client is not None and not self.stopped:
            client.set_time(t_us * 1000)
        if t_s >= self.limit_s:
            what = "mission time limit" if self.o.duration_s is None else "the mission's duration"
            if not events or events[-1][1] != what:
                events.append((t_s, what))
            return
        if self.stopped:
            return
        if self.plan is None:
            got = client.plans() if client is not None else []
            if got:
                self.plan = got[-1]
                events.append((t_s, f"plan {self.plan.id} received"))
            elif t_s >= sched.plan_due_s and not self.plan_missing:
                w0 = time.monotonic()
                while not got and client is not None and client.connected and time.monotonic() - w0 < o.plan_wait_s:
                    time.sleep(0.01)
                    got = client.plans()
                if got:
                    self.plan = got[-1]
                    events.append((t_s, f"plan {self.plan.id} received (waited {time.monotonic() - w0:.1f} s)"))
                else:
                    self.plan_missing = True
                    self.land_s = t_s + o.hold_s
                    events.append((t_s, "no plan from the ground station: holding, then landing"))
                    log.warning("%s: no plan from the ground station by %.0f s: holding, landing at %.0f s",
                                self.name, t_s, self.land_s)
        plan = self.plan
        if plan is not None and self.plan_started_s is None and t_s >= plan.due_ns * 1e-9:
            from companion.offboard_control import WaypointPlan
            from companion.trajectory import Waypoints
            path = np.asarray(plan.waypoints_ned_m, float)
            if not ground.rebased:
                events.append((t_s, "not in the map frame: cannot fly the plan"))
                self.land_s = t_s + o.hold_s
                self.plan_started_s = t_s
            else:
                yaw = np.full(len(path), np.nan)
                yaw[-1] = plan.yaw_rad
                if node.replan(WaypointPlan(Waypoints(path, yaw, plan.speed_mps, plan.climb_mps))):
                    self.plan_started_s = t_s
                    events.append((t_s, f"flying plan {plan.id}"))
                    self.land_s = plan.land_ns * 1e-9 if plan.land_ns >= 0 else None
        down = any(a <= t_s < b for a, b in self.cuts)
        if ground is not None and down != ground.link_down:
            ground.link_down = down
            events.append((t_s, "ground link cut" if down else "ground link back"))
        if t_s >= self.stop_s:
            self._stop(t_s)
            return
        if self.land_s is not None and t_s >= self.land_s and node.land_at_s is None:
            node.command_land(t_s + 0.5)
            events.append((t_s, "landing"))

    def _stop(self, t_s: float) -> None:
        """The companion_stop fault: no vision, no setpoints (the FCU's failsafes land the vehicle).
        In its own process it is killed (SIGKILL) once what it has is on disk."""
        self.stopped = True
        self.events.append((t_s, "companion stopped"))
        self.nav.stop()
        self.node.phase = "done"
        if self.client is not None:
            self.client.close()
        if self.split:
            self.write_partial()
            log.warning("%s: companion killed at t = %.3f s (scenario fault)", self.name, t_s)
            logging.shutdown()
            os.kill(os.getpid(), signal.SIGKILL)

    def spin(self) -> None:
        """After each exchange."""
        if not self.stopped:
            self.nav.spin()
            self.node.spin()

    # ------------------------------------------------------------------ results
    def figures(self, truth: np.ndarray) -> dict:
        from tools.fly import tracking_results
        from tools.vision_flight import navigation_results
        wall_s = time.monotonic() - self.t0
        if self.client is not None and not self.stopped:
            self.client.close()
        nav, ground, plan = self.nav, self.ground, self.plan
        results = tracking_results(self.node, self.controller, truth)
        results |= {"wall_time_s": wall_s, "vehicle": self.name,
                    "events": [(round(t, 3), e) for t, e in self.events],
                    "navigation": navigation_results(nav, truth), "vision_node": nav.summary(),
                    "ground": ground.summary() if ground is not None else None, "plan_received": plan is not None,
                    "plan_started_s": self.plan_started_s, "explore_planned_s": self.sched.explore_s[self.job.index]}
        offset = np.asarray(self.pad_offset(), float)
        results["pad_offset_ned_m"] = offset.tolist()
        if plan is not None:
            results["plan"] = {"id": plan.id, "due_s": plan.due_ns * 1e-9, "land_s": plan.land_ns * 1e-9,
                               "goal_map_ned_m": np.asarray(plan.waypoints_ned_m)[-1].tolist()}
            land_s = self.land_s
            if land_s is not None:
                # the estimate (map frame) and the truth (world frame) at the landing command
                rows = ground.map_rows()
                if len(rows):
                    i = int(np.searchsorted(rows[:, 0], land_s) - 1)
                    results["plan"]["estimate_at_land_map_ned_m"] = rows[max(i, 0), 1:4].tolist()
                if len(truth):
                    j = int(np.searchsorted(truth[:, 0], land_s) - 1)
                    results["plan"]["truth_at_land_world_ned_m"] = (truth[max(j, 0), 1:4] + offset).tolist()
                    results["plan"]["land_command_s"] = land_s
        return results

    def pad_offset(self) -> tuple[float, float, float]:
        from tools.sim import vehicle_home
        return vehicle_home(_mission()._vehicle_scenario(self.o, self.job.index), self.job.index)[0]

    def write(self, truth: np.ndarray, results: dict) -> None:
        from tools.fly import _write_vision, write_reference_tum
        out = self.job.out
        self.tlog.close()
        write_reference_tum(out / "reference.tum", self.node)
        _write_vision(out, self.nav, truth, results)
        _mission()._write_mission_frames(out, self.nav, self.ground, truth, np.asarray(self.pad_offset(), float))

    def write_partial(self) -> None:
        """What a companion about to be killed leaves: its estimates and events (companion.json)."""
        from tools.recorder import write_tum
        from tools.vision_flight import write_estimate_tum
        out = self.job.out
        self.tlog.close()
        write_estimate_tum(out / "estimate_local.tum", self.nav)
        rows = self.ground.map_rows() if self.ground is not None and self.ground.T_map_local is not None \
            else np.zeros((0, 8))
        write_tum(out / "estimate.tum", rows, "the ground station's map frame (NED)")
        m = _mission()
        d = {"vehicle": self.name, "events": [(round(t, 3), e) for t, e in self.events],
             "ground": self.ground.summary() if self.ground is not None else None,
             "vision_node": self.nav.summary(), "plan_received": self.plan is not None,
             "plan_started_s": self.plan_started_s}
        (out / "companion.json").write_text(json.dumps(m._jsonable(d), indent=1) + "\n")


def _finish_results(results: dict, summary: dict, out: Path) -> dict:
    results["sim_time_s"] = summary["sim_time_s"]
    results["landed"] = not summary["vehicles"][0]["armed_at_end"]
    w = results.get("wall_time_s") or 0.0
    results["real_time_factor"] = summary["sim_time_s"] / w if w > 0 else math.inf
    (out / "vehicle.json").write_text(json.dumps(_mission()._jsonable(results), indent=1) + "\n")
    return results


# --------------------------------------------------------------------------- one process

def run_together(job) -> dict:
    """The vehicle in the calling process; its figures (vehicle.json)."""
    from common.mavlink_io import MavEndpoint
    from companion.camera import SimulatorSource
    from pymavlink.dialects.v20 import development as mavlink
    sp = SimPart(job)
    a, c = sp.companion_links
    vision_ep = MavEndpoint(a, sysid=sp.sysid, compid=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    control_ep = MavEndpoint(c, sysid=sp.sysid, compid=191)
    cp = CompanionPart(job, vision_ep, control_ep, SimulatorSource(queue=sp.v.frames), sp.sim.clock_us)
    cp.connect()
    t0 = time.monotonic()
    try:
        cp.pre(0)
        while not sp.done():
            sp.companion_stopped = cp.stopped
            sp.tick()
            if sp.companion_due():         # the companion runs when the FCU has sent it something
                cp.spin()
                cp.pre(sp.t_us)
    finally:
        sp.sim.wall_s = time.monotonic() - t0
        truth = sp.v.record.truth_array()
        results = cp.figures(truth)
        summary = sp.finish({"mission": results})
        cp.write(truth, results)
    return _finish_results(results, summary, job.out)


# --------------------------------------------------------------------------- two processes

def run_sim(job, announce=print, host: str = "127.0.0.1") -> dict:
    """`--only vehicle:K:sim`: the simulator half and the FCU, listening on `host`; `announce` gets
    the line with the three URLs the companion connects to. Writes sim.json last; returns its summary."""
    sp = SimPart(job, split=True, host=host)
    announce(f"vehicle {sp.sysid}: companion links on {' '.join(sp.urls)}")
    sp.wait_companion()
    t0 = time.monotonic()
    try:
        while not sp.done():
            sp.tick()
    finally:
        sp.sim.wall_s = time.monotonic() - t0
        sp.close_links()
        summary = sp.finish()
        _close_vehicle(job, sp.sim, sp.v, summary, companion_lost=sp._companion_gone())
    return summary


# --------------------------------------------------------------------------- three processes

class BridgePart:
    """The simulator half alone (tools.sim.Simulation with its autopilot in another process): the
    physics, the sensors, the cameras on a lossless frame link, the truth."""

    def __init__(self, job, host: str = "127.0.0.1"):
        from bridge.camera_rig import frame_link_sink
        from common.framelink import FrameSender
        from common.links import open_link
        from tools.sim import Simulation
        m = _mission()
        o, k = job.options, job.index
        self.job, self.sysid = job, k + 1
        self.sc = m._vehicle_scenario(o, k)
        job.out.mkdir(parents=True, exist_ok=True)

        class OneVehicle(Simulation):
            def _build_vehicle(self, i: int):
                return super()._build_vehicle(k)

        self.sim = sim = OneVehicle(self.sc, gcs_url=None, out_dir=job.out, speed=0, remote_autopilot=host)
        self.v = v = sim.vehicles[0]
        self.step_us = 1_000_000 // self.sc.hil_rate_hz
        self.frame_link = open_link(f"tcpin:{host}:0")
        self.frame_sender = FrameSender(self.frame_link, lossless=True)
        v.cameras.add_sink(frame_link_sink(self.frame_sender, v.cameras))
        self.urls = (sim.hil_url(v), f"tcp:{host}:{self.frame_link.local_address[1]}")

    def run(self) -> None:
        sim, v = self.sim, self.v
        link = v.bridge.ep.link
        t_end = time.monotonic() + 120.0
        while not link.connected:                    # the FCU first: the first exchange waits for it
            if time.monotonic() > t_end:
                raise _mission().MissionError(f"mav{self.sysid}: no FCU on {self.urls[0]} after 120 s")
            time.sleep(0.005)
        while not sim.autopilot_gone:
            sim.run((sim.t_us + self.step_us) * 1e-6)
            if v.bridge.cameras is not None and self.frame_sender.dropped and not self.frame_link.connected:
                v.bridge.cameras = None              # the companion (the cameras' reader) has gone

    def finish(self, fcu_json: Path, wait_s: float = 120.0) -> dict:
        """Close the run folder with the FCU part's fcu.json merged in."""
        from tools.sim import hover_stats
        self.frame_link.close()
        self.v.bridge.ep.link.close()
        t_end = time.monotonic() + wait_s
        while not fcu_json.is_file() and time.monotonic() < t_end:
            time.sleep(0.05)
        f = json.loads(fcu_json.read_text()) if fcu_json.is_file() else None
        summary = self.sim.finish({"fcu": f} if f is not None else None, complete=False)
        if f is not None:
            s = summary["vehicles"][0]
            s["commands"] = f["commands"]
            s["rotor_failure_detected"] = f["rotor_failure_detected"]
            s["hover"] = hover_stats(self.v.record.truth_array(), [tuple(x) for x in f["setpoints"]])
            summary["companion_links"] = f["companion_links"]
            cfg = self.job.out / "config.json"
            d = json.loads(cfg.read_text())
            d["summary"] = _mission()._jsonable(summary)
            d["parameters"] = {f"vehicle{self.sysid}": f["parameters"]}
            cfg.write_text(json.dumps(d, indent=2, default=str) + "\n")
        summary["frame_link"] = {"sent": self.frame_sender.sent, "dropped": self.frame_sender.dropped}
        return summary


class FcuPart:
    """The FCU alone, on the bridge part's HIL link: its GCS link, the scripted pilot (arm, take
    off) and the companion's two lockstep links."""

    def __init__(self, job, hil_url: str, host: str = "127.0.0.1"):
        import airframes
        from autopilot.telemetry import ONBOARD_RATES_HZ
        from common.links import open_link
        from common.mavlink_io import MavEndpoint
        from common.tlog import TlogWriter
        from tools.sim import build_fcu
        m = _mission()
        o, k = job.options, job.index
        self.job, self.sysid = job, k + 1
        sched = m.schedule(o)
        sc = m._vehicle_scenario(o, k)
        af = airframes.load(sc.airframe, sc.jsbsim_model)
        self.limit_s = time_limit_s(o, sched)
        self.step_us = 1_000_000 // sc.hil_rate_hz
        self._epoch_us = int(time.time() * 1e6)
        self.tlogs = []
        job.out.mkdir(parents=True, exist_ok=True)

        def tlog(name: str):
            w = TlogWriter(job.out / name)
            self.tlogs.append(w)
            return w

        clock = lambda: self._epoch_us + max(0, self.fcu.t_us)
        self.sim_ep = MavEndpoint(open_link(hil_url), sysid=self.sysid, compid=1)
        self.setpoints: list = []

        def on_pilot(msg):
            if msg.get_type() == "POSITION_TARGET_LOCAL_NED":
                self.setpoints.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z))

        self.fcu, self.pilot = build_fcu(sc, af, k, self.sim_ep, gcs_url=o.gcs_url, state_root=None, tlog=tlog,
                                         clock=clock, on_pilot_message=on_pilot)
        self.links = [open_link(f"tcpin:{host}:0") for _ in range(2)]
        for link, name in zip(self.links, ("vision node", "control node")):
            self.fcu.add_link(MavEndpoint(link, sysid=self.sysid, compid=1), ONBOARD_RATES_HZ, internal=True,
                              lockstep=True, name=f"companion {name}")
        self.urls = tuple(f"tcp:{host}:{link.local_address[1]}" for link in self.links)
        self.flown = False

    def run(self) -> None:
        fcu, pilot, ep = self.fcu, self.pilot, self.sim_ep
        t_end = time.monotonic() + 120.0
        while not all(link.connected for link in self.links):
            if time.monotonic() > t_end:
                raise _mission().MissionError(f"mav{self.sysid}: no companion on {' '.join(self.urls)} after 120 s")
            time.sleep(0.005)
        while True:
            t_next = 0 if fcu.t_us < 0 else fcu.t_us + self.step_us
            self.flown |= not fcu.commander.landed
            if self.flown and not fcu.armed_sent or t_next * 1e-6 >= self.limit_s:
                return
            while True:                          # the next exchange
                if ep.wait(0.05) and fcu.spin():
                    break
                if ep.link.peer_left:
                    log.warning("mav%d: the bridge closed the HIL link at t = %.3f s", self.sysid, fcu.t_us * 1e-6)
                    return
                if not ep.wait(0.0):
                    fcu.spin()                   # the GCS link, while the bridge is silent
            pilot.spin()

    def finish(self) -> Path:
        """fcu.json (what the bridge part merges into the run folder), then the links closed."""
        f = self.fcu
        d = {"commands": [(round(t, 2), c, r) for t, c, r in self.pilot.results],
             "rotor_failure_detected": None if f.detected_rotor is None else {
                 "motor": f.detected_rotor + 1, "t_s": f.rotor_failure_t_us * 1e-6},
             "setpoints": self.setpoints, "parameters": f.params.as_dict(),
             "companion_links": {n: g.stats() for n, g in zip(("vision", "control"), f.gates.values())},
             "hil_repeats": f.hil_repeats, "t_s": f.t_us * 1e-6}
        for w in self.tlogs:
            w.close()
        path = self.job.out / "fcu.json"
        atomic_write(path, json.dumps(_mission()._jsonable(d), indent=1) + "\n", fsync=False)
        for link in self.links:
            link.close()
        self.sim_ep.link.close()
        return path


def run_bridge(job, announce=print, host: str = "127.0.0.1") -> dict:
    """`--only vehicle:K:bridge`: the simulator half, listening on `host`; `announce` gets the line
    with its HIL and frame URLs. Writes sim.json last; returns its summary."""
    bp = BridgePart(job, host)
    announce(f"vehicle {bp.sysid}: bridge on {bp.urls[0]} frames {bp.urls[1]}")
    t0 = time.monotonic()
    try:
        bp.run()
    finally:
        bp.sim.wall_s = time.monotonic() - t0
        summary = bp.finish(job.out / "fcu.json")
        gates = summary.get("companion_links") or {}
        _close_vehicle(job, bp.sim, bp.v, summary, companion_lost=any(g["state"] == "gone" for g in gates.values()))
    return summary


def run_fcu(job, hil_url: str, announce=print, host: str = "127.0.0.1") -> None:
    """`--only vehicle:K:fcu`: the FCU, listening on `host`; `announce` gets the line with the
    companion's two URLs."""
    fp = FcuPart(job, hil_url, host)
    announce(f"vehicle {fp.sysid}: companion links on {' '.join(fp.urls)}")
    try:
        fp.run()
    finally:
        fp.finish()


def _close_vehicle(job, sim, v, summary: dict, companion_lost: bool) -> None:
    """sim.json, written last; if the companion was killed, vehicle.json from what it left."""
    truth = v.record.truth_array()
    m = _mission()
    summary["companion_lost"] = companion_lost
    (job.out / "sim.json").write_text(json.dumps(m._jsonable(summary), indent=1) + "\n")
    comp = job.out / "companion.json"
    if comp.is_file():                   # the companion was killed: the vehicle's figures are what is left
        r = json.loads(comp.read_text())
        r["wall_time_s"] = sim.wall_s
        from tools.sim import vehicle_home
        offset = list(vehicle_home(sim.scenario, job.index)[0])
        r["pad_offset_ned_m"] = offset
        m.write_world_truth(job.out, truth, np.asarray(offset))
        _finish_results(r, summary, job.out)


def run_companion(job, urls: tuple[str, str, str], sim_wait_s: float = 300.0) -> dict:
    """`--only vehicle:K:companion`: the companion on the sim part's three links (vision, control,
    frames). After the run it waits for the sim part's sim.json and writes vehicle.json."""
    from common.framelink import FrameReceiver
    from common.links import open_link
    from common.lockstep import CompanionEnd, CompanionSync, LockstepFrames
    from common.mavlink_io import MavEndpoint
    from pymavlink.dialects.v20 import development as mavlink
    from tools.recorder import read_tum
    m = _mission()
    sysid = job.index + 1
    links = [open_link(u) for u in urls]
    epoch_us = int(time.time() * 1e6)
    clock = {"t_us": 0}
    clock_us = lambda: epoch_us + clock["t_us"]
    vision = CompanionEnd(MavEndpoint(links[0], sysid=sysid, compid=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY))
    control = CompanionEnd(MavEndpoint(links[1], sysid=sysid, compid=191))
    import airframes
    from tools.sim import scenario_cameras
    sc = m._vehicle_scenario(job.options, job.index)
    specs = scenario_cameras(sc, airframes.load(sc.airframe, sc.jsbsim_model))
    frames = LockstepFrames(FrameReceiver(links[2]), specs)
    sync = CompanionSync([vision, control], frames)
    cp = CompanionPart(job, vision, control, frames, clock_us, split=True)
    cp.connect()
    t_end = time.monotonic() + 60.0
    while not all(link.connected for link in links):
        if time.monotonic() > t_end:
            raise m.MissionError(f"mav{sysid}: the sim part is not on {' '.join(urls)}")
        time.sleep(0.01)
    cp.pre(0)
    sync.hello()
    try:
        while True:
            t_ns = sync.advance()
            if t_ns is None:
                break                          # the sim part ended the run
            clock["t_us"] = t_ns // 1000
            cp.spin()
            t_next = t_ns // 1000 + cp.step_us
            clock["t_us"] = t_next
            cp.pre(t_next)
            sync.ready()
    finally:
        for link in links:
            link.close()
    sim_json = job.out / "sim.json"
    t_end = time.monotonic() + sim_wait_s
    while not sim_json.is_file() and time.monotonic() < t_end:
        time.sleep(0.1)
    if not sim_json.is_file():
        raise m.MissionError(f"mav{sysid}: the sim part left no {sim_json} within {sim_wait_s:.0f} s")
    summary = json.loads(sim_json.read_text())
    truth = read_tum(job.out / "groundtruth.tum")
    results = cp.figures(truth)
    results["lockstep_wait_s"] = round(sync.waits_s, 1)
    cp.write(truth, results)
    cfg = job.out / "config.json"
    if cfg.is_file():
        d = json.loads(cfg.read_text())
        d["mission"] = m._jsonable(results)
        cfg.write_text(json.dumps(d, indent=2, default=str) + "\n")
    return _finish_results(results, summary, job.out)
