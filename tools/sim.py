"""`sfly sim`: N vehicles (bridge + FCU each) in one process, exchanging encoded MAVLink.

The scheduler is single-threaded and deterministic: per HIL period every bridge
sends its sensors, every FCU handles what arrived, every bridge collects its
controls and advances the physics. What crosses a node boundary is bytes on a
memory link (contract 4), so the same encoders and parsers run as over TCP or
serial. Pacing to the wall clock sleeps until an absolute schedule.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import airframes
from autopilot.fcu import Fcu, FcuConfig
from autopilot.telemetry import ONBOARD_RATES_HZ
from bridge.fdm import FlightDynamics
from bridge.hil import BridgeConfig, BridgeError, HilBridge
from bridge.world import World
from common import geodesy
from common.config import FailureStep, Origin, Scenario, write_effective
from common.errors import SflyError
from common.files import write_manifest
from common.links import memory_pair, open_link
from common.mavlink_io import MavEndpoint
from common.tlog import TlogWriter
from groundstation.pilot import ScriptedPilot
from tools.recorder import RunRecording, VehicleRecord

log = logging.getLogger(__name__)

GCS_PORT = 14550            # PX4: every instance's GCS link goes to the same remote port
TRUTH_RATE_HZ = 100
MOTOR_LOG_RATE_HZ = 50


@dataclass
class Vehicle:
    index: int
    sysid: int
    home: Origin
    offset_ned_m: tuple[float, float, float]
    bridge: HilBridge
    fcu: Fcu
    pilot: ScriptedPilot
    record: VehicleRecord
    tlogs: list
    cameras: object | None = None          # bridge.camera_rig.CameraRig when the scenario has a world
    frames: object | None = None           # companion.camera.FrameQueue: the in-process hand-off to the companion


def scenario_cameras(scenario: Scenario, airframe) -> list:
    """The airframe's cameras the scenario names, with the scenario's camera-IMU offset applied."""
    known = {c.name: c for c in airframe.cameras}
    for name in scenario.cameras:
        if name not in known:
            raise SflyError(f"scenario cameras: airframe {airframe.name} has no camera '{name}' "
                            f"(has: {', '.join(known) or 'none'})")
    specs = [known[n] for n in scenario.cameras]
    if scenario.camera_time_offset_s is not None:
        specs = [dataclasses.replace(c, time_offset_s=float(scenario.camera_time_offset_s)) for c in specs]
    return specs


def gcs_url_for(base_url: str | None, index: int) -> str | None:
    """PX4 numbering: all instances send to the same GCS port; sysid = index + 1."""
    if base_url in (None, "", "none"):
        return None
    return base_url


def vehicle_home(scenario: Scenario, index: int) -> tuple[tuple[float, float, float], Origin]:
    """Vehicle `index`'s pad offset (NED from the scenario's origin) and its home."""
    sc = scenario
    offset = (0.0, sc.spacing_m * index, 0.0)
    o = sc.origin
    lat, lon, alt = geodesy.ned_to_geodetic(offset, o.lat_deg, o.lon_deg, o.alt_amsl_m)
    return offset, Origin(lat, lon, o.alt_amsl_m)


def build_fcu(scenario: Scenario, airframe, index: int, sim_ep: MavEndpoint, *, gcs_url: str | None,
              state_root: Path | None, tlog, clock, on_pilot_message=None) -> tuple[Fcu, ScriptedPilot]:
    """Vehicle `index`'s FCU on `sim_ep` (its HIL link), with its GCS link (`gcs_url` as
    gcs_url_for gives it) and the scripted pilot that flies the scenario's plan on an internal
    link. `tlog(name)` opens a tlog (or None)."""
    sc = scenario
    sysid = index + 1
    _, home = vehicle_home(sc, index)
    links = []
    url = gcs_url_for(gcs_url, index)
    if url is not None:
        links.append(MavEndpoint(open_link(url), sysid=sysid, compid=1, tlog=tlog("gcs.tlog"), clock_us=clock))
    pilot_end, fcu_api_end = memory_pair(f"api{sysid}")
    state_dir = None if state_root is None else Path(state_root) / f"vehicle{sysid}"
    fcu = Fcu(airframe, FcuConfig(sysid=sysid, home=home, state_dir=state_dir), sim_ep, links)
    for name, value in sc.params.items():
        try:
            fcu.params.set(name, value, persist=False)
        except SflyError as exc:
            raise SflyError(f"scenario params: {exc}") from None
    fcu.add_link(MavEndpoint(fcu_api_end, sysid=sysid, compid=1, tlog=tlog("api.tlog"), clock_us=clock),
                 ONBOARD_RATES_HZ, internal=True, at_exchanges=True)
    pilot_ep = MavEndpoint(pilot_end, sysid=255, compid=190)      # a GCS's usual ids
    pilot = ScriptedPilot(pilot_ep, sysid, sc.plan, home.alt_amsl_m, on_message=on_pilot_message)
    return fcu, pilot


class Simulation:
    """`remote_autopilot`: the vehicles' FCUs run in other processes; each vehicle's HIL link
    listens on TCP at that host (hil_url gives the URL) and every exchange waits for its answer."""

    def __init__(self, scenario: Scenario, *, gcs_url: str | None = "udpout:127.0.0.1:14550",
                 out_dir: Path | None = None, speed: float | None = None, state_root: Path | None = None,
                 world: World | None = None, remote_autopilot: str | None = None):
        self.scenario = scenario
        self.remote_autopilot = remote_autopilot
        self.autopilot_gone = False          # remote: an FCU closed its link (the run is over)
        self.out_dir = out_dir
        self.airframe = airframes.load(scenario.airframe, scenario.jsbsim_model)
        self.speed = speed if speed is not None else (1.0 if gcs_url not in (None, "", "none") else 0.0)
        self.gcs_url = gcs_url
        self.state_root = state_root                 # vehicles' parameters and keys; None = nothing kept
        self._epoch_us = int(time.time() * 1e6)     # tlog stamps: run start + simulation time
        self.wall_s = 0.0
        self.t_us = 0
        # the kernels compiled (or loaded) before the run folder appears: a folder with files in it
        # is a run under way, not one still starting up
        from tools.warm import warm_up_loop
        warm_up_loop()
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
        from bridge.worldgen import scenario_world
        # `world`: the scenario's world built already (by a caller that planned on it)
        self.world = world if world is not None else scenario_world(scenario.world, scenario.seed,
                                                                    scenario.world_margin_m)
        self.camera_specs = scenario_cameras(scenario, self.airframe) if self.world is not None else []
        self.renderer = None
        if self.camera_specs:
            from bridge.camera import HeightFieldRenderer
            self.renderer = HeightFieldRenderer(self.world)
        self.recording = RunRecording(out_dir / "run.rrd") if out_dir is not None else None
        self.vehicles = [self._build_vehicle(i) for i in range(scenario.vehicles)]

    def clock_us(self) -> int:
        """tlog stamps: the run's start wall time plus simulation time."""
        return self._epoch_us + self.t_us

    def vehicle_folder(self, sysid: int) -> Path:
        """The run folder itself for one vehicle; `vehicleN/` inside it for several."""
        assert self.out_dir is not None
        folder = self.out_dir if self.scenario.vehicles == 1 else self.out_dir / f"vehicle{sysid}"
        folder.mkdir(parents=True, exist_ok=True)
        return folder

    def _build_vehicle(self, i: int) -> Vehicle:
        sc = self.scenario
        sysid = i + 1
        offset, home = vehicle_home(sc, i)
        fdm = FlightDynamics(self.airframe, lat0_deg=home.lat_deg, lon0_deg=home.lon_deg, alt0_amsl_m=home.alt_amsl_m,
                             dt_s=1.0 / sc.physics_rate_hz)
        clock = lambda: self._epoch_us + self.t_us
        tlogs = []

        def tlog(name: str):
            if self.out_dir is None:
                return None
            w = TlogWriter(self.vehicle_folder(sysid) / name)
            tlogs.append(w)
            return w

        if self.remote_autopilot:
            sim_end, fcu_end = open_link(f"tcpin:{self.remote_autopilot}:0"), None
        else:
            sim_end, fcu_end = memory_pair(f"hil{sysid}")
        bridge_ep = MavEndpoint(sim_end, sysid=sysid, compid=51, tlog=tlog("hil.tlog"), clock_us=clock)
        bridge = HilBridge(self.airframe, fdm, bridge_ep,
                           BridgeConfig(hil_rate_hz=sc.hil_rate_hz, physics_rate_hz=sc.physics_rate_hz,
                                        sensors=sc.sensors, sysid=sysid),
                           seed=sc.seed * 1000 + sysid)
        bridge.schedule_failures([(f.t_s, f.motor, FailureStep.TYPES[f.type]) for f in sc.failures])
        rig = queue = None
        if self.world is not None:
            bridge.world, bridge.world_offset_ned_m = self.world, offset[:2]
        if self.renderer is not None:
            rig, queue = self._cameras(sysid, offset)
            bridge.cameras = rig
        record = VehicleRecord(sysid, len(self.airframe.rotors), recording=self.recording, offset_ned_m=offset,
                               folder=self.vehicle_folder(sysid) if self.out_dir is not None else None)
        fcu = pilot = None
        if fcu_end is not None:
            fcu, pilot = build_fcu(sc, self.airframe, i, MavEndpoint(fcu_end, sysid=sysid, compid=1),
                                   gcs_url=self.gcs_url, state_root=self.state_root, tlog=tlog, clock=clock,
                                   on_pilot_message=lambda m, r=record: self._on_pilot_message(r, m))
        return Vehicle(i, sysid, home, offset, bridge, fcu, pilot, record, tlogs, rig, queue)

    def _cameras(self, sysid: int, offset):
        """The vehicle's camera rig: frames to the companion's in-process queue and to run.rrd."""
        from bridge.camera_rig import CameraRig
        from companion.camera import CameraFrame, FrameQueue
        sc = self.scenario
        rig = CameraRig(self.camera_specs, self.renderer, seed=sc.seed * 1000 + sysid + 500,
                        noise=sc.sensors.noise, world_offset_ned_m=offset[:2])
        queue = FrameQueue()
        rig.add_sink(lambda f: queue.put(CameraFrame(f.t_ns, f.camera, f.image)))
        if self.recording is not None:
            entity = f"world/vehicle{sysid}"
            for spec in self.camera_specs:
                self.recording.add_camera(entity, spec)
            rig.add_sink(lambda f: self.recording.frame(entity, f.camera, f.t_ns, f.image))
        return rig, queue

    def _on_pilot_message(self, record: VehicleRecord, msg) -> None:
        if msg.get_type() == "POSITION_TARGET_LOCAL_NED":
            record.add_setpoint(msg.time_boot_ms * 1e-3, (msg.x, msg.y, msg.z))

    # ------------------------------------------------------------------ run
    def run(self, duration_s: float | None, should_stop=lambda: False) -> None:
        sc = self.scenario
        end_us = None if duration_s is None else int(round(duration_s * 1e6))
        us_per_exchange = 1_000_000 // sc.hil_rate_hz
        truth_every = max(1, sc.hil_rate_hz // TRUTH_RATE_HZ)
        motor_every = max(1, sc.hil_rate_hz // MOTOR_LOG_RATE_HZ)
        t0 = time.monotonic()
        n = 0
        while (end_us is None or self.t_us < end_us) and not should_stop():
            for v in self.vehicles:
                v.bridge.send_sensors()
            for v in self.vehicles:
                if v.fcu is not None:
                    v.fcu.spin()
            for v in self.vehicles:
                if v.fcu is None:
                    if not self._await_autopilot(v):
                        self.autopilot_gone = True
                        break
                elif not v.bridge.collect():
                    raise BridgeError(f"vehicle {v.sysid}: autopilot did not answer HIL_SENSOR at "
                                      f"t = {self.t_us * 1e-6:.3f} s")
            if self.autopilot_gone:
                break
            k = self.t_us // us_per_exchange            # (the exchange's number: run() may be called per exchange)
            if k % truth_every == 0:
                for v in self.vehicles:
                    st = v.bridge.state
                    v.record.add_truth(self.t_us * 1e-6, st.p_ned_m, st.q_wxyz)
            if k % motor_every == 0:
                for v in self.vehicles:
                    v.record.add_motors(self.t_us * 1e-6, v.bridge.controls)
            for v in self.vehicles:
                v.bridge.advance()
                if v.pilot is not None:
                    v.pilot.spin()
            n += 1
            self.t_us += us_per_exchange
            if self.speed > 0:
                delay = t0 + self.t_us * 1e-6 / self.speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        self.wall_s = time.monotonic() - t0

    def _await_autopilot(self, v: Vehicle) -> bool:
        """Remote: wait for this exchange's answer; False once the FCU has closed its link."""
        ep = v.bridge.ep
        while not v.bridge.collect():
            if ep.link.peer_left:
                log.info("vehicle %d: the autopilot closed the HIL link at t = %.3f s", v.sysid, self.t_us * 1e-6)
                return False
            ep.wait(0.05)
        return True

    def hil_url(self, v: Vehicle) -> str:
        """Remote: the URL the vehicle's FCU connects to."""
        return f"tcp:{self.remote_autopilot}:{v.bridge.ep.link.local_address[1]}"

    # ------------------------------------------------------------------ results
    def finish(self, extra: dict | None = None, *, complete: bool = True, command: str = "sim") -> dict:
        """Close the run: tlogs, groundtruth.tum, flight.png, run.rrd, config.json (with `extra`,
        e.g. a companion's results, beside the summary) and, last, manifest.json (`complete`;
        a caller that writes more to the folder passes False and writes the manifest itself)."""
        summary = self.summary()
        for v in self.vehicles:
            for w in v.tlogs:
                w.close()
        for v in self.vehicles:
            try:
                v.record.close()
            except Exception as exc:      # a recording failure must not lose the rest of the run folder
                log.error("vehicle %d: could not close its records: %s", v.sysid, exc)
        if self.out_dir is not None:
            for v in self.vehicles:
                self._plot(v)
            try:
                self.recording.close()
            except Exception as exc:
                log.error("could not write the Rerun recording: %s", exc)
            write_effective(self.scenario, {
                "airframe": dataclasses.asdict(self.airframe) | {"folder": str(self.airframe.folder)},
                "gcs_url": self.gcs_url, "speed": self.speed, "summary": summary,
                "parameters": {f"vehicle{v.sysid}": v.fcu.params.as_dict() for v in self.vehicles if v.fcu is not None},
            } | (extra or {}), self.out_dir / "config.json")
            if complete:
                write_manifest(self.out_dir, command=command)
        return summary

    def _plot(self, v: Vehicle) -> None:
        """flight.png: motor commands, setpoints against truth, attitude (paper Fig. 12)."""
        from autopilot.mixer import opposite_rotor
        from tools.plots import plot_flight
        names = {0: "ok", 1: "off", 2: "stuck"}
        events = [(t, f"motor {m or 'all'} {names.get(k, k)}") for t, m, k in v.bridge.failure_events]
        emphasise = None
        if v.fcu is not None and v.fcu.detected_rotor is not None:
            i = v.fcu.detected_rotor
            events.append((v.fcu.rotor_failure_t_us * 1e-6, f"motor {i + 1} detected"))
            emphasise = {i + 1: "grey", opposite_rotor(self.airframe, i) + 1: "red"}
        try:
            plot_flight(v.record, self.vehicle_folder(v.sysid) / "flight.png", events=events,
                        title=f"vehicle {v.sysid}", emphasise=emphasise)
        except Exception as exc:      # a plotting failure must not lose the rest of the run folder
            log.error("could not plot vehicle %d: %s", v.sysid, exc)

    def summary(self) -> dict:
        out = {"sim_time_s": self.t_us * 1e-6, "wall_time_s": self.wall_s,
               "real_time_factor": (self.t_us * 1e-6 / self.wall_s) if self.wall_s > 0 else math.inf,
               "vehicles": []}
        for v in self.vehicles:
            r = v.record
            s = {"sysid": v.sysid, "max_altitude_m": r.max_altitude_m if r.samples else 0.0,
                 "final_altitude_m": r.final_altitude_m if r.samples else 0.0, "armed_at_end": v.bridge.armed,
                 "hover": r.hover.result(),
                 "commands": [(round(t, 2), c, r) for t, c, r in v.pilot.results] if v.pilot is not None else [],
                 "failures_injected": v.bridge.failure_events,
                 "rotor_failure_detected": None if v.fcu is None or v.fcu.detected_rotor is None else {
                     "motor": v.fcu.detected_rotor + 1, "t_s": v.fcu.rotor_failure_t_us * 1e-6},
                 "hil_link": v.bridge.ep.stats(), "collisions": v.bridge.collisions}
            if v.cameras is not None:
                s["camera_frames"] = dict(v.cameras.frames)
                s["render_wall_s"] = round(v.cameras.render_s, 3)
            out["vehicles"].append(s)
        return out


def hover_stats(truth: np.ndarray, setpoints: list) -> dict | None:
    """RMS position error while holding a constant setpoint for at least 5 s (after 3 s to settle)."""
    if not len(setpoints) or not len(truth):
        return None
    sp = np.array(setpoints)
    # longest run of an unchanged setpoint
    same = np.all(np.abs(np.diff(sp[:, 1:4], axis=0)) < 1e-6, axis=1)
    best, run_start = (0, 0, 0), 0
    for i, s in enumerate(same):
        if not s:
            run_start = i + 1
        elif i + 1 - run_start > best[0]:
            best = (i + 1 - run_start, run_start, i + 1)
    _, a, b = best
    t0, t1 = sp[a, 0] + 3.0, sp[b, 0]
    if t1 - t0 < 5.0:
        return None
    target = sp[a, 1:4]
    sel = (truth[:, 0] >= t0) & (truth[:, 0] <= t1)
    err = truth[sel, 1:4] - target
    return {"from_s": round(float(t0), 2), "to_s": round(float(t1), 2),
            "target_ned_m": [round(float(x), 3) for x in target],
            "rms_horizontal_m": float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1)))),
            "rms_vertical_m": float(np.sqrt(np.mean(err[:, 2] ** 2)))}
