"""The emulated AscTec flight control unit: LLP (1 kHz attitude fusion, attitude and rate
control, mixer) driven by HIL_SENSOR over the simulator link, and HLP (commander,
position hold, micro-services, telemetry) on the vehicle links.

Time comes from HIL_SENSOR.time_usec only: the FCU never reads the wall clock for
control. Each HIL_SENSOR advances the LLP by as many 1 kHz ticks as its time step
holds (four at PX4's 250 Hz exchange, one at 1 kHz), and is answered by one
HIL_ACTUATOR_CONTROLS stamped with the same time, flagged lockstep. Protocol
timeouts towards ground stations (which live on the wall clock) are the services'.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import development as mavlink

from airframes.spec import Airframe
from autopilot import llp_kernels as LK
from autopilot.attitude import AttitudeController
from autopilot.attitude_estimator import AttitudeEstimator
from autopilot.battery import BatteryModel
from autopilot.commander import Commander, NavInputs
from autopilot.commands import CommandService
from autopilot.mixer import Mixer
from autopilot.modes import ALL_MODES, FlightMode
from autopilot.failure_detector import DetectorConfig, RotorFailureDetector
from autopilot.mission import MISSION, MissionService, MissionStore
from autopilot.mission_runner import MissionRunner
from autopilot.offboard import OffboardRejected
from autopilot.param_service import ParamService
from autopilot.params import (DEFINITIONS, PARAM_GROUP, STREAM_RATE_MESSAGES, ParamStore,
                              attitude_estimator_gains_from_params, attitude_gains_from_params,
                              commander_config_from_params, position_gains_from_params, stream_rates_from_params,
                              with_defaults)
from autopilot.position import PositionController
from autopilot.position_estimator import PositionEstimator
from autopilot.signing_service import SigningService
from autopilot.telemetry import DEFAULT_RATES_HZ, LinkStreams
from autopilot.vision_input import ExternalVision
from common import geodesy
from common.config import Origin
from common.frames import FrameChange
from common.mavlink_extra import MAVLINK_MSG_ID_PROTOCOL_VERSION, MAVLink_protocol_version_message
from common.mavlink_io import MavEndpoint
from common.rotations import quat_to_euler, rotate_inv_f
from common.signing import KeyStore

_HIL_ACTUATOR_CONTROLS = mavlink.MAVLink_hil_actuator_controls_message
_ZERO_CONTROLS = [0.0] * 16                           # HIL_ACTUATOR_CONTROLS.controls beyond the rotors
log = logging.getLogger(__name__)

# HIL_SENSOR.fields_updated bits (PX4 simulator_mavlink)
ACCEL_BITS, GYRO_BITS, MAG_BITS = 0x7, 0x38, 0x1C0
BARO_BITS = 0x200 | 0x800 | 0x1000
MOCAP_MAX_AGE_S = 0.3
BARO_AIDED_AGE_S = 0.5               # an external position this fresh: learn the baro's offset, else fuse it
BARO_OFFSET_TAU_S = 10.0
SIM_GREET_EVERY_S = 1.0             # the greeting repeats (wall clock, booting only) until the first HIL_SENSOR
SENSOR_MAX_AGE_S = 1.0
VERSION = (0, 3, 0)                  # flight_sw_version: major.minor.patch, release

S = mavlink   # sensor bit names are long
SENSORS_BASE = (S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | S.MAV_SYS_STATUS_SENSOR_3D_MAG
                | S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | S.MAV_SYS_STATUS_AHRS | S.MAV_SYS_STATUS_SENSOR_BATTERY
                | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                | S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
                | S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                | S.MAV_SYS_STATUS_PREARM_CHECK)

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)


@dataclass(frozen=True)
class FcuConfig:
    sysid: int = 1
    compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    llp_rate_hz: int = 1000          # paper: LLP attitude loop at 1 kHz
    hlp_rate_hz: int = 250           # position control and commander
    home: Origin = field(default_factory=Origin)   # geodetic point of local NED (0, 0, 0)
    sim_timeout_s: float = 1.0       # report a silent simulator after this much wall time
    state_dir: Path | None = None    # this vehicle's persistent state (parameters, signing key); None = none kept


class ImuMean:
    """Running sums of the IMU readings, so that every link can report the mean since its own
    previous report in O(1): the difference of the sums now and at that report. Integer time."""

    def __init__(self):
        self._n = 0
        self._t = 0                      # sum of the sample times, us
        self._s = [0.0] * 6              # sums of gyro x y z, accel x y z
        self._marks: dict[int, tuple[int, int, list[float]]] = {}

    def add(self, t_us: int, gyro, accel) -> None:
        self._n += 1
        self._t += int(t_us)
        s = self._s
        for i in range(3):
            s[i] += gyro[i]
            s[3 + i] += accel[i]

    def since(self, key: int, t_us: int, gyro, accel) -> tuple[int, tuple, tuple]:
        """(mean time, mean gyro, mean accel) since the last call with `key`; the given reading
        (at t_us) when nothing has arrived since."""
        n0, t0, s0 = self._marks.get(key, (0, 0, [0.0] * 6))
        self._marks[key] = (self._n, self._t, list(self._s))
        n = self._n - n0
        if n <= 0:
            return t_us, tuple(gyro), tuple(accel)
        m = [(a - b) / n for a, b in zip(self._s, s0)]
        return (self._t - t0) // n, tuple(m[:3]), tuple(m[3:])


class Fcu:
    def __init__(self, airframe: Airframe, cfg: FcuConfig, sim: MavEndpoint, links: list[MavEndpoint]):
        if cfg.llp_rate_hz % cfg.hlp_rate_hz:
            raise ValueError(f"hlp_rate_hz {cfg.hlp_rate_hz} must divide llp_rate_hz {cfg.llp_rate_hz}")
        self.airframe = airframe
        self.cfg = cfg
        self.sim = sim
        params_path = None if cfg.state_dir is None else Path(cfg.state_dir) / "params.json"
        self.params = p = ParamStore(with_defaults(DEFINITIONS, MAV_SYS_ID=cfg.sysid), params_path)
        self.att_est = AttitudeEstimator(attitude_estimator_gains_from_params(p))
        self.pos_est = PositionEstimator(p.get("EKF2_ACC_NOISE"), p.get("EKF2_ACC_B_NOISE"))
        # the companion's VIO (ODOMETRY); its frame changes move ours (reframe)
        self.vision = ExternalVision(p, self.pos_est, self.att_est, on_frame_change=self.reframe)
        self.frame = FrameChange()      # the local frame's change since home's NED (geodetic <-> local)
        self.att_ctl = AttitudeController((airframe.ixx_kgm2, airframe.iyy_kgm2, airframe.izz_kgm2),
                                          attitude_gains_from_params(p))
        self.pos_ctl = PositionController(airframe.mass_kg, airframe.thrust_max_total_n, position_gains_from_params(p))
        self.mixer = Mixer(airframe)
        self.fault = RotorFailureDetector(airframe, DetectorConfig(loss_fraction=p.get("FD_MOT_THR")))
        LK.warm_up(self.att_est, self.pos_est, self.att_ctl, self.mixer, self.fault)   # compiled now, not in a tick
        self.rotor_failure_t_us: int | None = None       # when the detector declared the failure
        self.detected_rotor: int | None = None           # 0-based, until restart
        self.commander = Commander(commander_config_from_params(p), mission_runner_factory=self._mission_runner,
                                   rtl_runner_factory=self._rtl_runner)
        self.battery = BatteryModel(airframe.battery)
        self.mission_store = MissionStore(on_change=self._on_mission_change, on_current=self._on_mission_current)
        self.missions = MissionService(self.mission_store, cfg.sysid, cfg.compid, broadcast=self.broadcast)
        self.commands = CommandService(self)
        self.services: list = [self.commands, ParamService(p, cfg.sysid, cfg.compid, broadcast=self.broadcast),
                               self.missions]
        self.signing = None
        if cfg.state_dir is not None:       # keys live beside the parameters: <root>/vehicle<N>/signing.key
            self.signing = SigningService(KeyStore(Path(cfg.state_dir).parent), sysid=cfg.sysid, compid=cfg.compid)
            self.services.insert(0, self.signing)
        self.links: list[MavEndpoint] = []
        self.gates: dict = {}             # id(endpoint) -> common.lockstep.FcuGate, the lockstep links
        self._exchange_only: set[int] = set()
        self.streams: list[LinkStreams] = []
        self._gcs_streams: list[LinkStreams] = []
        for ep in links:
            self.add_link(ep)
        p.on_change(self._on_param)
        self.t_us = -1                   # time of the last HIL_SENSOR
        self._tick_us = 1_000_000 // cfg.llp_rate_hz
        self._hlp_every_ticks = cfg.llp_rate_hz // cfg.hlp_rate_hz
        self._tick = 0
        self._gyro = (0.0, 0.0, 0.0)
        self._accel = (0.0, 0.0, -9.80665)
        self._imu_mean = ImuMean()       # HIGHRES_IMU: the mean of the readings since the last one on a link
        self._baro_offset_m: float | None = None   # baro altitude of local z = 0, learnt while aided
        self._mag = None
        self._baro = (0.0, 0.0, 0.0)
        self._seen_us = {"imu": -10**12, "mag": -10**12, "baro": -10**12, "gps": -10**12, "mocap": -10**12,
                        "vision": -10**12}
        self._gps_utc_us = 0             # UTC at the last HIL_GPS (for SYSTEM_TIME), 0 = unknown
        self._q_sp = (1.0, 0.0, 0.0, 0.0)
        self._rate_sp_override = None
        self._thrust_n = 0.0
        self.motor_cmd = np.zeros(len(airframe.rotors))     # normalised, the LLP's last
        self._thrusts = np.zeros(len(airframe.rotors))      # N, the allocation's
        self._last_sim_wall = time.monotonic()
        self._sim_silent_reported = False
        self._greeted_sim_wall = -math.inf          # when the simulator was last greeted (wall clock)
        self.hil_sensor_count = 0
        self.armed_sent = False          # the armed flag of the last HIL_ACTUATOR_CONTROLS (what the bridge saw)
        self.hil_repeats = 0             # HIL_SENSORs the bridge sent again (a slow answer): answered, not ticked
        self.handler_errors = 0

    # ------------------------------------------------------------------ wiring
    def add_link(self, ep: MavEndpoint, rates_hz: dict[str, float] | None = None, *, internal: bool = False,
                 lockstep: bool = False, at_exchanges: bool = False, name: str = "companion") -> None:
        """A vehicle link; without `rates_hz` it is a GCS link, streaming at the SR_* parameters' rates.
        External links sign and verify with the vehicle's key when it has one; an `internal` link
        (in-process, a secure channel by construction) does not. A `lockstep` link is a companion's
        in another process, kept in step with the HIL exchanges (common.lockstep). An `at_exchanges`
        link (the scripted pilot's) is handled only at HIL exchanges, as in one process, so an FCU in
        a process of its own handles it at the same exchanges."""
        self.links.append(ep)
        if at_exchanges:
            self._exchange_only.add(id(ep))
        if lockstep:
            from common.lockstep import FcuGate
            self.gates[id(ep)] = FcuGate(ep, name=f"vehicle {self.cfg.sysid}: {name}")
        if self.signing is not None and not internal:
            self.signing.attach(ep, link_id=len(self.links) - 1)
        streams = LinkStreams(ep, self._builders(), rates_hz or DEFAULT_RATES_HZ | stream_rates_from_params(self.params))
        self.streams.append(streams)
        if rates_hz is None:
            self._gcs_streams.append(streams)

    def _on_param(self, name: str, value) -> None:
        """A parameter changed: rebuild the settings of the part it belongs to."""
        group = PARAM_GROUP.get(name)
        p = self.params
        if group == "attitude":
            self.att_ctl.g = attitude_gains_from_params(p)
        elif group == "attitude_estimator":
            self.att_est.g = attitude_estimator_gains_from_params(p)
        elif group == "position":
            self.pos_ctl.g = position_gains_from_params(p)
            self.pos_ctl.thrust_limit_fraction = self.pos_ctl.g.thrust_max_fraction
        elif group == "commander":
            self.commander.cfg = commander_config_from_params(p, self.commander.cfg)
        elif group == "stream_rate":
            for s in self._gcs_streams:
                s.set_default_rate(STREAM_RATE_MESSAGES[name], float(value))
        log.info("vehicle %d: %s = %s", self.cfg.sysid, name, value)

    def add_service(self, service) -> None:
        self.services.append(service)

    def streams_for(self, ep: MavEndpoint) -> LinkStreams:
        return self.streams[self.links.index(ep)]

    def broadcast(self, build) -> None:
        """Send a message built per link (`build(mav) -> msg`) on every vehicle link."""
        for ep in self.links:
            ep.send(build(ep.mav))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        data = text.encode()[:50]
        self.broadcast(lambda mav: mav.statustext_encode(severity, data))

    # ------------------------------------------------------------------ I/O
    def spin(self) -> int:
        """Handle everything that has arrived on every link; returns HIL_SENSOR messages handled."""
        if self.hil_sensor_count == 0 and time.monotonic() - self._greeted_sim_wall >= SIM_GREET_EVERY_S:
            self._greet_sim()       # again until the simulator answers: a UDP greeting sent before it listened is lost
        handled = 0
        gates = self.gates
        for gate in gates.values():      # a companion's link: this spin's messages go out in one send
            gate.ep.link.cork()
        for msg in self.sim.receive():
            kind = msg.get_type()
            if kind == "HIL_SENSOR":
                if msg.time_usec == self.t_us:        # sent again while we were slow: answer again, no tick
                    self.hil_repeats += 1
                    self._send_controls()
                    continue
                self._on_hil_sensor(msg)
                handled += 1
            elif kind == "ODOMETRY":
                self._on_odometry(msg)
            elif kind == "HIL_GPS":
                self._on_gps(msg)
        if handled:
            self._last_sim_wall = time.monotonic()
            if self._sim_silent_reported:
                log.warning("simulator on %s answering again", self.sim.link.url)
                self._sim_silent_reported = False
        for ep in self.links:
            gate = gates.get(id(ep)) if gates else None
            if gate is None:
                if not handled and id(ep) in self._exchange_only:
                    continue
                msgs = ep.receive()
            elif handled:
                msgs = gate.due(self.t_us)        # what the companion sent for this exchange
            else:
                gate.buffer()                     # not between exchanges: it waits for the next one
                continue
            for msg in msgs:
                try:
                    self._on_vehicle_message(ep, msg)
                except Exception:       # a malformed or unexpected message must not stop the vehicle
                    self.handler_errors += 1
                    log.exception("vehicle %d: handling %s failed", self.cfg.sysid, msg.get_type())
        for service in self.services:   # also while the simulator is absent: a GCS may still list parameters
            service.service(self.t_us)
        if handled and gates and any(g.sent_since_tick for g in gates.values()):
            for gate in gates.values():          # the companion runs at this exchange (common.lockstep)
                gate.tick(self.t_us)
        for gate in gates.values():
            gate.ep.link.uncork()
        return handled

    def check_sim_alive(self) -> bool:
        """Multi-process mode: report once when the simulator has gone quiet."""
        silent_s = time.monotonic() - self._last_sim_wall
        if silent_s > self.cfg.sim_timeout_s and not self._sim_silent_reported:
            log.error("simulator not answering on %s: no HIL_SENSOR for %.1f s", self.sim.link.url, silent_s)
            self._sim_silent_reported = True
        return not self._sim_silent_reported

    def _greet_sim(self) -> None:
        """As PX4 does on connecting: one HEARTBEAT and a request for ground truth at 200 Hz."""
        m = self.sim.mav
        self.sim.send(m.heartbeat_encode(mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
                                         mavlink.MAV_STATE_BOOT))
        self.sim.send(m.command_long_encode(0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 5000, 0, 0, 0, 0, 0))
        self._greeted_sim_wall = time.monotonic()

    # ------------------------------------------------------------------ LLP
    def _on_hil_sensor(self, msg) -> None:
        self.hil_sensor_count += 1
        bits = msg.fields_updated
        t = msg.time_usec
        if bits & GYRO_BITS:
            self._gyro = (msg.xgyro, msg.ygyro, msg.zgyro)
            self._seen_us["imu"] = t
        if bits & ACCEL_BITS:
            self._accel = (msg.xacc, msg.yacc, msg.zacc)
        if bits & GYRO_BITS and bits & ACCEL_BITS:
            self._imu_mean.add(t, self._gyro, self._accel)
        if bits & MAG_BITS == MAG_BITS:
            self._mag = (msg.xmag, msg.ymag, msg.zmag)
            self.att_est.set_magnetometer(self._mag)
            self._seen_us["mag"] = t
        if bits & BARO_BITS == BARO_BITS:
            self._baro = (msg.abs_pressure, msg.pressure_alt, msg.temperature)
            self._seen_us["baro"] = t
            self._baro_height(msg.pressure_alt)
        n_ticks = 1 if self.t_us < 0 else max(1, (t - self.t_us) // self._tick_us)
        self.t_us = t
        dt = self._tick_us * 1e-6
        for _ in range(n_ticks):
            self._llp_tick(dt)
        self._send_controls()
        for s in self.streams:
            s.service(self.t_us)
        self._flush_events()

    def _baro_height(self, alt_m: float) -> None:
        """The barometer holds the height when nothing else does (PX4's EKF2 always has it): its
        altitude of the local origin is learnt while an external source aids the position (a
        low-pass over BARO_OFFSET_TAU_S), and without that source the baro height is fused (not as
        aiding: the dead-reckoning clock runs on), so that the vertical estimate stays bounded and a
        failsafe landing is detected."""
        pe = self.pos_est
        if not pe.valid:
            return
        if pe.age_s < BARO_AIDED_AGE_S:
            off = alt_m + pe.p_ned_m[2]              # the baro's altitude of local z = 0
            if self._baro_offset_m is None:
                self._baro_offset_m = off
            else:
                self._baro_offset_m += (off - self._baro_offset_m) / (BARO_OFFSET_TAU_S * self.airframe.sensors.baro.rate_hz)
        elif self._baro_offset_m is not None:
            pe.update_height(self._baro_offset_m - alt_m, self.params.get("EKF2_BARO_NOISE"))

    def _llp_tick(self, dt: float) -> None:
        """One 1 kHz tick: attitude and position estimation, the HLP every few ticks, and in
        flight the rotor-failure detector, the attitude and rate loops and the allocation. The
        arithmetic is two compiled calls (autopilot/llp_kernels.py) on the parts' own arrays."""
        self._tick += 1
        est = self.att_est
        est.initialise_if_needed(self._accel)
        g, a = self._gyro, self._accel
        LK.llp_estimate(est.s, est.gv, self.pos_est.s, self.pos_est.hist, g[0], g[1], g[2], a[0], a[1], a[2], dt)
        if self._tick % self._hlp_every_ticks == 0:
            self._hlp_step(dt * self._hlp_every_ticks)
        cmd = self.motor_cmd
        c = self.commander
        if not c.armed:
            self.att_ctl.reset()
            cmd[:] = 0.0
            return
        if c.landed:
            # armed on the ground: motors at idle, no integration
            self.att_ctl.reset()
            cmd[:] = math.sqrt(self.mixer.f_min_n / self.mixer.f_max_n)
            self._thrust_n = self.mixer.f_min_n * len(cmd)
            self.fault.reset()
            self.fault.prime(cmd)
            return
        fd, ac, mx = self.fault, self.att_ctl, self.mixer
        o = self._rate_sp_override
        override = o is not None
        o0, o1, o2 = o if override else (0.0, 0.0, 0.0)
        sw, sx, sy, sz = self._q_sp
        detect = bool(self.params.get("FD_MOT_EN"))
        while True:
            failed = LK.llp_control(est.s, a[2], detect, fd.s, fd.c, fd.B, fd.sig, fd.sig_n2, ac.s, ac.gv, mx.rp,
                                    mx.v, mx.f_max_n, override, o0, o1, o2, sw, sx, sy, sz, self._thrust_n, dt, cmd,
                                    self._thrusts)
            if failed < 0:
                return
            self._on_rotor_failure(int(failed))      # the allocation for it, then this tick's commands
            detect = False

    def _hlp_step(self, dt: float) -> None:
        nav = self.nav_inputs()
        c = self.commander
        c.update(nav, dt)
        for seq in c.reached:
            self.missions.item_reached(seq)
        c.reached.clear()
        in_mission = c.mode is FlightMode.MISSION
        if in_mission and c.runner is not None:
            self.missions.current_changed(c.runner.current)
        self.missions.set_execution(in_mission and c.armed, c.mission_finished if in_mission else None)
        self.battery.update(self._thrust_n if c.armed else 0.0, dt)
        self._rate_sp_override = None
        if c.armed and not c.landed and c.attitude_target is not None:
            at = c.attitude_target
            self._thrust_n = at.thrust_fraction * self.airframe.thrust_max_total_n
            if at.q_wxyz is not None:
                self._q_sp = at.q_wxyz
            else:
                self._rate_sp_override = at.rates_frd_rps
            self.pos_ctl.reset()
        elif c.armed and not c.landed and c.setpoint is not None:
            self._q_sp, self._thrust_n = self.pos_ctl.update(c.setpoint, self.pos_est.p_ned_m, self.pos_est.v_ned_mps,
                                                             dt, nav.yaw_rad)
        else:
            self.pos_ctl.reset()
            self._q_sp = self.att_est.q

    def _on_rotor_failure(self, index0: int) -> None:
        """The LLP found a rotor gone: the pre-computed allocation for it, and a smaller envelope."""
        self.rotor_failure_t_us = self.t_us
        self.detected_rotor = index0
        engaged = bool(self.params.get("CA_FAILURE_MODE"))
        if engaged:
            self.mixer.set_failed_rotor(index0)
            envelope = self.mixer.max_thrust_n / self.airframe.thrust_max_total_n
            self.pos_ctl.thrust_limit_fraction = min(self.pos_ctl.g.thrust_max_fraction, 0.95 * envelope)
        text = f"Motor {index0 + 1} failure detected" + (": redundancy control" if engaged else "")
        log.warning("vehicle %d: %s at t = %.3f s", self.cfg.sysid, text, self.t_us * 1e-6)
        self.statustext(text, mavlink.MAV_SEVERITY_CRITICAL)

    def nav_inputs(self) -> NavInputs:
        return NavInputs(
            p_ned_m=self.pos_est.p_ned_m,
            v_ned_mps=self.pos_est.v_ned_mps,
            yaw_rad=quat_to_euler(self.att_est.q)[2],
            thrust_fraction=self._thrust_n / self.airframe.thrust_max_total_n,
            hover_fraction=self.airframe.hover_thrust_fraction,
            estimator_ok=self.estimator_ok,
            battery_remaining=self.battery.remaining,
            sensors_ok=self._fresh("imu") and self._fresh("baro") and self._fresh("mag"),
            position_age_s=self.pos_est.age_s if self.pos_est.valid else 0.0,
        )

    def _fresh(self, sensor: str, max_age_s: float = SENSOR_MAX_AGE_S) -> bool:
        return self.t_us - self._seen_us[sensor] <= max_age_s * 1e6

    @property
    def estimator_ok(self) -> bool:
        return self.att_est.initialised and self.pos_est.valid and self.pos_est.age_s < MOCAP_MAX_AGE_S

    def _send_controls(self) -> None:
        controls = self.motor_cmd.tolist()            # (Python floats, the same values)
        controls += _ZERO_CONTROLS[len(controls):]
        armed = self.armed_sent = self.commander.armed
        mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.sim.send_args(_HIL_ACTUATOR_CONTROLS, self.t_us, controls, mode, 1)   # flags 1 = lockstep

    def set_cruise_speed(self, speed_mps: float) -> None:
        self.commander.cfg = dataclasses.replace(self.commander.cfg, cruise_speed_mps=speed_mps)

    # ------------------------------------------------------------------ missions
    def _runner_kwargs(self) -> dict:
        cfg = self.commander.cfg
        return dict(acceptance_radius_m=cfg.acceptance_radius_m, takeoff_alt_m=cfg.takeoff_alt_default_m,
                    cruise_speed_mps=cfg.cruise_speed_mps, rtl_alt_m=cfg.rtl_return_alt_m,
                    land_speed_mps=cfg.land_speed_mps)

    def _mission_runner(self, first_seq, nav):
        """The commander's mission factory: None when there is no mission to fly."""
        store = self.mission_store
        if store.count(MISSION) == 0:
            return None
        runner = MissionRunner(list(store.items(MISSION)), self.cfg.home, **self._runner_kwargs())
        runner.frame = self.frame
        runner.start(store.current if first_seq is None else first_seq, nav)
        return runner

    def _rtl_runner(self, nav):
        return MissionRunner.rtl(self.cfg.home, nav, frame=self.frame, **self._runner_kwargs())

    def reframe(self, change: FrameChange) -> None:
        """The local frame moved (an external-vision frame change, autopilot/vision_input.py: the
        companion's estimate re-based into the ground station's map): the position estimator has
        moved; the setpoints, the mission and the controller's NED memory move with it, and the
        geodetic conversions (GPS in, GLOBAL_POSITION_INT and HOME_POSITION out, mission items)
        go through the new frame, so global positions stay where they were."""
        self.frame = self.frame.then(change)
        self.commander.reframe(change)
        self.pos_ctl.reframe(change)
        log.info("local frame moved: heading %+.2f deg, offset (%.2f, %.2f, %.2f) m", math.degrees(change.yaw_rad),
                 *change.t_m)

    def _on_mission_current(self, seq: int) -> None:
        c = self.commander
        if c.mode is FlightMode.MISSION and c.runner is not None and c.armed:
            c.runner.start(seq, self.nav_inputs())

    def _on_mission_change(self, mission_type: int) -> None:
        c = self.commander
        if mission_type not in (MISSION, mavlink.MAV_MISSION_TYPE_ALL) or c.mode is not FlightMode.MISSION:
            return
        if not c.armed:
            return
        nav = self.nav_inputs()
        c.runner = self._mission_runner(None, nav)
        if c.runner is None:
            c.set_mode(FlightMode.HOLD, nav)

    # ------------------------------------------------------------------ external position
    def _on_odometry(self, msg) -> None:
        if msg.frame_id not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
            return
        if math.isnan(msg.x):
            return
        self.pos_est.update_position((msg.x, msg.y, msg.z), self.params.get("EKF2_EVP_NOISE"))
        self._seen_us["mocap"] = self.t_us
        if not math.isnan(msg.q[0]):
            self.att_est.set_external(tuple(msg.q))

    def _on_gps(self, msg) -> None:
        self._seen_us["gps"] = self.t_us
        self._gps_utc_us = msg.time_usec
        if msg.fix_type < 3 or self._fresh("mocap", MOCAP_MAX_AGE_S):
            return   # motion capture, when present, is the better position source
        h = self.cfg.home
        p = geodesy.geodetic_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, h.lat_deg, h.lon_deg, h.alt_amsl_m)
        self.pos_est.update_position(self.frame.point(p), max(0.3, msg.eph * 0.01))   # cm -> m

    # ------------------------------------------------------------------ HLP: vehicle messages
    def _on_vehicle_message(self, ep: MavEndpoint, msg) -> None:
        for service in self.services:
            if service.handle(ep, msg):
                return
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED" and self._for_me(msg):
            self._offboard(lambda: self.commander.offboard.on_position_target(msg, self.nav_inputs(), self.commander.t_s))
        elif kind == "SET_ATTITUDE_TARGET" and self._for_me(msg):
            self._offboard(lambda: self.commander.offboard.on_attitude_target(msg, self.commander.t_s))
        elif kind == "ODOMETRY" and msg.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_MOCAP:
            self._on_odometry(msg)
        elif self.vision.is_vision(msg):
            # external vision (the companion's VIO), when motion capture is not there to do better
            if not self._fresh("mocap", MOCAP_MAX_AGE_S) and self.vision.handle(msg, self.t_us):
                self._seen_us["vision"] = self.t_us
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:     # a request: answer with our time (ns) and echo theirs
                ep.send(ep.mav.timesync_encode(max(0, self.t_us) * 1000, msg.ts1))

    def _for_me(self, msg) -> bool:
        return msg.target_system in (0, self.cfg.sysid) and msg.target_component in (0, self.cfg.compid)

    def _offboard(self, apply) -> None:
        try:
            apply()
        except OffboardRejected as exc:
            if self.commander.offboard.rejected in (1, 10, 100, 1000):
                self.statustext(f"Offboard: {exc}", mavlink.MAV_SEVERITY_WARNING)
            log.info("vehicle %d: %s", self.cfg.sysid, exc)

    def _flush_events(self) -> None:
        events = self.commander.events
        for text in events:
            sev = mavlink.MAV_SEVERITY_WARNING if ("denied" in text or "lost" in text or "Auto-disarm" in text) \
                else mavlink.MAV_SEVERITY_INFO
            self.statustext(text, sev)
        events.clear()

    # ------------------------------------------------------------------ requested messages
    def send_requested(self, ep: MavEndpoint, msg_id: int, param2: float) -> bool:
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            ep.send(self._autopilot_version(ep))
        elif msg_id == MAVLINK_MSG_ID_PROTOCOL_VERSION:
            ep.send(MAVLink_protocol_version_message(200, 100, 200, [0] * 8, [0] * 8))
        elif msg_id == mavlink.MAVLINK_MSG_ID_AVAILABLE_MODES:
            index = 0 if math.isnan(param2) else int(param2)
            if index == 0:
                for i in range(1, len(ALL_MODES) + 1):
                    ep.send(self._available_mode(ep, i))
            elif 1 <= index <= len(ALL_MODES):
                ep.send(self._available_mode(ep, index))
            else:
                return False
        else:
            return self.streams_for(ep).send_once(msg_id)
        return True

    def _autopilot_version(self, ep):
        major, minor, patch = VERSION
        sw = (major << 24) | (minor << 16) | (patch << 8) | 255       # FIRMWARE_VERSION_TYPE_OFFICIAL
        caps = CAPABILITIES
        return ep.mav.autopilot_version_encode(caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                               0x5F1A0000 + self.cfg.sysid)

    def _available_mode(self, ep, index: int):
        mode = ALL_MODES[index - 1]
        return ep.mav.available_modes_encode(len(ALL_MODES), index, mode.standard_mode, mode.custom_mode, 0,
                                             mode.label.encode())

    # ------------------------------------------------------------------ telemetry builders
    def _builders(self) -> dict:
        return {
            "HEARTBEAT": self._heartbeat,
            "SYS_STATUS": self._sys_status,
            "SYSTEM_TIME": lambda ep: ep.mav.system_time_encode(self._gps_utc_us, self.time_boot_ms),
            "EXTENDED_SYS_STATE": lambda ep: ep.mav.extended_sys_state_encode(
                mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state()),
            "CURRENT_MODE": lambda ep: ep.mav.current_mode_encode(
                self.commander.mode.standard_mode, self.commander.mode.custom_mode, self.commander.mode.custom_mode),
            "AVAILABLE_MODES_MONITOR": lambda ep: ep.mav.available_modes_monitor_encode(1),
            "ATTITUDE": self._attitude,
            "ATTITUDE_QUATERNION": self._attitude_quaternion,
            "ATTITUDE_TARGET": self._attitude_target,
            "LOCAL_POSITION_NED": self._local_position,
            "ODOMETRY": self._odometry,
            "GLOBAL_POSITION_INT": self._global_position,
            "GPS_GLOBAL_ORIGIN": self._gps_global_origin,
            "HOME_POSITION": self._home_position,
            "VFR_HUD": self._vfr_hud,
            "HIGHRES_IMU": self._highres_imu,
            "BATTERY_STATUS": self._battery_status,
            "POSITION_TARGET_LOCAL_NED": self._position_target,
            "MISSION_CURRENT": lambda ep: self.missions.mission_current_message(ep.mav) if self.missions else None,
        }

    @property
    def time_boot_ms(self) -> int:
        return max(0, self.t_us) // 1000

    def _heartbeat(self, ep):
        c = self.commander
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if c.mode is not FlightMode.OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | (mavlink.MAV_MODE_FLAG_AUTO_ENABLED
                                                             if c.mode.value[0] == 4 else 0)
        else:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if c.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        return ep.mav.heartbeat_encode(mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_GENERIC, base,
                                       c.mode.custom_mode, state)

    def _landed_state(self) -> int:
        c = self.commander
        if not c.armed or c.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if c.mode is FlightMode.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if c._landing:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def sensor_bits(self) -> tuple[int, int, int]:
        """SYS_STATUS present, enabled, health."""
        present = SENSORS_BASE
        if self._fresh("gps", 5.0):
            present |= S.MAV_SYS_STATUS_SENSOR_GPS
        if self._fresh("mocap", 5.0) or self._fresh("vision", 5.0):
            present |= S.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        health = present
        for sensor, bit in (("imu", S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL),
                            ("mag", S.MAV_SYS_STATUS_SENSOR_3D_MAG), ("baro", S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE),
                            ("gps", S.MAV_SYS_STATUS_SENSOR_GPS)):
            if not self._fresh(sensor):
                health &= ~bit
        if not (self._fresh("mocap", MOCAP_MAX_AGE_S) or self._fresh("vision", MOCAP_MAX_AGE_S)):
            health &= ~S.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        if not self.estimator_ok:
            health &= ~S.MAV_SYS_STATUS_AHRS
        if self.detected_rotor is not None:
            health &= ~S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        if self.battery.remaining < self.commander.cfg.arm_battery_min:
            health &= ~S.MAV_SYS_STATUS_SENSOR_BATTERY
        nav = self.nav_inputs()
        if not (nav.sensors_ok and nav.estimator_ok and nav.battery_remaining >= self.commander.cfg.arm_battery_min):
            health &= ~S.MAV_SYS_STATUS_PREARM_CHECK
        return present, present, health

    def _sys_status(self, ep):
        present, enabled, health = self.sensor_bits()
        b = self.battery
        return ep.mav.sys_status_encode(
            present, enabled, health, 250,
            int(b.voltage_v * 1000), int(b.current_a * 100), int(round(b.remaining * 100)),   # V -> mV, A -> cA
            0, 0, 0, 0, 0, 0)

    def _attitude(self, ep):
        r, p, y = quat_to_euler(self.att_est.q)
        w = self.att_est.omega_frd_rps
        return ep.mav.attitude_encode(self.time_boot_ms, r, p, y, w[0], w[1], w[2])

    def _attitude_quaternion(self, ep):
        w = self.att_est.omega_frd_rps
        return ep.mav.attitude_quaternion_encode(self.time_boot_ms, *self.att_est.q, w[0], w[1], w[2], [0.0] * 4)

    def _attitude_target(self, ep):
        if not self.commander.armed:
            return None
        rates = self._rate_sp_override or self.att_ctl.rate_sp_rps
        thrust = self._thrust_n / self.airframe.thrust_max_total_n
        return ep.mav.attitude_target_encode(self.time_boot_ms, 0, list(self._q_sp), rates[0], rates[1], rates[2], thrust)

    def _local_position(self, ep):
        if not self.pos_est.valid:
            return None
        p, v = self.pos_est.p_ned_m, self.pos_est.v_ned_mps
        return ep.mav.local_position_ned_encode(self.time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])

    def _odometry(self, ep):
        """ODOMETRY as PX4 streams it when asked: the FCU's own estimate, pose in LOCAL_NED, twist in
        body FRD, reset_counter stepped at every jump of the position estimate (a first fix, a
        reset, a frame change), so that a companion can move what it keeps in the local frame."""
        pe = self.pos_est
        if not pe.valid:
            return None
        p, q = pe.p_ned_m, self.att_est.q
        v = rotate_inv_f(q, pe.v_ned_mps)
        w = self.att_est.omega_frd_rps
        nan = math.nan
        pose = [nan] * 21
        twist = [nan] * 21
        for k, i in zip((0, 6, 11), range(3)):      # the diagonal's position / velocity entries
            pose[k] = float(pe.P[i][0, 0])
            twist[k] = float(pe.P[i][1, 1])
        return ep.mav.odometry_encode(max(0, self.t_us), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                      p[0], p[1], p[2], list(q), v[0], v[1], v[2], w[0], w[1], w[2], pose, twist,
                                      pe.resets & 0xFF, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

    def home_ned(self, p_local) -> tuple[float, float, float]:
        """A local position in home's NED (the geodetic conversions' frame)."""
        return self.frame.inverse().point(p_local)

    def local_from_home_ned(self, p_home_ned) -> tuple[float, float, float]:
        return self.frame.point(p_home_ned)

    def _global_position(self, ep):
        if not self.pos_est.valid:
            return None
        h = self.cfg.home
        p, v = self.home_ned(self.pos_est.p_ned_m), self.frame.inverse().vector(self.pos_est.v_ned_mps)
        lat, lon, alt = geodesy.ned_to_geodetic(p, h.lat_deg, h.lon_deg, h.alt_amsl_m)
        hdg = math.degrees(quat_to_euler(self.att_est.q)[2]) % 360.0
        return ep.mav.global_position_int_encode(
            self.time_boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),   # deg -> 1e7 deg, m -> mm
            int(round(-p[2] * 1000)), int(round(v[0] * 100)), int(round(v[1] * 100)), int(round(v[2] * 100)),  # m/s -> cm/s
            int(round(hdg * 100)) % 36000)                                                            # deg -> cdeg

    def _gps_global_origin(self, ep):
        h = self.cfg.home
        return ep.mav.gps_global_origin_encode(int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)),
                                               int(round(h.alt_amsl_m * 1000)), max(0, self.t_us))

    def _home_position(self, ep):
        h = self.cfg.home
        x, y, z = self.frame.point((0.0, 0.0, 0.0))            # home in the local frame
        return ep.mav.home_position_encode(int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)),
                                           int(round(h.alt_amsl_m * 1000)), x, y, z,
                                           [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, max(0, self.t_us))

    def _vfr_hud(self, ep):
        v = self.pos_est.v_ned_mps
        p = self.pos_est.p_ned_m
        speed = math.hypot(v[0], v[1])
        hdg = int(round(math.degrees(quat_to_euler(self.att_est.q)[2]))) % 360
        throttle = int(round(100 * self._thrust_n / self.airframe.thrust_max_total_n)) if self.commander.armed else 0
        return ep.mav.vfr_hud_encode(speed, speed, hdg, throttle, self.cfg.home.alt_amsl_m - (p[2] - self.frame.t_m[2]), -v[2])

    def _highres_imu(self, ep):
        """The mean of the gyro and accelerometer readings since this link's previous HIGHRES_IMU,
        stamped at their mean time (PX4 streams sensor_combined, the IMU integrated over its
        interval); the newest reading when none has arrived since."""
        t_us, g, a = self._imu_mean.since(id(ep), max(0, self.t_us), self._gyro, self._accel)
        m = self._mag or (0.0, 0.0, 0.0)
        pa, palt, temp = self._baro
        return ep.mav.highres_imu_encode(t_us, a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
                                         pa, 0.0, palt, temp, 0x1FFF, 0)

    def _battery_status(self, ep):
        b = self.battery
        cells = [65535] * 10
        per_cell_mv = int(b.voltage_v * 1000 / b.spec.cells)
        for i in range(b.spec.cells):
            cells[i] = per_cell_mv
        remaining_s = -1
        if b.current_a > 1.0:
            remaining_s = int(b.remaining * b.spec.capacity_mah * 3.6 / b.current_a)   # mAh -> A s
        return ep.mav.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,   # 25.00 degC in cdegC
            cells, int(b.current_a * 100), int(b.consumed_mah), -1, int(round(b.remaining * 100)), remaining_s)

    def _position_target(self, ep):
        sp = self.commander.setpoint
        if sp is None:
            return None
        p, v = sp.p_ned_m, sp.v_ff_ned_mps
        return ep.mav.position_target_local_ned_encode(
            self.time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED, 0x1C0 | 0x800,   # accel and yaw rate ignored
            p[0], p[1], p[2], v[0], v[1], v[2], 0.0, 0.0, 0.0, sp.yaw_rad, 0.0)
